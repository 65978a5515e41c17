"""Filter updates per second per core: our banks in batch mode beside the peers, one run.

First the cost of one ``bank.update`` call for k = 1, 15, 60, 1500 filters (the worker pool
calls with 8..60, re-estimation with 15), each also as a ratio to one plain numpy batched 7x7
matmul of the same k timed in the same run (the machine is shared: the ratio moves less than
the microseconds). Best of ``--repeats`` runs.

One update = one sample of one segment's filter. Ours run batched (``--suits`` suits x 15
segments per call, as the worker pool calls them); the peers run as their packages offer:
VQF's C++ batch call over one recording, imufusion's C update per sample called from Python,
the ahrs package's Python loops. CPU time of this process (time.process_time), single thread;
each of our figures is the best of ``--repeats`` runs (the machine is shared: others' load
only ever adds time).

    python benchmarks/bench_estimator_speed.py [--suits 100] [--calls 8] [--repeats 5] [--latency-only]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from margsuit.estimator import make_bank
from margsuit.estimator import quaternion as quat

SEGMENTS = 15
RATE = 100.0  # Hz


def synthetic_samples(count: int, seed: int = 0):
    """A turning sensor with noise: gyr (rad/s), acc (m/s^2), mag (uT), each (count, 3)."""
    rng = np.random.default_rng(seed)
    time_s = np.arange(count) / RATE
    rate = np.stack([np.sin(0.9 * time_s), 0.7 * np.cos(0.5 * time_s), 0.5 * np.sin(0.3 * time_s + 1.0)], axis=1)
    q = np.empty((count, 4))
    q_now = np.array([1.0, 0.0, 0.0, 0.0])
    for i in range(count):
        q_now = quat.normalize(quat.multiply(q_now, quat.from_rotation_vector(rate[i] / RATE)))
        q[i] = q_now
    conj = quat.conjugate(q)
    acc = quat.rotate(conj, np.array([0.0, 0.0, 9.81])) + rng.normal(0, 0.1, (count, 3))
    mag = quat.rotate(conj, np.array([0.0, 15.0, -40.0])) + rng.normal(0, 0.5, (count, 3))
    return rate + rng.normal(0, 0.01, (count, 3)), acc, mag


def cpu_seconds(run) -> float:
    start = time.process_time()
    run()
    return time.process_time() - start


def best_cpu_seconds(run, repeats: int) -> float:
    """The least CPU time of ``repeats`` runs (others' load only ever adds time)."""
    return min(cpu_seconds(run) for _ in range(repeats))


def call_microseconds(name: str, filters: int, calls: int, repeats: int) -> tuple[float, float]:
    """(us per update call of ``filters`` filters, us per (k, 7, 7) @ (k, 7, 7) matmul), best of repeats."""
    gyr, acc, mag = synthetic_samples(calls * repeats + 1)
    bank = make_bank(name, filters)
    idx = np.arange(filters)
    dt = np.full(filters, 1.0 / RATE)
    valid = np.ones(filters, bool)
    offsets = np.random.default_rng(1).normal(0, 0.01, (filters, 3))
    bank.update(idx, gyr[0] + offsets, acc[0] + offsets, mag[0] + offsets, dt, valid)  # initialisation
    samples = iter(range(1, calls * repeats + 1))

    def run_calls():
        for _ in range(calls):
            i = next(samples)
            bank.update(idx, gyr[i] + offsets, acc[i] + offsets, mag[i] + offsets, dt, valid)

    left, right = np.random.default_rng(2).normal(size=(2, filters, 7, 7))
    product = np.empty((filters, 7, 7))

    def run_matmuls():
        for _ in range(calls):
            np.matmul(left, right, out=product)

    return 1e6 * best_cpu_seconds(run_calls, repeats) / calls, 1e6 * best_cpu_seconds(run_matmuls, repeats) / calls


def bench_bank(name: str, filters: int, calls: int, repeats: int = 5) -> float:
    """Updates/s of one bank of ``filters`` filters, every filter stepped in each call; the best
    of ``repeats`` runs of ``calls`` calls (others' load only ever adds time)."""
    gyr, acc, mag = synthetic_samples(calls * repeats + 1)
    bank = make_bank(name, filters)
    idx = np.arange(filters)
    dt = np.full(filters, 1.0 / RATE)
    valid = np.ones(filters, bool)
    offsets = np.random.default_rng(1).normal(0, 0.01, (filters, 3))

    def step(i):
        bank.update(idx, gyr[i] + offsets, acc[i] + offsets, mag[i] + offsets, dt, valid)

    step(0)  # initialisation is not the steady state
    samples = iter(range(1, calls * repeats + 1))
    seconds = best_cpu_seconds(lambda: [step(next(samples)) for _ in range(calls)], repeats)
    return filters * calls / seconds


def bench_vqf(count: int) -> float:
    from vqf import VQF

    gyr, acc, mag = synthetic_samples(count)
    vqf = VQF(1.0 / RATE)
    return count / cpu_seconds(lambda: vqf.updateBatch(np.ascontiguousarray(gyr), np.ascontiguousarray(acc), np.ascontiguousarray(mag)))


def bench_imufusion(count: int) -> float:
    import imufusion

    gyr, acc, mag = synthetic_samples(count)
    gyr, acc = np.degrees(gyr), acc / 9.81
    ahrs = imufusion.Ahrs()

    def run():
        for i in range(count):
            ahrs.update(gyr[i], acc[i], mag[i])
            ahrs.get_quaternion()

    return count / cpu_seconds(run)


def bench_ahrs(kind: str, count: int) -> float:
    from ahrs.filters import EKF, Madgwick

    gyr, acc, mag = synthetic_samples(count)
    if kind == "ekf":
        return count / cpu_seconds(lambda: EKF(gyr=gyr, acc=-acc, mag=mag, frequency=RATE, frame="NED", magnetic_ref=60.0))
    return count / cpu_seconds(lambda: Madgwick(gyr=gyr, acc=acc, mag=mag, frequency=RATE, gain=0.12))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suits", type=int, default=100, help="suits of 15 segments in one batch (default 100)")
    parser.add_argument("--calls", type=int, default=8, help="batched calls per timed run (default 8)")
    parser.add_argument("--repeats", type=int, default=5, help="runs per figure, the best is kept (default 5)")
    parser.add_argument("--latency-only", action="store_true", help="only the per-call table")
    args = parser.parse_args(argv)
    filters = args.suits * SEGMENTS
    print(f"{'marins, k filters per call':28s} {'us/call':>9s} {'updates/s':>11s} {'us/matmul':>10s} {'call/matmul':>12s}")
    for k in (1, 15, 60, 1500):
        call, matmul = call_microseconds("marins", k, 300 if k <= 60 else 20, args.repeats)
        print(f"{'k = ' + str(k):28s} {call:9.1f} {k * 1e6 / call:11,.0f} {matmul:10.2f} {call / matmul:12.1f}")
    if args.latency_only:
        return 0
    print()
    rows = []
    for name, label in (("marins", "second approach, real-sensor"), ("marins-paper", "second approach, paper"), ("marins-first", "first approach (9 outputs)")):
        rows.append((name, f"batch {filters} filters, {label}", bench_bank(name, filters, args.calls, args.repeats)))
    rows.append(("marins", f"batch {SEGMENTS} filters (one suit)", bench_bank("marins", SEGMENTS, 200, args.repeats)))
    rows.append(("marins", "one filter per call", bench_bank("marins", 1, 500, args.repeats)))
    rows.append(("vqf 9D", "C++ batch over one recording", bench_vqf(20000)))
    rows.append(("imufusion", "C update per sample, from Python", bench_imufusion(20000)))
    rows.append(("ahrs EKF", "Python loop", bench_ahrs("ekf", 3000)))
    rows.append(("ahrs Madgwick", "Python loop", bench_ahrs("madgwick", 3000)))
    print(f"{'filter':14s} {'mode':48s} {'updates/s':>12s} {'us/update':>10s}")
    for name, mode, rate in rows:
        print(f"{name:14s} {mode:48s} {rate:12,.0f} {1e6 / rate:10.2f}")
    first, second = rows[2][2], rows[1][2]
    print(f"first approach costs {second / first:.2f}x the second approach (same process model, batch {filters})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
