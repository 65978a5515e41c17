"""margsuit run: live tracking; its options become a RunConfig for the supervisor."""

from __future__ import annotations

import argparse

from margsuit.server.cli.options import add_security_arguments
from margsuit.server.pipeline import scheduling
from margsuit.server.pipeline.config import (
    DEFAULT_LISTEN,
    DEFAULT_LISTEN_TLS,
    RunConfig,
)
from margsuit.server.pipeline.supervisor import run
from margsuit.skeleton.defaults import DEFAULT_HEIGHT_M, DEFAULT_ROOT
from margsuit.skeleton.posture import ROOTS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--source", default="sim",
        help="sim | sim:raw (simulated sensors with uncalibrated errors) | serial:PORT[@BAUD] | replay:FILE.mcap (default sim)",
    )
    parser.add_argument(
        "--sensor-calibration",
        metavar="FILE.toml",
        help="sensor calibration from `margsuit calibrate-sensors`: applied to the samples before the filters "
        "(the imu streams stay as received; the calibration is recorded)",
    )
    parser.add_argument("--suits", type=int, default=1, help="simulated suits (default 1)")
    parser.add_argument("--rate", type=float, default=100.0, help="sample rate per sensor, Hz (default 100)")
    parser.add_argument(
        "--workers",
        type=int,
        default=2,
        help="estimator worker processes (default 2; 0: only workers that join with `margsuit worker --connect`)",
    )
    parser.add_argument("--record", metavar="FILE.mcap", help="record every stream to this MCAP file")
    parser.add_argument(
        "--record-dir",
        metavar="DIR",
        help="the only folder where recordings started from the viewer or the bus are written (default: the working folder)",
    )
    parser.add_argument("--headless", action="store_true", help="no browser viewer")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    parser.add_argument(
        "--host", default="127.0.0.1", help="viewer host (default 127.0.0.1; 0.0.0.0 opens it to the network)"
    )
    parser.add_argument("--port", type=int, default=8080, help="viewer http port (default 8080)")
    parser.add_argument(
        "--connect", action="append", default=[], metavar="ENDPOINT", help="join a Zenoh router or another machine"
    )
    parser.add_argument(
        "--listen",
        default=None,
        metavar="ENDPOINT",
        help=f"Zenoh endpoint that workers and other machines connect to (default {DEFAULT_LISTEN}, "
        f"with --credentials {DEFAULT_LISTEN_TLS})",
    )
    add_security_arguments(parser, "server")
    parser.add_argument("--seed", type=int, default=0, help="simulator seed (default 0)")
    parser.add_argument("--filter", default="marins", help="estimator filter (default marins)")
    parser.add_argument(
        "--calibrate",
        default="auto",
        help="npose | tpose | npose+tpose | npose+forward_bend | none: "
        "calibrate from the first seconds: stand still in the (first) pose, then hold the second pose "
        "or, after an N-pose, take a few steps (default: npose for the simulator, none otherwise)",
    )
    parser.add_argument(
        "--calibration",
        metavar="FILE.toml",
        help="calibration file: applied at start when it exists, written on every new calibration",
    )
    parser.add_argument("--body", metavar="FILE.toml", help="body model (segment lengths, m)")
    parser.add_argument("--height", type=float, default=DEFAULT_HEIGHT_M, help=f"wearer's height, m, when no --body (default {DEFAULT_HEIGHT_M:g})")
    parser.add_argument(
        "--mapping",
        metavar="INDEX=SEGMENT,...",
        help="serial source: which hub index is on which segment (default: DESIGN.md's order, 0=pelvis ... 14=foot_r)",
    )
    parser.add_argument("--speed", type=float, default=1.0, help="replay source: speed (0 = as fast as possible)")
    parser.add_argument("--loop", action="store_true", help="replay source: loop")
    parser.add_argument(
        "--priority",
        default="auto",
        choices=scheduling.POLICIES,
        help="stage scheduling: auto (real-time when the OS permits), realtime, normal (default auto)",
    )
    parser.add_argument(
        "--root",
        default=DEFAULT_ROOT,
        choices=ROOTS,
        help="the avatar's root: feet = walks by foot contact, fixed = stands over the origin (default feet)",
    )


def config_from_args(args: argparse.Namespace) -> RunConfig:
    calibrate = args.calibrate
    if calibrate == "auto":
        calibrate = "npose" if args.source in ("sim", "sim:raw") else None
    elif calibrate == "none":
        calibrate = None
    return RunConfig(
        source=args.source,
        suits=args.suits,
        rate_hz=args.rate,
        workers=args.workers,
        record=args.record,
        headless=args.headless,
        duration_s=args.duration,
        host=args.host,
        port=args.port,
        connect=args.connect,
        listen=args.listen,
        seed=args.seed,
        filter_name=args.filter,
        calibrate=calibrate,
        speed=args.speed,
        loop=args.loop,
        calibration=args.calibration,
        body=args.body,
        height_m=args.height,
        mapping=args.mapping,
        priority=args.priority,
        root=args.root,
        credentials=args.credentials,
        insecure=args.insecure,
        record_dir=args.record_dir,
        sensor_calibration=args.sensor_calibration,
    )


def main(args: argparse.Namespace) -> int:
    return run(config_from_args(args), verbose=args.verbose)
