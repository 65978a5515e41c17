"""margsuit worker: an estimator worker that joins a pool on another machine."""

from __future__ import annotations

import argparse
import signal
import threading

from margsuit.server.pipeline import scheduling
from margsuit.server.pipeline.worker import (
    log,
    run_worker,
)
from margsuit.server.transport import bus

from margsuit.errors import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="Zenoh endpoint of the session to join, e.g. tcp/192.168.1.10:7447",
    )
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on (default: the interface that reaches --connect, any port); "
        "without --connect, wait there for `margsuit run --connect`",
    )
    parser.add_argument("--filter", default="marins", help="filter to run (default marins)")
    parser.add_argument("--id", default=None, help="worker id (default: host-pid-random)")
    parser.add_argument(
        "--priority",
        default="auto",
        choices=scheduling.POLICIES,
        help="scheduling: auto (real-time when the OS permits), realtime, normal (default auto)",
    )


def main(args: argparse.Namespace) -> int:
    if not args.connect and not args.listen:
        raise UserError("give --connect ENDPOINT (the run to join) or --listen ENDPOINT (for `run --connect`)")
    # A worker does not know its load: auto is real time (a worker's share of a light pipeline).
    policy = scheduling.apply(scheduling.resolve(args.priority))  # before the session's threads start
    log.info("worker at %s scheduling", policy)
    stop = threading.Event()
    # SIGTERM (a service manager, `kill`) leaves the pool as Ctrl-C does: segments released, exit 0.
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        run_worker(args.connect, args.listen or [bus.listen_towards(args.connect)], args.filter, stop, args.id)
    except KeyboardInterrupt:
        stop.set()
    finally:
        signal.signal(signal.SIGTERM, previous)
    return 0
