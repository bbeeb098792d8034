"""Realtime settings of the loop's process: SCHED_FIFO for its threads, a held CPU wake-up latency.

No ROS here.  A 1 kHz loop in Python loses deadlines to whatever else the
machine runs: on this 2-core machine with two busy processes beside it, 1.05 %
of the plant's ticks found no new command under normal scheduling, 0.106 % with
SCHED_FIFO (``bench/realtime.py``); on the idle machine a sleeping core woke too
late until a PM QoS request (:func:`hold_cpu_wakeup_latency`) kept it awake.  Linux lets a process use SCHED_FIFO up to its
``RLIMIT_RTPRIO`` (``rtprio`` in ``/etc/security/limits.conf``), or at any
priority with ``CAP_SYS_NICE``.  The kernel's RT throttling
(``/proc/sys/kernel/sched_rt_runtime_us``, 95 % by default) keeps a runaway
FIFO thread from locking a core for good.
"""
from __future__ import annotations

import os

#: highest SCHED_FIFO priority on Linux
MAX_PRIORITY = 99
#: the PM QoS device: while a process holds it open with a value written, no core sleeps in an
#: idle state that takes longer than that many microseconds to wake from
CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"
#: largest wake-up latency (us) accepted as a request
MAX_CPU_LATENCY_US = 100_000
_held_latency = []    # the open device: the request lasts as long as the process holds it


def use_fifo(priority: int) -> str:
    """Put every thread of this process on SCHED_FIFO at ``priority`` (1-99).

    Threads started afterwards inherit it.  Returns an empty string, or why it
    could not be done (then the threads keep the scheduling they had).
    """
    if not 1 <= priority <= MAX_PRIORITY:
        return f"realtime_priority={priority}: allowed range is [1, {MAX_PRIORITY}] (0 = off)"
    if not hasattr(os, "sched_setscheduler"):
        return "SCHED_FIFO is not available on this system"
    fifo = os.sched_param(priority)
    threads = _threads()
    before = {tid: _policy_of(tid) for tid in threads}
    for tid in threads:
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, fifo)
        except ProcessLookupError:
            continue                                    # the thread has ended meanwhile
        except OSError as error:
            _restore(before)
            return (f"SCHED_FIFO priority {priority} refused ({error.strerror}); allow it with an "
                    f"rtprio limit of at least {priority} (/etc/security/limits.conf) or "
                    "CAP_SYS_NICE; running with normal scheduling")
    return ""


def pin_to_cpu(cpu: int) -> str:
    """Run every thread of this process on core ``cpu`` only; threads started afterwards
    inherit it.  A loop at SCHED_FIFO on a core of its own leaves the other cores to everything
    else (on a real machine, one kept free with ``isolcpus``).  Returns an empty string, or why
    it could not be done (then the threads keep the cores they had)."""
    if not hasattr(os, "sched_setaffinity"):
        return "CPU affinity is not available on this system"
    allowed = sorted(os.sched_getaffinity(0))
    if cpu not in allowed:
        return (f"cpu={cpu}: not one of the cores this process may run on ({allowed}); on the "
                "cores it had")
    done = {}
    for tid in _threads():
        try:
            before = os.sched_getaffinity(tid)
            os.sched_setaffinity(tid, {cpu})
        except ProcessLookupError:
            continue                                    # the thread has ended meanwhile
        except OSError as error:
            for pinned, cores in done.items():          # nothing half-done
                try:
                    os.sched_setaffinity(pinned, cores)
                except OSError:
                    pass
            return f"cpu={cpu}: {error.strerror}; on the cores it had"
        done[tid] = before
    return ""


def hold_cpu_wakeup_latency(microseconds: int, device: str = CPU_LATENCY_DEVICE) -> str:
    """Ask Linux to keep every core's wake-up latency at most ``microseconds`` (PM QoS).

    An idle core otherwise sleeps in a state it leaves late: on this machine's
    virtual cores (cpuidle ``haltpoll``) that made a 1 kHz loop on an idle
    machine miss more deadlines than on a busy one.  The request holds while
    this process lives.  Returns an empty string, or why it could not be made.
    """
    if not 0 <= microseconds <= MAX_CPU_LATENCY_US:
        return (f"cpu_wakeup_latency_us={microseconds}: allowed range is [0, {MAX_CPU_LATENCY_US}] "
                "(-1 = leave the machine's setting)")
    try:
        handle = open(device, "wb", buffering=0)
        handle.write(microseconds.to_bytes(4, "little", signed=True))
    except OSError as error:
        return (f"cannot hold a wake-up latency of {microseconds} us ({device}: {error.strerror}); "
                "it needs write access to the device (root, or a udev rule); running without it")
    _held_latency.append(handle)
    return ""


def policy_description(tid: int = 0) -> str:
    """Scheduling of thread ``tid`` (0: this one), e.g. ``SCHED_FIFO 40`` or ``SCHED_OTHER``."""
    policy, priority = _policy_of(tid)
    names = {getattr(os, name): name for name in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR",
                                                   "SCHED_BATCH", "SCHED_IDLE") if hasattr(os, name)}
    name = names.get(policy, f"policy {policy}")
    return f"{name} {priority}" if priority else name


def _threads() -> list[int]:
    """Ids of this process's threads (just this thread, 0, without /proc)."""
    try:
        return [int(tid) for tid in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


def _policy_of(tid: int) -> tuple[int, int]:
    return os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority


def _restore(before: dict) -> None:
    for tid, (policy, priority) in before.items():
        try:
            os.sched_setscheduler(tid, policy, os.sched_param(priority))
        except OSError:
            pass                                        # ended, or cannot go back: nothing to undo
