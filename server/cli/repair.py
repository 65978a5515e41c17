"""margsuit repair: recover a recording that was cut short."""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace

from margsuit.server.recording.mcap_io import open_recording
from margsuit.server.recording.repair import (
    free_backup_name,
    needs_repair,
    remove_partial,
    repair,
)

from margsuit.errors import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE.mcap", help="the recording to recover")
    parser.add_argument(
        "-o", "--output", default=None, metavar="OUT.mcap", help="write here instead of repairing in place"
    )
    parser.add_argument("--force", action="store_true", help="rewrite a file that is already complete")


def main(args: argparse.Namespace) -> int:
    path = args.file
    if not os.path.exists(path):
        raise UserError(f"recording {path} does not exist")
    if os.path.isdir(path):
        raise UserError(f"{path} is a folder, not a recording")
    if args.output is not None and os.path.isdir(args.output):
        raise UserError(f"-o {args.output} is a folder: give the name of the repaired file")
    recording = open_recording(path)
    try:
        needed = needs_repair(recording)
    except BaseException:
        recording.close()
        raise
    if not needed and not args.force and args.output is None:
        recording.close()
        print(f"{path} is complete: nothing to repair")
        return 0
    temporary = args.output if args.output is not None else f"{path}.repairing"
    try:
        report = repair(path, temporary, recording)
    except KeyboardInterrupt:
        print(f"margsuit repair: interrupted: nothing was written ({path} is unchanged)", file=sys.stderr)
        return 130
    if args.output is None:
        backup = free_backup_name(f"{path}.orig")
        try:
            os.replace(path, backup)
        except OSError as error:
            remove_partial(temporary)
            raise UserError(
                f"cannot keep the original as {backup}: {error.strerror or error} ({path} is unchanged)"
            ) from None
        try:
            os.replace(temporary, path)
        except OSError as error:
            raise UserError(
                f"cannot move the repaired {temporary} to {path}: {error.strerror or error} (the original is {backup})"
            ) from None
        report = replace(report, output=path)
        print(f"original kept as {backup}")
    if not report.was_complete:
        state = f"was cut short ({report.lost_bytes} unreadable bytes at its end)"
    elif report.lost_bytes:
        state = f"had a damaged end ({report.lost_bytes} unreadable bytes)"
    else:
        state = "was complete"
    if report.damaged_chunks:
        state += f" and had {report.damaged_chunks} damaged chunk(s) ({report.damaged_bytes} bytes), left out: their messages are lost"
    print(f"{report.source} {state}: wrote {report.messages} messages on {report.channels} channels to {report.output}")
    return 0
