"""The pool across machines: network namespaces joined by a bridge stand in for hosts on a LAN.

Machine ``a`` holds the bridge (10.77.0.1/24); machines b, c, ... hang off it by veth pairs
(10.77.0.2, .3, ...). Each runs with its own network stack (its loopback is not the others')
and its own host name, so nothing can pass over 127.0.0.1. Needs root and iproute2, as on CI
(skipped elsewhere, saying so). The plain-TCP recipes say ``--insecure`` (a bus beyond loopback
without credentials is refused otherwise); the studio's recipe uses credentials and TLS.
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path

import pytest
from mcap.reader import make_reader

from margsuit.skeleton.segments import SEGMENTS

from conftest import margsuit_command

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(os.geteuid() != 0, reason="network namespaces need root (CI runs these as root)"),
]

PORT = 7447  # each machine has its own stack: the port is free there whatever runs on this host
_serial = itertools.count()


@dataclass
class Machine:
    name: str  # also its host name
    netns: str
    address: str

    def command(self, *args: str) -> list[str]:
        """``margsuit ARGS`` run on this machine: in its namespace, under its own host name."""
        return ["ip", "netns", "exec", self.netns, "unshare", "--uts", "sh", "-c", 'hostname "$0" && exec "$@"',
                self.name, *margsuit_command(*args)]

    def start(self, log: Path, *args: str) -> subprocess.Popen:
        return subprocess.Popen(self.command(*args), stdout=log.open("w"), stderr=subprocess.STDOUT,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})


def _ip(*args: str) -> None:
    result = subprocess.run(["ip", *args], capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {result.stderr.strip()}")


@pytest.fixture
def lan():
    """``lan(n)``: machines a (10.77.0.1) and n others on one bridge; all removed afterwards."""
    if shutil.which("ip") is None or shutil.which("unshare") is None:
        pytest.fail("these tests need root, iproute2 (`ip`) and util-linux (`unshare`)")
    created: list[str] = []

    def make(others: int) -> list[Machine]:
        tag = f"ms{os.getpid() % 100000}{chr(ord('a') + next(_serial) % 26)}"  # <= 8 chars: veth names <= 15
        machines = [Machine(f"machine-{chr(ord('a') + i)}", f"{tag}-{chr(ord('a') + i)}", f"10.77.0.{i + 1}")
                    for i in range(others + 1)]
        for machine in machines:
            _ip("netns", "add", machine.netns)
            created.append(machine.netns)
            _ip("-n", machine.netns, "link", "set", "lo", "up")
        hub = machines[0].netns
        _ip("-n", hub, "link", "add", "br0", "type", "bridge")
        _ip("-n", hub, "addr", "add", f"{machines[0].address}/24", "dev", "br0")
        _ip("-n", hub, "link", "set", "br0", "up")
        for i, machine in enumerate(machines[1:]):
            port, peer = f"{tag}h{i}", f"{tag}p{i}"
            _ip("link", "add", port, "type", "veth", "peer", "name", peer)
            _ip("link", "set", port, "netns", hub)
            _ip("link", "set", peer, "netns", machine.netns)
            _ip("-n", hub, "link", "set", port, "master", "br0")
            _ip("-n", hub, "link", "set", port, "up")
            _ip("-n", machine.netns, "addr", "add", f"{machine.address}/24", "dev", peer)
            _ip("-n", machine.netns, "link", "set", peer, "up")
        return machines

    try:
        yield make
    finally:
        for netns in created:
            # Whatever a failed test left running in there (only our own processes live there).
            pids = subprocess.run(["ip", "netns", "pids", netns], capture_output=True, text=True).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except ProcessLookupError:
                    pass
            subprocess.run(["ip", "netns", "del", netns], capture_output=True)
        left = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
        assert not any(netns in left for netns in created), left


def _stop(process: subprocess.Popen, timeout: float = 20) -> int:
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
    try:
        return process.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
        raise


def _wait_for_line(log: Path, text: str, process: subprocess.Popen, timeout: float = 40) -> str:
    """The first line of the log containing ``text``; fails if none comes (a silent hang)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for line in log.read_text().splitlines():
            if text in line:
                return line
        if process.poll() is not None:
            break
        time.sleep(0.2)
    pytest.fail(f"no line with {text!r} (exit code {process.poll()}):\n{log.read_text()[-3000:]}")


def read_recording(path: Path):
    """Per segment: imu seqs, orientation (seq, worker, t_ns) and the sample times; worker healths; poses."""
    imu: dict[str, dict[int, int]] = defaultdict(dict)
    orientations: dict[str, list[tuple[int, str, int]]] = defaultdict(list)
    health: list[dict] = []
    poses = 0
    with path.open("rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            parts = channel.topic.split("/")
            if len(parts) < 3 or parts[0] != "margsuit":
                continue
            data = json.loads(message.data)
            if parts[2] == "imu":
                imu[parts[3]][data["seq"]] = data["t_ns"]
            elif parts[2] == "orientation":
                orientations[parts[3]].append((data["seq"], data["worker"], data["t_ns"]))
            elif parts[2] == "status":
                health.extend(data.get("workers", []))
            elif parts[2] == "pose":
                poses += 1
    return imu, orientations, health, poses


def test_a_worker_listens_where_the_others_can_reach_it(lan):
    """Its default listen endpoint is on the interface that reaches --connect (gossiped to peers)."""
    _, b = lan(1)
    code = ("import sys; from margsuit.server.transport import bus; "
            "print(*(bus.listen_towards([e]) for e in sys.argv[1:]))")
    out = subprocess.run(["ip", "netns", "exec", b.netns, sys.executable, "-c", code,
                          "tcp/10.77.0.1:7447", "tcp/192.0.2.1:7447", "tcp/127.0.0.1:7447", "tls/10.77.0.1:7447"],
                         capture_output=True, text=True, check=True).stdout.split()
    # The LAN address; no route yet: every interface; a run on this machine: loopback; TLS stays TLS.
    assert out == [f"tcp/{b.address}:0", "tcp/0.0.0.0:0", "tcp/127.0.0.1:0", f"tls/{b.address}:0"]


def test_a_worker_on_another_machine_does_all_the_estimation(lan, tmp_path):
    """README's recipe: `run --workers 0 --listen tcp/0.0.0.0:P` on a, `worker --connect` on b."""
    a, b = lan(1)
    recording = tmp_path / "x.mcap"
    run = a.start(tmp_path / "run.log", "run", "--headless", "--workers", "0", "--listen", f"tcp/0.0.0.0:{PORT}",
                  "--duration", "4", "--record", str(recording), "--insecure")
    # No estimator anywhere yet: the run says what it waits for, and for which command.
    waiting = _wait_for_line(tmp_path / "run.log", "waiting for estimator workers", run)
    assert f"margsuit worker --connect tcp/<this machine's address>:{PORT}" in waiting
    worker = b.start(tmp_path / "worker.log", "worker", "--connect", f"tcp/{a.address}:{PORT}", "--insecure")
    try:
        assert run.wait(timeout=90) == 0, (tmp_path / "run.log").read_text()[-3000:]
    finally:
        _stop(run)
        worker_code = _stop(worker)
    worker_log = (tmp_path / "worker.log").read_text()
    assert worker_code == 0, worker_log[-3000:]
    assert f"connected to tcp/{a.address}:{PORT}" in worker_log

    imu, orientations, health, poses = read_recording(recording)
    assert set(imu) == set(SEGMENTS)
    for segment in SEGMENTS:
        seqs = {seq for seq, _, _ in orientations[segment]}
        # The source waited for the remote worker: even the first sample has its orientation.
        assert min(imu[segment]) in seqs, segment
        assert len(seqs & set(imu[segment])) >= 0.99 * len(imu[segment]) >= 300, (segment, len(seqs), len(imu[segment]))
        workers = {worker for _, worker, _ in orientations[segment]}
        assert len(workers) == 1 and workers.pop().startswith("machine-b-"), (segment, workers)
    # The worker's health, in the recording, names the machine it runs on; no worker ran on a.
    assert health and {h["host"] for h in health} == {"machine-b"}
    assert max(len(h["segments"]) for h in health) == len(SEGMENTS)
    assert poses >= 300


def test_two_workers_on_two_other_machines_share_the_segments(lan, tmp_path):
    """Workers on b and c see each other (they gossip reachable addresses) and split the suit.

    With the workers listening on loopback, each saw only itself and a: both ran 8 segments, 5
    of them twice, and a segment handed to "the other" was run by nobody.
    """
    a, b, c = lan(2)
    recording = tmp_path / "x.mcap"
    endpoint = f"tcp/{a.address}:{PORT}"
    workers = [m.start(tmp_path / f"{m.name}.log", "worker", "--connect", endpoint, "--insecure") for m in (b, c)]
    run = a.start(tmp_path / "run.log", "run", "--headless", "--workers", "0", "--listen", endpoint,
                  "--duration", "6", "--record", str(recording), "--insecure")
    try:
        assert run.wait(timeout=90) == 0, (tmp_path / "run.log").read_text()[-3000:]
    finally:
        _stop(run)
        codes = [_stop(worker) for worker in workers]
    assert codes == [0, 0], [(tmp_path / f"{m.name}.log").read_text()[-2000:] for m in (b, c)]

    imu, orientations, health, _ = read_recording(recording)
    assert set(orientations) == set(SEGMENTS)
    # The steady state, the last 2 s: one worker per segment, every sample estimated once.
    end_ns = max(t for times in imu.values() for t in times.values())
    owner: dict[str, str] = {}
    for segment in SEGMENTS:
        late = [(seq, worker) for seq, worker, t_ns in orientations[segment] if t_ns > end_ns - 2e9]
        late_imu = {seq for seq, t_ns in imu[segment].items() if t_ns > end_ns - 2e9}
        seq_counts = Counter(seq for seq, _ in late)
        assert max(seq_counts.values()) == 1, (segment, seq_counts.most_common(3))
        assert len(late_imu & set(seq_counts)) >= 0.99 * len(late_imu) >= 150, (segment, len(seq_counts), len(late_imu))
        owners = {worker for _, worker in late}
        assert len(owners) == 1, (segment, owners)
        owner[segment] = owners.pop()
    per_worker = Counter(owner.values())
    assert {w.rsplit("-", 2)[0] for w in per_worker} == {"machine-b", "machine-c"}, per_worker
    assert sorted(per_worker.values()) == [7, 8], per_worker
    # Each worker's own health agrees: the two sets are disjoint and cover the suit.
    last = {h["worker"]: set(h["segments"]) for h in health}
    assert len(last) == 2 and set.union(*last.values()) == {f"suit0/{s}" for s in SEGMENTS}
    assert not set.intersection(*last.values())


def test_a_run_connects_out_to_a_worker_that_listens(lan, tmp_path):
    """`run --connect` spans machines the other way: b only listens, a (on loopback) dials out."""
    a, b = lan(1)
    recording = tmp_path / "x.mcap"
    endpoint = f"tcp/{b.address}:{PORT}"
    worker = b.start(tmp_path / "worker.log", "worker", "--listen", endpoint, "--insecure")
    run = a.start(tmp_path / "run.log", "run", "--headless", "--workers", "0", "--connect", endpoint,
                  "--duration", "4", "--record", str(recording), "--insecure")
    try:
        assert run.wait(timeout=90) == 0, (tmp_path / "run.log").read_text()[-3000:]
    finally:
        _stop(run)
        worker_code = _stop(worker)
    assert worker_code == 0, (tmp_path / "worker.log").read_text()[-3000:]
    assert f"connected to {endpoint}" in (tmp_path / "run.log").read_text()
    imu, orientations, health, poses = read_recording(recording)
    for segment in SEGMENTS:
        seqs = {seq for seq, _, _ in orientations[segment]}
        assert min(imu[segment]) in seqs, segment
        assert len(seqs & set(imu[segment])) >= 0.99 * len(imu[segment]) >= 300, (segment, len(seqs), len(imu[segment]))
    assert {h["host"] for h in health} == {"machine-b"} and poses >= 300


@pytest.mark.parametrize(
    "host, reasons",
    [
        ("10.77.0.99", ("no route to host", "timed out")),  # on the LAN, but no such machine
        ("192.0.2.1", ("network is unreachable",)),  # no route from machine b
        ("10.77.0.1", ("connection refused",)),  # the machine is up, nothing listens
    ],
)
def test_a_worker_that_cannot_reach_its_endpoint_says_so_and_stops_on_ctrl_c(lan, tmp_path, host, reasons):
    _, b = lan(1)
    log = tmp_path / "worker.log"
    endpoint = f"tcp/{host}:{PORT}"
    worker = b.start(log, "worker", "--connect", endpoint, "--insecure")
    try:
        line = _wait_for_line(log, "cannot reach", worker)
    finally:
        code = _stop(worker)
    assert endpoint in line and "still trying" in line, line
    assert any(reason in line for reason in reasons), line
    assert code == 0 and "Traceback" not in log.read_text(), log.read_text()[-3000:]


def test_a_run_whose_connect_endpoint_is_down_warns_and_runs_on(lan, tmp_path):
    a, _ = lan(1)
    log = tmp_path / "run.log"
    run = a.start(log, "run", "--headless", "--workers", "1", "--listen", f"tcp/{a.address}:{PORT}",
                  "--connect", "tcp/10.77.0.2:7000", "--duration", "3", "--insecure")
    try:
        line = _wait_for_line(log, "cannot reach", run)
        assert run.wait(timeout=60) == 0, log.read_text()[-3000:]
    finally:
        _stop(run)
    assert "tcp/10.77.0.2:7000" in line and "connection refused" in line, line


def test_the_studio_recipe_admits_its_worker_and_nobody_else(lan, tmp_path):
    """docs/several-machines.md end to end: credentials made once, the server folder on a, the worker
    folder on b; c tries without credentials (plain TCP, --insecure) and with another studio's. Only
    b estimates; c is never connected, and the plain bus is refused without --insecure."""
    from margsuit.server.transport.security import make_credentials

    a, b, c = lan(2)
    make_credentials(str(tmp_path / "studio"))
    make_credentials(str(tmp_path / "other"))
    recording = tmp_path / "x.mcap"
    endpoint = f"tls/{a.address}:{PORT}"
    refused = subprocess.run(a.command("run", "--headless", "--listen", f"tcp/0.0.0.0:{PORT}", "--duration", "1"),
                             capture_output=True, text=True, timeout=60)
    assert refused.returncode == 2 and "--credentials" in refused.stderr and "--insecure" in refused.stderr, refused.stderr
    run = a.start(tmp_path / "run.log", "run", "--headless", "--workers", "0", "--listen", f"tls/0.0.0.0:{PORT}",
                  "--credentials", str(tmp_path / "studio" / "server"), "--duration", "4", "--record", str(recording))
    waiting = _wait_for_line(tmp_path / "run.log", "waiting for estimator workers", run)
    assert f"tls/<this machine's address>:{PORT} --credentials" in waiting
    intruders = [c.start(tmp_path / "plain.log", "worker", "--connect", f"tcp/{a.address}:{PORT}", "--insecure"),
                 c.start(tmp_path / "other.log", "worker", "--connect", endpoint,
                         "--credentials", str(tmp_path / "other" / "worker"))]
    for name, intruder in zip(("plain.log", "other.log"), intruders):
        _wait_for_line(tmp_path / name, "cannot reach", intruder)  # tried, and refused
    worker = b.start(tmp_path / "worker.log", "worker", "--connect", endpoint,
                     "--credentials", str(tmp_path / "studio" / "worker"))
    try:
        assert run.wait(timeout=90) == 0, (tmp_path / "run.log").read_text()[-3000:]
    finally:
        _stop(run)
        codes = [_stop(process) for process in (worker, *intruders)]
    assert codes == [0, 0, 0], [(tmp_path / name).read_text()[-2000:] for name in ("worker.log", "plain.log", "other.log")]
    assert f"connected to {endpoint}" in (tmp_path / "worker.log").read_text()
    for name in ("plain.log", "other.log"):
        assert "connected to" not in (tmp_path / name).read_text(), name
    imu, orientations, health, poses = read_recording(recording)
    for segment in SEGMENTS:
        seqs = {seq for seq, _, _ in orientations[segment]}
        assert min(imu[segment]) in seqs, segment  # nothing lost: even the first sample was estimated
        assert len(seqs & set(imu[segment])) >= 0.99 * len(imu[segment]) >= 300, (segment, len(seqs), len(imu[segment]))
        assert all(worker.startswith("machine-b-") for _, worker, _ in orientations[segment]), segment
    assert {h["host"] for h in health} == {"machine-b"} and poses >= 300
