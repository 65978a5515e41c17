"""margsuit export: a recording to CSV or BVH files."""

from __future__ import annotations

import argparse
import os
import sys

from margsuit.server.recording.export import (
    export_bvh,
    export_csv,
)

from margsuit.errors import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE.mcap", help="the recording")
    parser.add_argument(
        "--format", required=True, choices=("csv", "bvh"), help="csv: one file per segment; bvh: one per suit"
    )
    parser.add_argument("-o", "--output", required=True, metavar="PATH", help="folder (csv, bvh) or file.bvh")
    parser.add_argument("--raw", action="store_true", help="csv: the raw imu samples too (<suit>/imu/<segment>.csv)")
    parser.add_argument(
        "--partial-ok", action="store_true", help="export what is readable of a recording cut short or damaged (a warning, exit 0)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    if not os.path.exists(args.file):
        raise UserError(f"recording {args.file} does not exist")
    if os.path.isdir(args.file):
        raise UserError(f"{args.file} is a folder, not a recording")
    out = args.output
    if os.path.exists(out) and not os.path.isdir(out) and not (args.format == "bvh" and out.lower().endswith(".bvh")):
        hint = "a folder" if args.format == "csv" else "a folder or a file name ending in .bvh"
        raise UserError(f"-o {out} is an existing file: give {hint}")
    show = False if args.no_progress else None
    try:
        if args.format == "csv":
            counts = export_csv(args.file, out, show, args.partial_ok, args.raw)
            suits = sorted({path.relative_to(out).parts[0] for path in counts})
            print(f"wrote {len(counts)} CSV files ({sum(counts.values())} rows, each with a .json naming its frame and units) "
                  f"for {', '.join(suits)} under {out}")
        else:
            if args.raw:
                raise UserError("--raw goes with --format csv")
            targets = export_bvh(args.file, out, show, args.partial_ok)
            for suit, target in sorted(targets.items()):
                print(f"wrote {target} ({suit})")
    except KeyboardInterrupt:
        print("margsuit export: interrupted: nothing was written (no partial file left)", file=sys.stderr)
        return 130
    return 0
