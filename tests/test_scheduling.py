"""Stage scheduling: ``--priority realtime`` puts every thread of every stage under SCHED_RR."""

from __future__ import annotations

import os
import subprocess
import time

import pytest

from margsuit.server.pipeline import scheduling

from conftest import margsuit_command

pytestmark = pytest.mark.slow


def _stage_threads(parent: int) -> dict[int, list[int]]:
    """Thread ids of every child process of ``parent``."""
    children = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            if ppid == parent:
                children[int(entry)] = [int(t) for t in os.listdir(f"/proc/{entry}/task")]
        except (OSError, ValueError):
            continue
    return children


def _policies_while_running(endpoint: str, priority: str) -> dict[int, set[str]]:
    process = subprocess.Popen(
        margsuit_command("run", "--headless", "--duration", "6", "--listen", endpoint, "--priority", priority),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        time.sleep(4.0)  # stages up and their Zenoh sessions open
        policies: dict[int, set[str]] = {}
        for pid, threads in _stage_threads(process.pid).items():
            with open(f"/proc/{pid}/cmdline") as f:
                if "multiprocessing.spawn" not in f.read():
                    continue  # multiprocessing's resource tracker is not a stage
            seen = set()
            for tid in threads:
                try:
                    seen.add(scheduling.current(tid))
                except OSError:
                    pass  # a thread that ended meanwhile
            policies[pid] = seen
        output, _ = process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 0, output[-3000:]
    assert f"({'realtime' if priority == 'realtime' else 'normal'} scheduling)" in output, output[-3000:]
    return policies


@pytest.mark.skipif(not scheduling.realtime_permitted(), reason="this machine does not permit SCHED_RR (root, CAP_SYS_NICE or an rtprio limit)")
def test_realtime_stages_run_every_thread_under_sched_rr(endpoint):
    policies = _policies_while_running(endpoint, "realtime")
    assert len(policies) >= 5, policies  # recorder, pose, 2 workers, source
    assert all(seen == {"realtime"} for seen in policies.values()), policies


def test_realtime_is_refused_in_one_line_where_the_os_does_not_permit_it(endpoint):
    # setpriv drops CAP_SYS_NICE (the rtprio limit is 0 here), so even root may not use SCHED_RR
    command = ["setpriv", "--bounding-set", "-sys_nice", "--inh-caps", "-sys_nice", "--"]
    command += margsuit_command("run", "--headless", "--duration", "1", "--listen", endpoint, "--priority", "realtime")
    result = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stderr[-2000:]
    assert "real-time scheduling is not permitted" in result.stderr
    assert "Traceback" not in result.stderr


def test_normal_stages_stay_normal(endpoint):
    policies = _policies_while_running(endpoint, "normal")
    assert len(policies) >= 5, policies
    assert all(seen == {"normal"} for seen in policies.values()), policies


def test_an_unknown_priority_is_refused(run_cli, endpoint):
    result = run_cli("run", "--headless", "--duration", "1", "--listen", endpoint, "--priority", "fastest")
    assert result.returncode == 2
    assert "--priority" in result.stderr and "Traceback" not in result.stderr


def test_auto_is_real_time_for_a_light_pipeline_only():
    light = scheduling.resolve("auto", samples_per_s=scheduling.LIGHT_LOAD)
    assert light == ("realtime" if scheduling.realtime_permitted() else "normal")
    assert scheduling.resolve("auto", samples_per_s=scheduling.LIGHT_LOAD + 1) == "normal"
    assert scheduling.resolve("normal") == "normal"


def test_a_run_says_which_scheduling_auto_chose(endpoint, run_cli):
    heavy = run_cli("run", "--headless", "--duration", "1", "--listen", endpoint, "--suits", "11", timeout=90)
    assert heavy.returncode == 0, heavy.stderr[-3000:]
    assert "(normal scheduling)" in heavy.stderr, heavy.stderr[-3000:]
