"""The one place that opens Zenoh sessions, and the key names of DESIGN.md.

Default: peer mode, multicast scouting off, listening on loopback only. ``connect`` joins a
router or another machine's session; ``listen`` opens this one to others. Use ``open_session``
as a context manager: an unclosed session with a callback subscriber hangs the process at exit.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import logging
import re
import socket
import threading
import time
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


def calibration_refusal_key(suit: str) -> str:
    return f"margsuit/{suit}/calibration_refusal"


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


def _host_port(endpoint: str) -> tuple[str, int] | None:
    """Host and port of a tcp/udp endpoint (``?metadata#config`` suffixes dropped), else None."""
    protocol, _, address = endpoint.partition("/")
    if protocol not in ("tcp", "udp"):
        return None
    host, _, port = re.split(r"[?#]", address, maxsplit=1)[0].rpartition(":")
    return host.strip("[]"), int(port)


def listen_towards(connect: Sequence[str]) -> str:
    """A listen endpoint, any port, on the interface that reaches the first tcp connect endpoint.

    Peers gossip their listening locators and connect to each other directly: a worker that
    listened on loopback could not be reached by a worker on a third machine, and the two would
    not see each other's liveliness tokens (each would compute its own assignment). No route yet:
    every interface (``tcp/0.0.0.0:0``); no tcp endpoint: loopback.
    """
    target = next((hp for e in connect if e.startswith("tcp/") and (hp := _host_port(e))), None)
    if target is None:
        return LOOPBACK_ANY_PORT
    try:
        family, _, _, _, sockaddr = socket.getaddrinfo(*target, type=socket.SOCK_DGRAM)[0]
        with socket.socket(family, socket.SOCK_DGRAM) as s:
            s.connect(sockaddr)  # no packet is sent: this only picks the route
            address = s.getsockname()[0]
    except OSError:
        return "tcp/0.0.0.0:0"
    return f"tcp/[{address}]:0" if ":" in address else f"tcp/{address}:0"


def _locators(endpoint: str) -> set[str]:
    """The destinations a link to ``endpoint`` may show (its host name resolved)."""
    protocol = endpoint.partition("/")[0]
    found = {re.split(r"[?#]", endpoint, maxsplit=1)[0]}
    host_port = _host_port(endpoint)
    if host_port is not None:
        try:
            for *_, sockaddr in socket.getaddrinfo(*host_port, type=socket.SOCK_STREAM):
                ip = sockaddr[0]
                found.add(f"{protocol}/[{ip}]:{host_port[1]}" if ":" in ip else f"{protocol}/{ip}:{host_port[1]}")
        except OSError:
            pass
    return found


def _why_unreachable(endpoint: str) -> str:
    """What a plain TCP connection to the endpoint says, for the waiting message."""
    host_port = _host_port(endpoint)
    if host_port is None or not endpoint.startswith("tcp/"):
        return "no answer"
    try:
        with socket.create_connection(host_port, timeout=3.0):
            return "something answers there, but no Zenoh session has opened"
    except OSError as error:
        return (error.strerror or str(error) or type(error).__name__).lower()


@contextlib.contextmanager
def watch_connections(
    session: zenoh.Session, connect: Sequence[str], logger: logging.Logger, first_s: float = 2.0, every_s: float = 10.0
) -> Iterator[None]:
    """Log whether each connect endpoint is reached, from a background thread.

    Zenoh keeps retrying an endpoint that does not answer, silently; this says so after
    ``first_s`` and every ``every_s`` after that (with the reason a plain TCP connection gives),
    says when the connection opens, and when it is lost.
    """
    if not connect:
        yield
        return
    done = threading.Event()

    def watch() -> None:
        wanted = {endpoint: _locators(endpoint) for endpoint in connect}
        reached = dict.fromkeys(connect, False)
        started = time.monotonic()
        next_warning = started + first_s
        while not done.wait(0.25):
            try:
                destinations = {str(link.dst) for link in session.info.links()}
            except Exception:  # the session is closing
                return
            now = time.monotonic()
            warn = now >= next_warning
            for endpoint, locators in wanted.items():
                up = bool(destinations & locators)
                if up and not reached[endpoint]:
                    logger.info("connected to %s", endpoint)
                elif reached[endpoint] and not up:
                    logger.warning("lost the connection to %s; trying to reconnect", endpoint)
                    next_warning = now + every_s
                elif not up and warn:
                    logger.warning("cannot reach %s yet (%s, after %.0f s); still trying, Ctrl-C stops",
                                   endpoint, _why_unreachable(endpoint), now - started)
                reached[endpoint] = up
            if warn:
                next_warning = now + every_s

    thread = threading.Thread(target=watch, name="margsuit-connections", daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join(timeout=5.0)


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
        return session.declare_subscriber(key, zenoh.handlers.Callback(keep_thread_state(callback), indirect=False))
    return session.declare_subscriber(key, callback)


_threads_with_state: set[int] = set()


def keep_thread_state(callback):
    """``callback`` made cheap to call from Zenoh's own threads.

    Each call from a thread that Python did not start creates a Python thread state on entry
    and destroys it on exit (PyGILState_Ensure/Release); at 12,000 messages/s that doubled a
    subscriber's CPU here. One extra PyGILState_Ensure, never released, keeps the thread's
    state for all its later calls (it is freed with the interpreter).
    """

    def call(*args):
        ident = threading.get_ident()
        if ident not in _threads_with_state:
            _threads_with_state.add(ident)
            ctypes.pythonapi.PyGILState_Ensure()
        return callback(*args)

    return call


def matching_listener(publisher: zenoh.Publisher, callback):
    """Call ``callback(matching: bool)`` whenever subscribers to ``publisher``'s key appear or go.

    Run on Zenoh's own thread (zenoh-python would start a Python thread per listener otherwise).
    """
    return publisher.declare_matching_listener(
        zenoh.handlers.Callback(keep_thread_state(lambda status: callback(status.matching)), indirect=False)
    )
