"""margsuit replay: republish a recording on the bus (and show it in the viewer)."""

from __future__ import annotations

import argparse
import os
import threading
import time

from margsuit.server.cli.options import add_security_arguments
from margsuit.server.recording.replay import (
    Replayer,
    check_speed,
    log,
    run_until_stopped,
    suits_of,
)
from margsuit.server.transport import bus, security
from margsuit.skeleton.posture import ROOTS

from margsuit.errors import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE.mcap", help="the recording to replay")
    parser.add_argument("--speed", type=float, default=1.0, help="1 = recorded timing, 0 = as fast as possible")
    parser.add_argument("--loop", action="store_true", help="start again at the end")
    parser.add_argument(
        "--reestimate", action="store_true", help="compute orientations and poses from the raw imu again"
    )
    parser.add_argument(
        "--filter", dest="filter_name", default=None, help="filter for --reestimate (default: the recorded one)"
    )
    parser.add_argument(
        "--root",
        choices=ROOTS,
        default=None,
        help="for --reestimate: the avatar's root by foot contact or standing over the origin (default: as recorded, else feet)",
    )
    parser.add_argument("--headless", action="store_true", help="no browser viewer")
    parser.add_argument("--host", default="127.0.0.1", help="viewer HTTP host (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8080, help="viewer HTTP port (default 8080)")
    parser.add_argument(
        "--connect", action="append", default=[], metavar="ENDPOINT", help="join a Zenoh router or peer"
    )
    parser.add_argument("--listen", action="append", default=None, metavar="ENDPOINT", help="Zenoh listen endpoint")
    add_security_arguments(parser, "server")


def main(args: argparse.Namespace) -> int:
    path = args.file
    if not os.path.exists(path):
        raise UserError(f"recording {path} does not exist")
    check_speed(args.speed)
    if args.filter_name is not None:
        from margsuit.estimator import FILTER_NAMES

        if args.filter_name not in FILTER_NAMES:
            raise UserError(f"unknown filter {args.filter_name!r}: choose one of {', '.join(FILTER_NAMES)}")
    from margsuit.server.pipeline.config import check_viewer_host, viewer_notice

    bus_security = security.security_from(args.credentials, args.insecure)
    if bus_security.credentials is not None and bus_security.credentials.role != "server":
        raise UserError(f"--credentials {args.credentials} are a worker's: `replay` needs the server's (DIR/server)")
    listen = args.listen if args.listen is not None else [bus.loopback_any_port(bus_security)]
    security.check_exposure(listen, args.connect, bus_security)
    notice = ""
    if not args.headless:
        check_viewer_host(args.host, args.insecure)
        notice = viewer_notice(args.host, args.port)
    for warning in (security.insecure_warning(listen, args.connect, bus_security), notice):
        if warning:
            log.warning("%s", warning)
    stop = threading.Event()
    with bus.open_session(connect=args.connect, listen=listen, security=bus_security) as session:
        replayer = Replayer(
            session,
            path,
            args.speed,
            args.loop,
            reestimate=args.reestimate,
            hold_at_end=not args.headless,
            filter_name=args.filter_name,
            root=args.root,
        )
        with replayer:
            try:
                log.info(
                    "replaying %s (%.1f s, %d messages)",
                    path,
                    replayer.duration_s,
                    replayer.recording.contents.message_count,
                )
                if args.headless:
                    run_until_stopped(replayer, stop)
                else:
                    from margsuit.web.viewer import Viewer

                    suits = suits_of(path)
                    with Viewer(session, suits, args.host, args.port, f"replay:{os.path.basename(path)}", notice=notice,
                                recorder=False) as viewer:
                        log.info("viewer on %s", viewer.url)
                        run_until_stopped(replayer, stop)
            except KeyboardInterrupt:
                stop.set()
            took = time.perf_counter() - replayer.started
            how = (
                f"stopped (Ctrl-C) at {replayer.position_ns * 1e-9:.1f} of {replayer.duration_s:.1f} s"
                if stop.is_set()
                else "finished"
            )
            log.info(
                "replay %s: %d messages published (%d had no subscriber) in %.2f s",
                how,
                replayer.published,
                replayer.unheard,
                took,
            )
            if replayer.recording.damaged:
                log.warning("%d damaged chunk(s) of %s were skipped (see above)", len(replayer.recording.damaged), path)
    return 0
