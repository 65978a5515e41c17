"""margsuit credentials make DIR: a studio's certificate authority and its server and worker credentials."""

from __future__ import annotations

import argparse

from margsuit.server.transport.security import make_credentials


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    make = sub.add_parser("make", help="make new credentials in DIR/server and DIR/worker",
                          description="A new certificate authority for this studio and two folders: DIR/server "
                          "(for `run` and `replay`) and DIR/worker (for `margsuit worker` on other machines).")
    make.add_argument("directory", metavar="DIR", help="folder to make them in (DIR/server and DIR/worker must not exist)")
    make.add_argument("--days", type=int, default=3650, help="validity of the certificates, days (default 3650)")


def main(args: argparse.Namespace) -> int:
    from margsuit.errors import UserError

    if args.days < 1:
        raise UserError(f"--days must be at least 1 (got {args.days})")
    server, worker = make_credentials(args.directory, days=args.days)
    print(f"made {server} and {worker}:")
    print(f"  on the server:          margsuit run --listen tls/0.0.0.0:7447 --credentials {server}")
    print(f"  copy {worker} to each worker machine, there:")
    print("                          margsuit worker --connect tls/<server-ip>:7447 --credentials worker")
    print(f"keep {server} on the server only: it has every right on the bus")
    return 0
