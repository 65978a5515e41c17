"""Two real Zenoh sessions on loopback: messages cross, one limb can be picked by key."""

import threading

import pytest

from margsuit.errors import UserError
from margsuit.server.transport import bus, messages
from margsuit.server.transport.messages import ImuSample, Orientation


def test_two_sessions_exchange_typed_messages_and_pick_one_limb(endpoint):
    received: list[tuple[str, Orientation]] = []
    done = threading.Event()
    with bus.open_session(listen=[endpoint]) as server, bus.open_session(connect=[endpoint]) as client:

        def on_sample(sample):
            received.append((str(sample.key_expr), messages.decode(Orientation, sample.payload.to_bytes())))
            if len(received) == 3:
                done.set()

        subscriber = client.declare_subscriber("margsuit/*/orientation/head", on_sample)
        matched = threading.Event()
        publishers = {seg: bus.publisher(server, bus.orientation_key("suit7", seg)) for seg in ("head", "torso")}
        listener = publishers["head"].declare_matching_listener(lambda status: status.matching and matched.set())
        assert matched.wait(5), "the subscriber never matched the publisher"
        for seq in range(3):
            for seg, publisher in publishers.items():
                message = Orientation(t_ns=1_000 + seq, seq=seq, q=(1.0, 0.0, 0.0, 0.0), rate=(0.0, 0.0, 0.1), cov_trace=0.5)
                publisher.put(messages.encode(message))
        assert done.wait(5)
        listener.undeclare()
        subscriber.undeclare()
        for publisher in publishers.values():
            publisher.undeclare()
    assert [key for key, _ in received] == ["margsuit/suit7/orientation/head"] * 3
    assert [m.seq for _, m in received] == [0, 1, 2]
    assert received[0][1].rate == (0.0, 0.0, 0.1)


def test_every_message_type_round_trips_and_has_a_schema():
    sample = ImuSample(t_ns=123_456_789_000, seq=4, gyr=(0.1, 0.2, 0.3), acc=(0.0, 0.0, 9.81), mag=None, flags=4)
    assert messages.decode(ImuSample, messages.encode(sample)) == sample
    for kind in (*messages.STREAMS.values(), *messages.CONTROL_STREAMS.values()):
        schema = messages.schema_of(kind)
        assert b'"t_ns"' in schema and b'"seq"' in schema, kind


@pytest.mark.parametrize("endpoint_text", ["127.0.0.1:7447", "tcp/127.0.0.1", "tcp/127.0.0.1:99999", "bogus"])
def test_a_bad_endpoint_is_named(endpoint_text):
    with pytest.raises(UserError, match="endpoint"):
        with bus.open_session(connect=[endpoint_text]):
            pass


def test_a_busy_listen_endpoint_is_refused(endpoint):
    with bus.open_session(listen=[endpoint]):
        with pytest.raises(UserError, match="already in use"):
            with bus.open_session(listen=[endpoint]):
                pass



_THREAD_STATE_PROBE = """
import sys, threading
import zenoh
from margsuit.server.transport import bus

keep = sys.argv[1] == "keep"
local = threading.local()
counts = []
done = threading.Event()

def on_sample(sample):
    local.count = getattr(local, "count", 0) + 1
    counts.append(local.count)
    if len(counts) == 50:
        done.set()

callback = bus.keep_thread_state(on_sample) if keep else on_sample
endpoint = bus.free_tcp_endpoint()
with bus.open_session(listen=[endpoint]) as server, bus.open_session(connect=[endpoint]) as client:
    subscriber = client.declare_subscriber("margsuit/@test/tick", zenoh.handlers.Callback(callback, indirect=False))
    publisher = bus.publisher(server, "margsuit/@test/tick")
    matched = threading.Event()
    listener = publisher.declare_matching_listener(lambda status: status.matching and matched.set())
    assert matched.wait(5)
    for _ in range(50):
        publisher.put(b"x")
    assert done.wait(5)
    listener.undeclare()
    subscriber.undeclare()
    publisher.undeclare()
print(max(counts), len(counts))
"""


@pytest.mark.parametrize("keep", [True, False])
def test_a_direct_callback_keeps_its_python_thread_state_between_messages(keep):
    """Zenoh calls a direct callback on threads Python did not start: without keep_thread_state every
    call gets a fresh Python thread state (a thread-local set in one call is gone in the next). Each
    case in a fresh interpreter: Zenoh's threads are shared by every session of a process."""
    import subprocess
    import sys

    result = subprocess.run([sys.executable, "-c", _THREAD_STATE_PROBE, "keep" if keep else "plain"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr[-2000:]
    most, calls = map(int, result.stdout.split())
    assert calls == 50
    if keep:
        assert most > 1  # Zenoh's few receive threads each kept their state between calls
    else:
        assert most == 1
