"""Best-effort real-time set-up of the loop thread (docs/DESIGN.md §5.6).

Each step is tried on its own and reported; a refused step (no CAP_SYS_NICE, no
RLIMIT_MEMLOCK, not Linux, …) is skipped with a warning and the run continues — a
controller that runs a little jittery is better than one that refuses to start on a
developer laptop. What happened is recorded in ``summary.json`` (``rt_setup``).

Order matters: threads inherit the scheduling policy and the CPU mask of the thread that
creates them, so the helpers (CAN logger, status line, an in-process real-time simulator)
are started *before* :func:`apply` (they do not inherit the loop's CPU pinning) and then
given SCHED_FIFO priorities *below* the loop's by :func:`helper_threads` — all Python
threads share the GIL, and a GIL holder preempted by an ordinary process would stall the
loop (priority inversion).

Steps:

1. ``SCHED_FIFO`` at ``priority`` for the calling thread (``os.sched_setscheduler(0, …)``).
2. CPU affinity of the calling thread (``os.sched_setaffinity(0, cpus)``).
3. ``mlockall(MCL_CURRENT | MCL_FUTURE)``: no page faults from swapped-out memory.
4. ``gc.freeze()`` + ``gc.disable()`` once start-up allocation is done: the cyclic garbage
   collector never pauses the loop; :func:`restore` re-enables it after the run.

Independent of these (always, in real time): :func:`set_switch_interval` shortens the GIL
switch interval so the loop thread is not kept waiting by the logger/simulator threads.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import sys
from dataclasses import asdict, dataclass

MCL_CURRENT = 1
MCL_FUTURE = 2


@dataclass(frozen=True)
class RtStep:
    """One real-time set-up step: its name, whether it took effect, and detail."""

    name: str
    ok: bool
    detail: str

    def as_dict(self) -> dict[str, object]:
        """The step as a dict (for summary.json ``rt_setup``)."""
        return asdict(self)


@dataclass(frozen=True)
class RtOptions:
    """What to attempt. ``priority`` 0 / ``cpus`` None / ``lock_memory`` False = skip."""

    priority: int = 80
    cpus: tuple[int, ...] | None = None
    lock_memory: bool = True
    gc_freeze: bool = True


def apply(opts: RtOptions) -> list[RtStep]:
    """Apply each step to the calling thread; return what happened (never raises)."""
    steps: list[RtStep] = []
    steps.append(_sched_fifo(opts.priority))
    steps.append(_affinity(opts.cpus))
    steps.append(_mlockall(opts.lock_memory))
    steps.append(_gc(opts.gc_freeze))
    return steps


def helper_threads(threads: list[tuple[str, int | None]], loop_priority: int) -> list[RtStep]:
    """Give the process's helper threads SCHED_FIFO priorities *below* the loop's.

    All Python threads share the GIL, which has no priority inheritance: an ordinary
    (SCHED_OTHER) thread preempted by another process while it holds the GIL would block
    the real-time loop thread for as long (priority inversion). Helpers at
    ``loop_priority − 1 − i`` run before ordinary processes but never before the loop.
    ``threads``: (name, native thread id) pairs.
    """
    steps = []
    for i, (name, tid) in enumerate(threads):
        if loop_priority <= 0 or tid is None or not hasattr(os, "sched_setscheduler"):
            continue
        prio = max(os.sched_get_priority_min(os.SCHED_FIFO), loop_priority - 1 - i)
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(prio))
        except OSError as exc:
            steps.append(RtStep(f"sched_fifo[{name}]", False, f"refused ({exc.strerror})"))
        else:
            steps.append(RtStep(f"sched_fifo[{name}]", True, f"SCHED_FIFO priority {prio}"))
    return steps


_saved_switch_interval: list[float] = []


def set_switch_interval(interval_s: float) -> RtStep:
    """Shorten the GIL switch interval (``sys.setswitchinterval``) for the loop's duration.

    A thread blocked in a receive gets the GIL back only when the running thread drops it,
    at the latest after the switch interval (5 ms by default). The loop thread shares the
    interpreter with the CAN logger (and, with ``--sim``, the simulator), so a 5 ms wait
    would be a missed deadline; 0.1 ms bounds it.
    """
    _saved_switch_interval.append(sys.getswitchinterval())
    sys.setswitchinterval(interval_s)
    return RtStep(
        "gil_switch_interval",
        True,
        f"{interval_s * 1e6:g} µs (was {_saved_switch_interval[-1] * 1e3:g} ms)",
    )


def restore(steps: list[RtStep]) -> None:
    """Undo what must not outlive the loop: the gc and the GIL switch interval
    (scheduling policy, affinity and memory locks die with the thread/process)."""
    for s in steps:
        if s.name == "gc" and s.ok:
            gc.enable()
            gc.unfreeze()
        if s.name == "gil_switch_interval" and s.ok and _saved_switch_interval:
            sys.setswitchinterval(_saved_switch_interval.pop())


def _sched_fifo(priority: int) -> RtStep:
    if priority <= 0:
        return RtStep("sched_fifo", False, "skipped (not requested)")
    if not hasattr(os, "sched_setscheduler"):
        return RtStep("sched_fifo", False, "skipped: not supported on this platform")
    try:
        lo = os.sched_get_priority_min(os.SCHED_FIFO)
        hi = os.sched_get_priority_max(os.SCHED_FIFO)
        prio = max(lo, min(hi, priority))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except OSError as exc:
        return RtStep(
            "sched_fifo", False, f"refused ({exc.strerror}); needs CAP_SYS_NICE or rtprio limit"
        )
    return RtStep("sched_fifo", True, f"SCHED_FIFO priority {prio}")


def _affinity(cpus: tuple[int, ...] | None) -> RtStep:
    if not cpus:
        return RtStep("cpu_affinity", False, "skipped (not requested)")
    if not hasattr(os, "sched_setaffinity"):
        return RtStep("cpu_affinity", False, "skipped: not supported on this platform")
    try:
        os.sched_setaffinity(0, set(cpus))
    except (OSError, ValueError) as exc:
        why = exc.strerror if isinstance(exc, OSError) else str(exc)
        return RtStep("cpu_affinity", False, f"refused ({why}) for CPUs {list(cpus)}")
    return RtStep("cpu_affinity", True, f"CPUs {sorted(cpus)}")


def _mlockall(lock: bool) -> RtStep:
    if not lock:
        return RtStep("mlockall", False, "skipped (not requested)")
    name = ctypes.util.find_library("c")
    if name is None:
        return RtStep("mlockall", False, "skipped: libc not found")
    try:
        libc = ctypes.CDLL(name, use_errno=True)
        rc = libc.mlockall(MCL_CURRENT | MCL_FUTURE)
    except (OSError, AttributeError) as exc:
        return RtStep("mlockall", False, f"skipped: {exc}")
    if rc != 0:
        err = ctypes.get_errno()
        return RtStep(
            "mlockall", False, f"refused ({os.strerror(err)}); raise RLIMIT_MEMLOCK (ulimit -l)"
        )
    return RtStep("mlockall", True, "MCL_CURRENT|MCL_FUTURE")


def _gc(freeze: bool) -> RtStep:
    if not freeze:
        return RtStep("gc", False, "skipped (not requested)")
    gc.collect()
    gc.freeze()
    gc.disable()
    return RtStep("gc", True, "collected, frozen and disabled for the loop")
