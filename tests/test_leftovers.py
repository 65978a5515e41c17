"""Left-overs (issue 16): one worker per id; a restart keeps what a filter learnt; a quickly restarted hub loses nothing."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time

import numpy as np

from margsuit.server.acquisition import protocol
from margsuit.server.acquisition.protocol import Frame
from margsuit.server.acquisition.serial_source import HubDecoder
from margsuit.server.pipeline.worker import Worker
from margsuit.server.transport import bus, messages
from margsuit.server.transport.messages import ImuSample, Orientation, SensorHealth, Status

from conftest import margsuit_command


class RunStatus:
    """What a run tells its workers: the sensors, on margsuit/suit0/status, every 0.1 s."""

    def __init__(self, session) -> None:
        self.publisher = bus.publisher(session, bus.status_key("suit0"))
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        sensors = [SensorHealth(segment="head", sensor=2, rate_hz=100.0, received=0, dropped=0)]
        while not self.stop.wait(0.1):
            self.publisher.put(messages.encode(Status(t_ns=time.time_ns(), seq=0, source="sim", sensors=sensors)))

    def __enter__(self) -> "RunStatus":
        self.thread.start()
        return self

    def __exit__(self, *_exc) -> None:
        self.stop.set()
        self.thread.join()
        self.publisher.undeclare()


def test_a_second_worker_with_the_same_id_is_refused_and_exits_2(endpoint):
    tokens: list[tuple[str, str]] = []
    seen = threading.Event()

    def on_token(sample) -> None:
        tokens.append((str(sample.key_expr), str(sample.kind)))
        seen.set()

    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with bus.open_session(listen=[endpoint]) as session, RunStatus(session):
        watch = session.liveliness().declare_subscriber(bus.worker_token("studio-pc"), on_token, history=True)
        first = subprocess.Popen(margsuit_command("worker", "--connect", endpoint, "--id", "studio-pc", "--priority", "normal"),
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        try:
            assert seen.wait(60), "the first worker never joined"
            second = subprocess.run(margsuit_command("worker", "--connect", endpoint, "--id", "studio-pc", "--priority", "normal"),
                                    capture_output=True, text=True, timeout=60, env=env)
            assert second.returncode == 2, second.stderr[-2000:]
            assert "a worker with id 'studio-pc' is already in the pool" in second.stderr
            assert first.poll() is None  # the first one runs on, its token still there
            assert tokens[-1][0] == bus.worker_token("studio-pc") and tokens[-1][1].endswith("PUT")
        finally:
            first.send_signal(signal.SIGINT)
            output = first.communicate(timeout=30)[0]
        watch.undeclare()
    assert first.returncode == 0, output[-2000:]
    assert "Traceback" not in second.stderr


def test_a_restart_after_a_non_finite_output_keeps_the_gyro_bias_and_field_reference():
    """The filter's carry-over rule: what it learnt survives a restart."""
    received: list[Orientation] = []
    with bus.open_session() as session:
        worker = Worker(session, "marins")
        worker._take("suit0/head")
        segment = worker.segments["suit0/head"]
        subscriber = session.declare_subscriber(
            bus.orientation_key("suit0", "head"), lambda s: received.append(messages.decode(Orientation, s.payload.to_bytes())))

        def feed(first_seq: int, count: int) -> None:
            batch = [("suit0/head", messages.encode(ImuSample(t_ns=(first_seq + k) * 10_000_000, seq=first_seq + k,
                                                              gyr=(0.01, 0.0, 0.0), acc=(0.0, 0.0, 9.81), mag=(0.0, 20.0, -40.0))))
                     for k in range(count)]
            for item in batch:
                worker.process([item])

        feed(0, 50)
        bank, row = worker.banks[0], segment.slot
        state = bank.get_state()
        state.gyroscope_bias[row] = [0.01, -0.02, 0.005]  # as if learnt
        state.magnetic_norm[row], state.magnetic_dip[row] = 44.0, 1.0
        state.x[row] = np.nan  # the filter diverged (rate and quaternion)
        bank.set_state(state)
        feed(50, 1)
        assert worker.counters.restarts == 1
        after = bank.get_state()
        assert after.gyroscope_bias[row].tolist() == [0.01, -0.02, 0.005]
        assert (after.magnetic_norm[row], after.magnetic_dip[row]) == (44.0, 1.0)
        feed(51, 1)
        deadline = time.monotonic() + 10
        while not any(o.seq == 51 for o in received) and time.monotonic() < deadline:
            time.sleep(0.01)
        subscriber.undeclare()
        worker._release("suit0/head", quiet=True)
    by_seq = {o.seq: o for o in received}
    assert 50 not in by_seq  # the non-finite one is not published
    assert by_seq[51].restarted and np.isfinite(by_seq[51].q).all()


def test_a_hub_restarted_within_a_second_loses_no_sample():
    """Its clock went back less than HUB_RESET_US: taken for small jitter, every sample of the restarted
    hub was dropped as a duplicate until its time passed the old one (up to a second of samples)."""
    rng = np.random.default_rng(3)

    def run(start_k: int, count: int) -> list[Frame]:  # hub time and sequence from 0 at each start
        return [Frame(10_000 * k, k, protocol.records_array([0, 1], 0, rng.normal(size=(2, 3)), rng.normal(size=(2, 3)), None))
                for k in range(start_k, start_k + count)]

    decoder = HubDecoder({0: "pelvis", 1: "torso"})
    before = run(0, 50)  # 0.5 s of samples, then the hub restarts
    out = decoder.decode(before, wall_ns=1_000_000_000) + decoder.decode(before[-5:], wall_ns=1_600_000_000)  # a replug repeat
    out += decoder.decode(run(0, 50), wall_ns=1_700_000_000)
    pelvis = [d.sample for d in out if d.segment == "pelvis"]
    assert len(pelvis) == 100 and decoder.duplicates == 2 * 5  # only the repeated frames were dropped
    assert all(later.t_ns > earlier.t_ns for earlier, later in zip(pelvis, pelvis[1:]))
    assert [s.seq for s in pelvis] == list(range(100)) and decoder.clock.resets == 1
