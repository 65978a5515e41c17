"""margsuit estimate: one sensor's CSV recording through a filter."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from margsuit.estimator import DEFAULT_FILTER, FILTER_NAMES
from margsuit.server.recording.estimate_csv import (
    check_output,
    estimate_rows,
    open_partial,
    read_samples,
    write_orientations,
)

from margsuit.errors import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "input", type=Path, metavar="IN.csv", help="time_s,gx,gy,gz,ax,ay,az,mx,my,mz (rad/s, m/s^2, uT)"
    )
    parser.add_argument("-o", "--output", type=Path, required=True, metavar="OUT.csv", help="time_s,qw,qx,qy,qz")
    parser.add_argument(
        "--filter", default=DEFAULT_FILTER, choices=FILTER_NAMES, help=f"filter (default {DEFAULT_FILTER})"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    check_output(args.input, args.output)
    samples = read_samples(args.input)
    handle = open_partial(args.output)
    partial = Path(handle.name)
    done = False
    try:
        q = estimate_rows(args.filter, samples, False if args.no_progress else None)
        try:
            write_orientations(handle, samples[:, 0], q)
            handle.close()
            os.replace(partial, args.output)
        except OSError as error:
            raise UserError(f"cannot write {args.output}: {error.strerror}") from None
        done = True
    except KeyboardInterrupt:
        print(f"margsuit estimate: interrupted: {args.output} was not written", file=sys.stderr)
        return 130
    finally:
        if not done:
            handle.close()
            try:
                os.remove(partial)
            except OSError:
                pass
    note = f" ({args.input} has only the header)" if len(samples) == 0 else ""
    print(f"wrote {len(samples)} rows to {args.output} (filter {args.filter}){note}")
    return 0
