"""Real-time scheduling for the pipeline's stage processes, where the OS allows it.

On a loaded machine a stage that is ready to run waits for a core behind unrelated processes;
that wait, not the work, is most of the pipeline's p99 latency. Stages therefore ask Linux for
round-robin real-time scheduling (SCHED_RR), all at the same priority, as audio servers do.
Threads inherit the policy of the thread that creates them, so a stage asks before it opens
its Zenoh session. The kernel keeps 5 % of every second for other tasks
(/proc/sys/kernel/sched_rt_runtime_us), so a stage that runs away cannot lock the machine up.

Near saturation, though, a busy stage under SCHED_RR keeps its core for whole round-robin
slices and the other stages fall behind (poses are lost), where normal priority would share the
cores. So ``auto`` asks for real time only while the pipeline is well below saturation
(LIGHT_LOAD samples/s or fewer). All stages share one priority: a higher-ranked stage's Zenoh
threads would keep the lower ones off the cores.

Policies: ``auto`` (real-time for a light pipeline when permitted: root, CAP_SYS_NICE or an
rtprio limit; else normal), ``realtime`` (required: an error when not permitted), ``normal``.
"""

from __future__ import annotations

import os

from margsuit.errors import UserError

POLICIES = ("auto", "realtime", "normal")
RT_PRIORITY = 10  # of 1-99: above every ordinary task, below the kernel's own real-time threads
LIGHT_LOAD = 15000.0  # samples/s: 10 suits of 15 sensors at 100 Hz


def realtime_permitted() -> bool:
    """Whether this process may use SCHED_RR (tried on the calling thread, then undone)."""
    if not hasattr(os, "sched_setscheduler"):
        return False
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(RT_PRIORITY))
    except OSError:
        return False
    os.sched_setscheduler(0, policy, param)
    return True


def resolve(policy: str, samples_per_s: float = 0.0) -> str:
    """The policy stages will apply, ``realtime`` or ``normal``; UserError for a bad request.

    ``samples_per_s``: the pipeline's expected load, for ``auto``.
    """
    if policy not in POLICIES:
        raise UserError(f"unknown priority {policy!r}: choose one of {', '.join(POLICIES)}")
    if policy == "normal" or (policy == "auto" and samples_per_s > LIGHT_LOAD):
        return "normal"
    if realtime_permitted():
        return "realtime"
    if policy == "realtime":
        raise UserError(
            "real-time scheduling is not permitted here (needs root, CAP_SYS_NICE or an rtprio limit "
            "in /etc/security/limits.conf); use --priority normal"
        )
    return "normal"


def apply(policy: str, reset_on_fork: bool = False) -> str:
    """Put the calling thread (and the threads it creates later) under ``policy``.

    ``reset_on_fork``: processes started from here begin at normal scheduling (and choose
    their own). Returns the policy in effect.
    """
    if policy != "realtime" or not hasattr(os, "sched_setscheduler"):
        return "normal"
    flags = os.SCHED_RESET_ON_FORK if reset_on_fork else 0
    try:
        os.sched_setscheduler(0, os.SCHED_RR | flags, os.sched_param(RT_PRIORITY))
    except OSError as error:
        return f"normal ({error.strerror})"
    return "realtime"


def current(pid: int = 0) -> str:
    """``realtime`` when ``pid`` (0: this thread) runs SCHED_RR or SCHED_FIFO, else ``normal``."""
    policy = os.sched_getscheduler(pid) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
    return "realtime" if policy in (os.SCHED_RR, os.SCHED_FIFO) else "normal"
