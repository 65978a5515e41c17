"""The one place that opens Zenoh sessions, and the key names of DESIGN.md.

Default: peer mode, multicast scouting off, listening on loopback only. ``connect`` joins a
router or another machine's session; ``listen`` opens this one to others. Use ``open_session``
as a context manager: an unclosed session with a callback subscriber hangs the process at exit.
"""

from __future__ import annotations

import contextlib
import json
import re
import socket
from collections.abc import Iterator, Sequence

import zenoh

from margsuit.errors import UserError

LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/.+$")


def imu_key(suit: str, segment: str) -> str:
    return f"margsuit/{suit}/imu/{segment}"


def orientation_key(suit: str, segment: str) -> str:
    return f"margsuit/{suit}/orientation/{segment}"


def truth_key(suit: str, segment: str) -> str:
    return f"margsuit/{suit}/truth/{segment}"


def pose_key(suit: str) -> str:
    return f"margsuit/{suit}/pose"


def status_key(suit: str) -> str:
    return f"margsuit/{suit}/status"


def command_key(suit: str) -> str:
    return f"margsuit/{suit}/command"


def calibration_key(suit: str) -> str:
    return f"margsuit/{suit}/calibration"


def control_key(name: str) -> str:
    """Session-wide keys: ``command`` (record/replay requests), ``record`` and ``replay`` state."""
    return f"margsuit/@control/{name}"


WORKER_TOKENS = "margsuit/@pool/worker/*"


def worker_token(worker_id: str) -> str:
    return f"margsuit/@pool/worker/{worker_id}"


def check_endpoint(endpoint: str) -> str:
    """Validate a Zenoh endpoint such as ``tcp/127.0.0.1:7447``; UserError names a bad one."""
    if not _ENDPOINT.match(endpoint):
        raise UserError(f"bad Zenoh endpoint {endpoint!r}: expected e.g. tcp/127.0.0.1:7447")
    if endpoint.startswith(("tcp/", "udp/")):
        host, _, port = endpoint.split("/", 1)[1].rpartition(":")
        if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise UserError(f"bad Zenoh endpoint {endpoint!r}: expected PROTO/HOST:PORT")
    return endpoint


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """A loopback endpoint on a port that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


def port_in_use(endpoint: str) -> bool:
    """True when a tcp endpoint's port cannot be bound on this machine."""
    if not endpoint.startswith("tcp/"):
        return False
    host, _, port = endpoint[4:].rpartition(":")
    host = host.strip("[]")
    if int(port) == 0:
        return False
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, int(port)))
        except OSError:
            return True
    return False


def make_config(connect: Sequence[str] = (), listen: Sequence[str] = (LOOPBACK_ANY_PORT,)) -> zenoh.Config:
    """Peer mode, multicast scouting off, the given connect/listen endpoints."""
    for endpoint in (*connect, *listen):
        check_endpoint(endpoint)
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps("peer"))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    # Keep retrying a connect endpoint that is not up yet instead of failing at open.
    config.insert_json5("connect/exit_on_failure", "false")
    return config


@contextlib.contextmanager
def open_session(
    connect: Sequence[str] = (), listen: Sequence[str] = (LOOPBACK_ANY_PORT,)
) -> Iterator[zenoh.Session]:
    """Open a Zenoh session and always close it."""
    for endpoint in listen:
        check_endpoint(endpoint)
        if port_in_use(endpoint):
            raise UserError(f"Zenoh endpoint {endpoint} is already in use (another margsuit running?)")
    try:
        session = zenoh.open(make_config(connect, listen))
    except zenoh.ZError as error:
        raise UserError(f"cannot open a Zenoh session (listen {list(listen)}, connect {list(connect)}): {error}") from None
    try:
        yield session
    finally:
        session.close()


def publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher that blocks rather than drops when the network is congested."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)


def subscriber(session: zenoh.Session, key: str, callback, direct: bool = True) -> zenoh.Subscriber:
    """A callback subscriber on a hot path.

    ``direct``: the callback runs on Zenoh's network thread instead of a Python thread of its
    own per subscriber (zenoh-python's default), which saves a thread hand-over (and a GIL
    hand-over) per message. The callback must be short and must not block.
    """
    if direct:
        return session.declare_subscriber(key, zenoh.handlers.Callback(callback, indirect=False))
    return session.declare_subscriber(key, callback)
