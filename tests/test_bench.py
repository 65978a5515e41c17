"""`margsuit bench` as a user runs it: a short real run of both parts, and bad arguments."""

from __future__ import annotations

import re

import pytest


def test_a_short_bench_prints_latency_and_a_capacity_that_follows_its_rows(run_cli):
    result = run_cli("bench", "--duration", "1", "--suits", "1", timeout=180)
    assert result.returncode == 0, result.stderr[-2000:]
    out = result.stdout
    assert re.search(r"on \d+ cores", out)
    assert re.search(r"baseline: bare bus one hop.*p99 [\d.]+ ms", out)
    assert "floor: a bare thread" in out and "floor: a thread that never sleeps" in out
    # latency under normal stages at least, from the slot time and from the bus, with the losses
    assert re.search(r"normal   stages: slot p50 [\d.]+ .* p99 [\d.]+ .* max [\d.]+", out)
    assert len(re.findall(r"bus  p50 [\d.]+ \([\d.]+x bus\)  p99 [\d.]+", out)) >= 1
    assert re.search(r"lost \d+ samples, \d+ poses", out)
    # one capacity row for 1 suit (1500 samples/s) and the verdict line
    row = re.search(r"^\s+1\s+1500\s+(\d+)\s+(\d+)\s+[\d.]+\s+([\d.]+)\s+(yes|no)$", out, re.MULTILINE)
    assert row, out
    lost_samples, lost_poses, lag_p99, verdict = int(row[1]), int(row[2]), float(row[3]), row[4]
    # the verdict is what the row's figures say, and the capacity is the last suit count passed
    assert verdict == ("yes" if lost_samples == lost_poses == 0 and lag_p99 <= 100.0 else "no")
    assert re.search(rf"capacity: {1 if verdict == 'yes' else 0} suits at 100 Hz", out)


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (("--suits", "0"), "--suits"),
        (("--duration", "-1"), "--duration"),
        (("--workers", "0"), "--workers"),
        (("--only", "everything"), "--only"),
    ],
)
def test_bad_bench_arguments_are_one_line(run_cli, args, named):
    result = run_cli("bench", "--only", "capacity", *args) if "--only" not in args else run_cli("bench", *args)
    assert result.returncode == 2
    assert named in result.stderr and "Traceback" not in result.stderr
    assert "capacity," not in result.stdout  # refused before anything ran
