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
            counts = export_csv(args.file, out, show)
            suits = sorted({suit for suit, _ in counts})
            print(f"wrote {len(counts)} CSV files ({sum(counts.values())} rows) for {', '.join(suits)} under {out}")
        else:
            targets = export_bvh(args.file, out, show)
            for suit, target in sorted(targets.items()):
                print(f"wrote {target} ({suit})")
    except KeyboardInterrupt:
        print("margsuit export: interrupted: nothing was written (no partial file left)", file=sys.stderr)
        return 130
    return 0
