"""The CPU scheduling policy of a mission's processes (`auro up --sched`).

A mission is throughput work: 17 processes on two cores hand samples to one another, and each
hand-over wakes a thread (zenoh's tx and rx threads, the event loop). Under Linux's default policy
(SCHED_OTHER) a woken thread may preempt the one that woke it, so a zenoh put that costs 20-40 us
of CPU took 130 to 1000 us of wall time in a 3-robot mission: the caller was preempted and waited
for a core again. SCHED_BATCH (as `chrt -b 0`) keeps the nice value and the fair share but drops
wake-up preemption: the same puts took 20 to 600 us, and 3-robot missions ran 17 % faster (4
interleaved pairs, `README.md`, "Speed"). It needs no privilege. The policy is set on the thread
that starts the mission, before it starts anything, and every process it starts inherits it
(fork and exec keep a thread's policy, and each process's threads inherit its main thread's).
"""

from __future__ import annotations

import logging
import os

log = logging.getLogger("auro.sched")

POLICIES = ("batch", "normal")


def apply(policy: str) -> str | None:
    """Give the calling thread `policy` (one of POLICIES), nice value unchanged; None when it is
    set, else why not (a platform without the policy, or the kernel's refusal): the mission then
    runs under the policy it has, which changes its speed and nothing else."""
    if policy not in POLICIES:
        raise ValueError(f"scheduling policy must be one of {', '.join(POLICIES)}, got {policy!r}")
    if not hasattr(os, "sched_setscheduler"):
        return "this platform has no sched_setscheduler"
    code = os.SCHED_BATCH if policy == "batch" else os.SCHED_OTHER
    try:
        os.sched_setscheduler(0, code, os.sched_param(0))
    except OSError as exc:
        return f"sched_setscheduler refused: {exc}"
    return None


def current() -> str:
    """The calling thread's policy as POLICIES name it ("other" for anything else)."""
    if not hasattr(os, "sched_getscheduler"):
        return "other"
    code = os.sched_getscheduler(0)
    return {os.SCHED_BATCH: "batch", os.SCHED_OTHER: "normal"}.get(code, "other")
