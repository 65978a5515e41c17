"""``margsuit bench``: the whole pipeline's latency and capacity on this machine.

Latency: a sample's publication to the arrival of the pose that contains it at the bench's own
subscriber, p50/p99/max, at one suit at 200 Hz. The simulator stamps a sample with the wall time
of its slot and publishes it then, so one latency is pose arrival - the sample's t_ns (a source
that wakes late counts against the pipeline); the other takes the publication as the sample's
arrival at the bench's imu subscriber (what the bus saw; the source's wake-up is not counted).
Measured under normal and, where permitted,
real-time stage scheduling (server/pipeline/scheduling.py), in the same run. The baseline is the bare bus
(one hop of a message of the same size between two processes), measured in the same run, and
the pipeline's figures are printed as ratios to it. Capacity: the largest number of simulated
suits (15 sensors at 100 Hz) whose every sample becomes an orientation and every tick a pose,
in real time (the pose of a tick is published within 100 ms of its sensor time, p99; the
simulator stamps a sample with the wall time of its slot and the pose service stamps the pose
with the wall time it publishes it, so this lag is measured without the bench's own subscriber).
With ``--tls`` every measurement is made twice in the same run, on plain TCP and on the studio's
TLS with access control (credentials made for the bench in a temporary folder), one after the other.
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing
import os
import tempfile
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from margsuit.server.pipeline import scheduling
from margsuit.server.pipeline.config import RunConfig
from margsuit.server.pipeline.supervisor import Pipeline
from margsuit.server.transport import bus, messages, security
from margsuit.server.transport.security import PLAIN, BusSecurity
from margsuit.server.transport.messages import ImuSample, Orientation, Pose

REALTIME_P99_S = 0.100
WARMUP_S = 2.0


@dataclass
class Probe:
    """What the bench's subscriber saw during one run."""

    pose_latency: list[float] = field(default_factory=list)  # s, the sample's slot time -> pose arrival
    bus_latency: list[float] = field(default_factory=list)  # s, the sample's arrival at the bench -> pose arrival
    imu_arrivals: dict[tuple[str, int], list[int]] = field(default_factory=dict)  # (suit, t_ns) -> arrival ns
    pose_lag: list[float] = field(default_factory=list)  # s, pose publication (source_ns) - sensor time
    pose_ticks: dict[str, set[int]] = field(default_factory=dict)
    orientation_seqs: dict[str, list[int]] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)
    start_ns: int = 0  # samples before this sensor time are warm-up
    startup_s: float = 0.0  # from starting the stages to the source's first samples


def _measure(config: RunConfig, duration_s: float, samples: bool = False) -> Probe:
    """Run the pipeline headless for ``duration_s`` and probe it.

    With ``samples`` the bench also subscribes to every imu stream and times each pose from the
    arrival of the samples it contains (their publication as seen on the bus).
    """
    bus_security = config.security()
    endpoint = bus.free_tcp_endpoint(protocol="tls" if bus_security.credentials else "tcp")
    probe = Probe()
    with bus.open_session(listen=[endpoint], security=bus_security) as session:
        received: list[tuple[str, bytes]] = []  # orientations, decoded after the run (keeps the bench's load light)
        collecting = False

        def on_orientation(sample):
            if collecting:
                received.append((str(sample.key_expr), sample.payload.to_bytes()))

        def on_imu(sample):
            now = time.time_ns()
            suit = str(sample.key_expr).split("/")[1]
            t_ns = messages.decode(ImuSample, sample.payload.to_bytes()).t_ns
            with probe.lock:
                probe.imu_arrivals.setdefault((suit, t_ns), []).append(now)

        def on_pose(sample):
            now = time.time_ns()
            suit = str(sample.key_expr).split("/")[1]
            message = messages.decode(Pose, sample.payload.to_bytes())
            with probe.lock:
                arrivals = probe.imu_arrivals.pop((suit, message.t_ns), ())
                if message.t_ns < probe.start_ns:
                    return
                probe.pose_ticks.setdefault(suit, set()).add(message.t_ns)
                probe.pose_lag.append((message.source_ns - message.t_ns) * 1e-9)
                probe.pose_latency.append((now - message.t_ns) * 1e-9)
                probe.bus_latency.extend((now - arrival) * 1e-9 for arrival in arrivals)

        subscribers = [
            bus.subscriber(session, "margsuit/*/orientation/*", on_orientation),
            bus.subscriber(session, "margsuit/*/pose", on_pose),
        ]
        if samples:
            subscribers.append(bus.subscriber(session, "margsuit/*/imu/*", on_imu))
        pipeline = Pipeline(config, endpoint)
        try:
            probe.start_ns = time.time_ns() + int(1e18)  # ignore everything until warm-up ends
            pipeline.start()
            started = time.monotonic()
            # Warm-up counts from the first samples: starting the stages takes seconds on a busy machine.
            pipeline.processes["source"].ready.wait(30.0)
            probe.startup_s = time.monotonic() - started
            time.sleep(WARMUP_S)
            probe.start_ns = time.time_ns() + int(0.5e9)
            collecting = True
            time.sleep(duration_s)
            end_ns = time.time_ns()
        finally:
            pipeline.stop()
            for subscriber in subscribers:
                subscriber.undeclare()
    for key, payload in received:
        message = messages.decode(Orientation, payload)
        if message.t_ns >= probe.start_ns:
            probe.orientation_seqs.setdefault(key, []).append(message.seq)
    probe.end_ns = end_ns  # type: ignore[attr-defined]
    return probe


def _losses(probe: Probe, config: RunConfig) -> tuple[int, int]:
    """(orientation samples missing, pose ticks missing) inside the measured window."""
    missing_orientations = 0
    for key, seqs in probe.orientation_seqs.items():
        seqs = sorted(set(seqs))
        missing_orientations += (seqs[-1] - seqs[0] + 1) - len(seqs)
    expected_keys = config.suits * 15
    missing_orientations += max(0, expected_keys - len(probe.orientation_seqs)) * int(config.rate_hz)
    period_ns = 1e9 / config.rate_hz
    missing_ticks = 0
    for suit in config.suit_ids:
        ticks = sorted(probe.pose_ticks.get(suit, ()))
        if not ticks:
            missing_ticks += 1
            continue
        expected = round((ticks[-1] - ticks[0]) / period_ns) + 1
        missing_ticks += expected - len(ticks)
    return missing_orientations, missing_ticks


def _bus_baseline(n: int = 2000, bus_security: BusSecurity = PLAIN) -> np.ndarray:
    """One-hop latency of a pose-sized message between two processes (s)."""
    endpoint = bus.free_tcp_endpoint(protocol="tls" if bus_security.credentials else "tcp")
    context = multiprocessing.get_context("spawn")
    ready = context.Event()
    echo = context.Process(target=_echo, args=(endpoint, ready, bus_security), daemon=True)
    latencies = []
    got = threading.Event()
    sent: list[int] = [0]
    with bus.open_session(listen=[endpoint], security=bus_security) as session:
        def on_echo(sample):
            latencies.append((time.perf_counter_ns() - sent[0]) * 1e-9 / 2)
            got.set()

        subscriber = bus.subscriber(session, "margsuit/@bench/pong", on_echo)
        echo.start()
        ready.wait(10)
        publisher = bus.publisher(session, "margsuit/@bench/ping")
        payload = b"x" * 1500
        time.sleep(0.5)
        for _ in range(n):
            got.clear()
            sent[0] = time.perf_counter_ns()
            publisher.put(payload)
            got.wait(1)
            time.sleep(0.0005)
        publisher.undeclare()
        subscriber.undeclare()
        echo.terminate()
    return np.array(latencies)


def _echo(endpoint: str, ready, bus_security: BusSecurity = PLAIN) -> None:
    with bus.open_session(connect=[endpoint], security=bus_security) as session:
        publisher = bus.publisher(session, "margsuit/@bench/pong")
        subscriber = bus.subscriber(session, "margsuit/@bench/ping", lambda s: publisher.put(s.payload.to_bytes()))
        time.sleep(0.5)
        ready.set()
        threading.Event().wait()
        subscriber.undeclare()


def _sleeper_lateness(duration_s: float, period_s: float = 0.005) -> np.ndarray:
    """How late a bare process wakes from sleeps to 5 ms deadlines (s): the machine's own floor.

    The simulator publishes each sample after such a sleep, so no pipeline latency measured from
    the sample's slot time can have a shorter tail than this.
    """
    start = time.monotonic()
    late = []
    for i in range(1, int(duration_s / period_s)):
        delay = start + i * period_s - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        late.append(time.monotonic() - (start + i * period_s))
    return np.array(late)


def _pauses(duration_s: float, threshold_s: float = 0.002) -> np.ndarray:
    """Gaps a thread that never sleeps sees in the clock (s): times the machine did not run it."""
    gaps = []
    end = time.monotonic() + duration_s
    last = time.monotonic()
    while last < end:
        now = time.monotonic()
        if now - last > threshold_s:
            gaps.append(now - last)
        last = now
    return np.array(gaps)


def _percentiles(values) -> tuple[float, float, float]:
    values = np.asarray(values) * 1e3
    if values.size == 0:
        return (float("nan"),) * 3
    return float(np.percentile(values, 50)), float(np.percentile(values, 99)), float(values.max())


@contextlib.contextmanager
def _transports(tls: bool):
    """(label, credentials path or None) of each transport to measure: plain TCP, and TLS with ``tls``."""
    if not tls:
        yield [("tcp", None)]
        return
    with tempfile.TemporaryDirectory(prefix="margsuit-bench-") as folder:
        server, _ = security.make_credentials(folder)
        yield [("tcp", None), ("tls", server)]


def run_bench(args: argparse.Namespace) -> int:
    """Latency, then capacity (``args``: the bench command's options), printed as it goes."""
    with _transports(getattr(args, "tls", False)) as transports:
        return _run_bench(args, transports)


def _run_bench(args: argparse.Namespace, transports: list[tuple[str, str | None]]) -> int:
    # The bench's own subscriber is measuring equipment: it runs at real-time priority where
    # permitted (its delays are then not counted as the pipeline's); the stages it starts
    # begin at normal scheduling and take the policy of their run.
    probe = scheduling.apply(scheduling.resolve("auto"), reset_on_fork=True)
    default = scheduling.resolve(args.priority)  # for the latency runs (a light pipeline)
    policies = ["normal", "realtime"] if default == "realtime" else ["normal"]
    print(f"margsuit bench on {os.cpu_count()} cores, {args.workers} workers, {args.duration:g} s per run; "
          f"bench subscriber at {probe} scheduling")
    if len(transports) > 1:
        print("each measurement on plain TCP and on TLS (mutual, with access control), one after the other")
    if args.only == "capacity":
        return _capacity(args, transports)
    baselines = {}
    for label, credentials in transports:
        baselines[label] = b50, b99, bmax = _percentiles(_bus_baseline(bus_security=security.security_from(credentials)))
        on = f" ({label})" if len(transports) > 1 else ""
        print(f"baseline: bare bus one hop{on}, 1.5 kB: p50 {b50:.3f} ms  p99 {b99:.3f} ms  max {bmax:.3f} ms")
    w50, w99, wmax = _percentiles(_sleeper_lateness(min(args.duration, 8.0)))
    print(f"floor: a bare thread ({probe} scheduling) sleeping to 5 ms deadlines wakes late by p50 {w50:.2f} ms  "
          f"p99 {w99:.2f} ms  max {wmax:.2f} ms")
    pauses = _pauses(4.0)
    print(f"floor: a thread that never sleeps was not run for {len(pauses)} spells over 2 ms in 4 s, the longest "
          f"{pauses.max() * 1e3 if pauses.size else 0.0:.1f} ms (pauses of the machine itself)")

    print("latency, 1 suit at 200 Hz, from a sample's publication to the pose that contains it, ms. Publication as")
    print("  slot: the sample's slot time, when the simulator should publish it (a source waking late counts against it);")
    print("  bus: the sample's arrival at the bench's subscriber (its publication as seen on the bus);")
    print("  and the pose's own publication stamp - slot time (no bench subscriber in the path):")
    for policy in policies:
        for label, credentials in transports:
            b50, b99, _ = baselines[label]
            config = RunConfig(suits=1, rate_hz=200.0, workers=args.workers, headless=True, calibrate=None, priority=policy,
                               credentials=credentials)
            probe = _measure(config, args.duration, samples=True)
            p50, p99, pmax = _percentiles(probe.pose_latency)
            q50, q99, qmax = _percentiles(probe.bus_latency)
            s50, s99, smax = _percentiles(probe.pose_lag)
            lost_orientation, lost_ticks = _losses(probe, config)
            if len(transports) > 1:
                print(f"  {policy} stages on {label}:")
            print(f"  {policy:8s} stages: slot p50 {p50:.2f} ({p50 / b50:.1f}x bus)  p99 {p99:.2f} ({p99 / b99:.1f}x bus)  max {pmax:.2f}")
            print(f"  {'':8s}         bus  p50 {q50:.2f} ({q50 / b50:.1f}x bus)  p99 {q99:.2f} ({q99 / b99:.1f}x bus)  max {qmax:.2f}"
                  f"   [target p99 <= 10 ms, zero loss]")
            print(f"  {'':8s}         pose stamp p50 {s50:.2f}  p99 {s99:.2f}  max {smax:.2f} | lost {lost_orientation} samples,"
                  f" {lost_ticks} poses")

    if args.only == "latency":
        return 0
    return _capacity(args, transports)


def _capacity(args: argparse.Namespace, transports: list[tuple[str, str | None]] = (("tcp", None),)) -> int:
    for label, credentials in transports:
        _capacity_on(args, label if len(transports) > 1 else "", credentials)
    return 0


def _capacity_on(args: argparse.Namespace, label: str, credentials: str | None) -> None:
    capacity = 0
    on = f" on {label}" if label else ""
    print(f"capacity{on}, 15 sensors x 100 Hz per suit, --priority {args.priority} (auto: real time up to "
          f"{scheduling.LIGHT_LOAD:g} samples/s, normal above):")
    print("  suits  samples/s  lost samples  lost poses  lag p50 ms  lag p99 ms  real time")
    for suits in args.suits:
        config = RunConfig(suits=suits, rate_hz=100.0, workers=args.workers, headless=True, calibrate=None,
                           priority=args.priority, credentials=credentials)
        probe = _measure(config, args.duration)
        lost_orientation, lost_ticks = _losses(probe, config)
        lag50, lag99, _ = _percentiles(probe.pose_lag)
        ok = lost_orientation == 0 and lost_ticks == 0 and lag99 <= REALTIME_P99_S * 1e3
        print(f"  {suits:5d}  {suits * 1500:9d}  {lost_orientation:12d}  {lost_ticks:10d}  {lag50:10.1f}  {lag99:10.1f}  {'yes' if ok else 'no'}")
        if not ok:
            break
        capacity = suits
    print(f"capacity{on}: {capacity} suits at 100 Hz in real time with zero loss on {os.cpu_count()} cores  [target >= 8]")
