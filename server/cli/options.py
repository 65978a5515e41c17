"""Options that several commands share."""

from __future__ import annotations

import argparse


def add_security_arguments(parser: argparse.ArgumentParser, role: str) -> None:
    """--credentials and --insecure, shared by run, replay and worker."""
    parser.add_argument(
        "--credentials",
        metavar="DIR",
        help=f"the studio's {role} credentials (DIR/{role} of `margsuit credentials make DIR`, or its bus.toml): "
        "the bus speaks TLS, admits only the studio's machines and gives each its role's rights",
    )
    parser.add_argument(
        "--insecure",
        action="store_true",
        help="allow a bus beyond this machine without credentials (unauthenticated, unencrypted)"
        + (" and a viewer on a non-loopback --host (it has no login)" if role == "server" else ""),
    )
