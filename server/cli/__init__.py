"""The ``margsuit`` command line (DESIGN.md, "Command line").

Each command is a module of this package with ``add_arguments(parser)`` and
``main(args) -> int``; it is imported only when it runs, so ``margsuit estimate`` does not
pay for viser. A ``UserError`` prints one line and exits 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from margsuit import __version__
from margsuit.errors import UserError

# command -> (module in margsuit.server.cli, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("run", "live tracking with the browser viewer (default: a simulated suit)"),
    "replay": ("replay", "republish a recorded MCAP session on the bus"),
    "export": ("export", "export a recording to CSV or BVH"),
    "estimate": ("estimate", "run a filter over a CSV recording of one sensor"),
    "reestimate": ("reestimate", "a recording with its orientations and poses computed again from the raw samples"),
    "worker": ("worker", "an estimator worker that joins a pool"),
    "bench": ("bench", "the performance benchmark"),
    "emulate": ("emulate", "a serial hub emulator writing the wire protocol to a port"),
    "repair": ("repair", "recover an MCAP recording that was cut short"),
    "credentials": ("credentials", "make a studio's bus credentials (certificates for TLS)"),
    "calibrate-sensors": ("calibrate_sensors", "guided gyroscope, accelerometer and magnetometer calibration of every sensor"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="margsuit", description="Real-time body-suit tracking server.")
    parser.add_argument("--version", action="version", version=f"margsuit {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    # The global options are accepted after the command too (SUPPRESS: absent there, the global one stands).
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    wanted = next((word for word in sys.argv[1:] if word in COMMANDS), None)
    for name, (module_name, help_text) in COMMANDS.items():
        command_parser = sub.add_parser(name, help=help_text, description=help_text, parents=[common])
        # Only the command that runs imports its module (and its dependencies).
        if name == wanted or wanted is None:
            module = _load(module_name)
            if module is not None:
                module.add_arguments(command_parser)
    return parser


def _load(module_name: str):
    try:
        return importlib.import_module(f"margsuit.server.cli.{module_name}")
    except ModuleNotFoundError as error:
        if error.name == f"margsuit.server.cli.{module_name}":
            return None
        raise


def main(argv: list[str] | None = None) -> int:
    if argv is not None:
        sys.argv = [sys.argv[0], *argv]
    parser = build_parser()
    args = parser.parse_args(sys.argv[1:])
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )
    if args.command is None:
        parser.print_help()
        return 2
    module = _load(COMMANDS[args.command][0])
    if module is None:
        print(f"margsuit: error: the {args.command} command is not available in this build", file=sys.stderr)
        return 2
    try:
        return int(module.main(args) or 0)
    except UserError as error:
        print(f"margsuit {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
