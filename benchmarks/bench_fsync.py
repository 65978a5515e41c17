"""What the recorder's fsync on every flush costs (issue 16), in one run: on and off, alternately.

    python benchmarks/bench_fsync.py [--suits 8] [--rate 100] [--seconds 5] [--repeats 2] [--dir DIR]

The publisher of benchmarks/bench_recording.py (imu + orientation of 15 segments and a pose per
suit and tick, paced at --rate) feeds a RecorderService in this process, once with the flushes
synced (os.fsync, as the recorder runs) and once without, --repeats times each, alternately.
Reports messages sent, written and lost, the writer's largest backlog, and the time the syncs
took: per flush (p50, max) and the share of the writer thread's wall time. ``--dir``: where the
files go (default a temporary folder; give one on the disk a studio records to).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_recording import record_session  # noqa: E402


class TimedSync:
    """os.fsync (or nothing), timing each call."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.seconds: list[float] = []

    def __call__(self, descriptor: int) -> None:
        started = time.perf_counter()
        if self.enabled:
            os.fsync(descriptor)
        self.seconds.append(time.perf_counter() - started)


def record_once(suits: int, rate_hz: float, seconds: float, folder: str, synced: bool) -> str:
    path = os.path.join(folder, f"fsync-{'on' if synced else 'off'}-{time.monotonic_ns()}.mcap")
    sync = TimedSync(synced)
    run = record_session(suits, rate_hz, seconds, path, sync=sync)
    os.remove(path)
    ms = np.array(sync.seconds) * 1e3
    return (f"fsync {'on ' if synced else 'off'}: sent {run.sent}, written {run.written}, lost {run.sent - run.written}, "
            f"largest backlog {run.backlog} messages, file {run.size / 1e6:.1f} MB; {len(ms)} syncs, p50 {np.median(ms):.2f} ms, "
            f"max {ms.max():.2f} ms, {ms.sum() / 1e3 / run.elapsed_s * 100:.2f} % of the writer's {run.elapsed_s:.1f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suits", type=int, default=8)
    parser.add_argument("--rate", type=float, default=100.0)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--dir", default=None, help="folder for the files (default: a temporary one)")
    args = parser.parse_args()
    folder = args.dir or tempfile.mkdtemp(prefix="margsuit-fsync-")
    print(f"recording {args.suits} suits x 15 sensors x {args.rate:g} Hz for {args.seconds:g} s to {folder}, "
          f"fsync on and off alternately, {args.repeats} times each")
    for _ in range(args.repeats):
        for synced in (True, False):
            print(record_once(args.suits, args.rate, args.seconds, folder, synced), flush=True)


if __name__ == "__main__":
    main()
