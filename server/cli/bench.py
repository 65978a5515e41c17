"""margsuit bench: the pipeline's latency and capacity benchmark."""

from __future__ import annotations

import argparse

from margsuit.server.pipeline import scheduling
from margsuit.server.pipeline.bench import run_bench

from margsuit.errors import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", type=float, default=8.0, help="measured seconds per run (default 8)")
    parser.add_argument(
        "--suits",
        type=int,
        nargs="*",
        default=[1, 2, 4, 6, 8, 10, 12],
        help="suit counts to try for the capacity (default 1 2 4 6 8 10 12)",
    )
    parser.add_argument("--workers", type=int, default=2, help="estimator workers (default 2)")
    parser.add_argument(
        "--priority",
        default="auto",
        choices=scheduling.POLICIES,
        help="stage scheduling of the capacity runs (default auto, as `margsuit run`)",
    )
    parser.add_argument("--only", choices=("latency", "capacity"), help="run only this part (default both)")
    parser.add_argument(
        "--tls", action="store_true", help="measure each part on plain TCP and on TLS with access control, in the same run"
    )


def check(args: argparse.Namespace) -> None:
    """Bad bench arguments as one line each (UserError), before anything starts."""
    if not args.duration > 0:
        raise UserError(f"--duration must be a positive number of seconds, got {args.duration:g}")
    if args.workers < 1:
        raise UserError(f"--workers must be at least 1 for the bench (it runs its own workers), got {args.workers}")
    bad = [suits for suits in args.suits if suits < 1]
    if bad:
        raise UserError(f"--suits takes suit counts of at least 1, got {' '.join(map(str, bad))}")


def main(args: argparse.Namespace) -> int:
    check(args)
    return run_bench(args)
