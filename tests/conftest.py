"""Shared fixtures: a free Zenoh endpoint, a test session on loopback, the CLI as a subprocess."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import pytest

from margsuit.server.transport import bus


@pytest.fixture
def endpoint() -> str:
    """A loopback Zenoh endpoint on a port free right now."""
    return bus.free_tcp_endpoint()


@pytest.fixture
def http_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def margsuit_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "margsuit", *args]


def run_on_terminal(*args: str, interrupt_at: bytes | None = None, columns: int = 100, timeout_s: float = 120.0) -> tuple[str, int, bool]:
    """``margsuit ARGS`` with its stdin/stdout/stderr on a pseudo-terminal (as a user runs it: progress
    bars show only there). ``interrupt_at``: a regular expression; Ctrl-C (SIGINT) is sent once the
    output matches it. Returns the output, the exit code and whether Ctrl-C was sent."""
    import fcntl
    import pty
    import re
    import select
    import signal
    import struct
    import termios

    controller, terminal = pty.openpty()
    fcntl.ioctl(terminal, termios.TIOCSWINSZ, struct.pack("HHHH", 24, columns, 0, 0))  # a fresh pty is 0 columns wide
    process = subprocess.Popen(margsuit_command(*map(str, args)), stdin=terminal, stdout=terminal, stderr=terminal, close_fds=True)
    os.close(terminal)
    output, interrupted = b"", False
    try:
        while True:
            ready, _, _ = select.select([controller], [], [], timeout_s)
            assert ready, f"no output for {timeout_s} s: {output!r}"
            try:
                chunk = os.read(controller, 4096)
            except OSError:  # EIO: the process closed the terminal
                break
            if not chunk:
                break
            output += chunk
            if interrupt_at is not None and not interrupted and re.search(interrupt_at, output):
                process.send_signal(signal.SIGINT)
                interrupted = True
    finally:
        code = process.wait(60)
        os.close(controller)
    return output.decode(errors="replace"), code, interrupted


@pytest.fixture
def run_cli():
    """Run ``margsuit ARGS`` to completion; returns the CompletedProcess."""

    def run(*args: str, timeout: float = 60, **kwargs) -> subprocess.CompletedProcess:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        return subprocess.run(margsuit_command(*args), capture_output=True, text=True, timeout=timeout, env=env, **kwargs)

    return run


@pytest.fixture(scope="session", autouse=True)
def compiled_filters():
    """The filters compiled into numba's cache once, before any test starts a process that runs them."""
    from margsuit.estimator import warm_up

    warm_up()


def start_margsuit(*args: str) -> tuple[subprocess.Popen, list[str]]:
    """``margsuit ARGS`` started in the background; its output lines (stdout and stderr) collect
    in the returned list as they come, so a test can watch the log while it runs
    (``process.reader.join()`` once it has ended: every line is in)."""
    import threading

    process = subprocess.Popen(
        margsuit_command(*map(str, args)),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    output: list[str] = []
    process.reader = threading.Thread(target=lambda: output.extend(process.stdout), daemon=True)
    process.reader.start()
    return process, output
