"""``margsuit run`` under the faults a user meets live: bad serial ports, signals at every phase, dead workers.

Real processes, a real Zenoh bus on loopback (multicast scouting off), real pseudo-terminals.
"""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time

import pytest

from margsuit.server.transport import bus, messages
from margsuit.server.transport.messages import Orientation, Status

from conftest import margsuit_command, start_margsuit

pytestmark = pytest.mark.slow


def _one_error_line(result, message: str) -> None:
    assert result.returncode == 2, (result.returncode, result.stderr[-3000:])
    assert "Traceback" not in result.stderr, result.stderr[-3000:]
    errors = [line for line in result.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and message in errors[0], result.stderr[-3000:]


@pytest.mark.parametrize("port, message", [
    ("{tmp}/no-such-port", "does not exist"),
    ("{tmp}/a-file", "is not a serial port"),
    ("{tmp}", "is not a serial port"),
])
def test_a_serial_port_that_is_no_port_is_refused_before_anything_starts(run_cli, endpoint, tmp_path, port, message):
    (tmp_path / "a-file").write_text("not a tty\n")
    port = port.format(tmp=tmp_path)
    result = run_cli("run", "--headless", "--duration", "5", "--source", f"serial:{port}", "--listen", endpoint)
    _one_error_line(result, message)
    assert "running" not in result.stderr  # refused before the stages start


def test_a_port_the_source_stage_cannot_open_is_one_line_and_exit_2(run_cli, endpoint):
    """/dev/null passes the up-front check (a character device) but is no tty: the source stage's
    UserError ends the run with exit 2 and one line, not a traceback and exit 0."""
    result = run_cli("run", "--headless", "--duration", "20", "--source", "serial:/dev/null", "--listen", endpoint, timeout=60)
    _one_error_line(result, "cannot open serial port /dev/null")


def test_a_baud_rate_beyond_a_c_int_is_refused(run_cli, endpoint):
    result = run_cli("run", "--headless", "--duration", "1", "--source", "serial:/dev/null@99999999999", "--listen", endpoint)
    _one_error_line(result, "bad baud rate")


def _children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return [int(p) for p in out.split()]


def _alive(pids) -> list[int]:
    alive = []
    for pid in pids:
        try:
            with open(f"/proc/{pid}/status") as f:
                if "zombie" not in f.read():
                    alive.append(pid)
        except FileNotFoundError:
            pass
    return alive


@pytest.mark.parametrize("started", [3, 5])  # resource tracker + recorder + pose; + the workers
@pytest.mark.parametrize("signal_number", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_to_the_group_while_the_stages_start_stops_cleanly(tmp_path, endpoint, signal_number, started):
    """Ctrl-C in a terminal signals every process of the group, stages that are still importing too."""
    process = subprocess.Popen(
        margsuit_command("run", "--headless", "--listen", endpoint, "--record", str(tmp_path / "early.mcap")),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and len(_children(process.pid)) < started and process.poll() is None:
        time.sleep(0.01)
    stages = _children(process.pid)
    assert len(stages) >= started, stages
    os.killpg(process.pid, signal_number)
    out, _ = process.communicate(timeout=40)
    assert process.returncode == 0, out[-3000:]
    assert "Traceback" not in out and "KeyboardInterrupt" not in out, out[-3000:]
    deadline = time.monotonic() + 10
    while _alive(stages) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _alive(stages), f"stages left running: {_alive(stages)}"


def test_a_second_ctrl_c_during_the_drain_still_finishes_the_file(tmp_path, endpoint):
    """An impatient user presses Ctrl-C twice: the second one must not cut the orderly stop short
    (it raised KeyboardInterrupt inside the stop: the stages were never told to stop, the run hung
    joining them and the recording was left unfinished)."""
    from mcap.reader import make_reader

    path = tmp_path / "twice.mcap"
    process = subprocess.Popen(
        margsuit_command("run", "--headless", "--record", str(path), "--listen", endpoint),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and (not path.exists() or path.stat().st_size < 20_000):
            time.sleep(0.2)
        os.killpg(process.pid, signal.SIGINT)
        time.sleep(0.3)  # inside the drain (DRAIN_S) or the stages' join
        os.killpg(process.pid, signal.SIGINT)
        out, _ = process.communicate(timeout=40)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    assert process.returncode == 0, out[-3000:]
    assert "Traceback" not in out, out[-3000:]
    with open(path, "rb") as f:
        assert make_reader(f).get_summary() is not None, "the file was not finished"


def test_the_only_worker_killed_is_started_again_and_tracking_resumes(endpoint):
    """kill -9 of the one worker of `--workers 1`: the stage is started again and every segment gets
    orientations from it."""
    from margsuit.skeleton.segments import SEGMENTS

    process, output = start_margsuit("run", "--headless", "--duration", "40", "--workers", "1", "--listen", endpoint)
    owners: dict[str, str] = {}
    pids: dict[str, int] = {}
    lock = threading.Lock()

    def on_orientation(sample):
        message = messages.decode(Orientation, sample.payload.to_bytes())
        with lock:
            owners[str(sample.key_expr).rsplit("/", 1)[-1]] = message.worker

    def on_status(sample):
        with lock:
            for worker in messages.decode(Status, sample.payload.to_bytes()).workers:
                pids[worker.worker] = worker.pid

    def wait_until(predicate, timeout_s: float = 40) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with lock:
                if predicate():
                    return True
            time.sleep(0.1)
        return False

    try:
        with bus.open_session(connect=[endpoint]) as session:
            subscribers = [session.declare_subscriber("margsuit/suit0/orientation/*", on_orientation),
                           session.declare_subscriber("margsuit/suit0/status", on_status)]
            assert wait_until(lambda: len(owners) == len(SEGMENTS) and set(owners.values()) <= set(pids)), \
                f"the pool never came up: {owners}, {pids}\n{''.join(output)[-3000:]}"
            with lock:
                (victim,) = set(owners.values())
            os.kill(pids[victim], signal.SIGKILL)
            with lock:
                owners.clear()
            assert wait_until(lambda: len(owners) == len(SEGMENTS) and victim not in owners.values()), \
                f"no worker took the segments over: {owners}\n{''.join(output)[-3000:]}"
            for subscriber in subscribers:
                subscriber.undeclare()
    finally:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout=30)
        finally:
            if process.poll() is None:
                process.kill()
        process.reader.join(timeout=5)
    log = "".join(output)
    assert process.returncode == 0, log[-3000:]
    assert "worker0" in log and "killed by signal 9; starting it again" in log, log[-3000:]


@pytest.mark.parametrize("signal_number", [signal.SIGINT, signal.SIGTERM])
def test_an_external_worker_leaves_the_pool_cleanly_on_a_signal(endpoint, signal_number):
    """`margsuit worker` stopped by Ctrl-C or by a service manager's SIGTERM: exit 0, token withdrawn."""
    with bus.open_session(listen=[endpoint]) as session:
        worker = subprocess.Popen(margsuit_command("worker", "--connect", endpoint, "--id", "remote-x"),
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

        def members() -> set[str]:
            return {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in session.liveliness().get(bus.WORKER_TOKENS) if r.ok}

        try:
            deadline = time.monotonic() + 30
            while "remote-x" not in members() and time.monotonic() < deadline:
                time.sleep(0.1)
            assert "remote-x" in members()
            worker.send_signal(signal_number)
            out, _ = worker.communicate(timeout=20)
        finally:
            if worker.poll() is None:
                worker.kill()
                worker.wait()
        assert worker.returncode == 0, out[-3000:]
        assert "Traceback" not in out, out[-3000:]
        assert "remote-x" not in members()


def test_several_suits_from_one_serial_hub_are_refused(run_cli, endpoint, tmp_path):
    """One hub feeds suit0 only: --suits 3 made two suits that the pool and the viewer waited for in vain."""
    import pty

    master, slave = pty.openpty()
    try:
        result = run_cli("run", "--headless", "--duration", "2", "--suits", "3", "--source", f"serial:{os.ttyname(slave)}",
                         "--listen", endpoint)
    finally:
        os.close(slave)
        os.close(master)
    _one_error_line(result, "one hub is one suit")
