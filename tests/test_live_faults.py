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

from margsuit.server import bus, messages
from margsuit.server.messages import Orientation, Status

from conftest import margsuit_command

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
