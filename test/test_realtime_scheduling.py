"""SCHED_FIFO for the realtime loop's process (stage_control/nodes/realtime_scheduling.py).

Each case runs in a child process: the scheduling of the test process itself must not change.
"""
import json
import os
import resource
import shutil
import subprocess
import sys

import pytest

from stage_control.nodes.realtime_scheduling import CPU_LATENCY_DEVICE, hold_cpu_wakeup_latency, use_fifo

CHILD = """
import json, os, threading, time
from stage_control.nodes.realtime_scheduling import CPU_LATENCY_DEVICE, hold_cpu_wakeup_latency, use_fifo, policy_description
stop = threading.Event()
before = threading.Thread(target=stop.wait); before.start()       # a thread that exists already
problem = use_fifo({priority})
after = threading.Thread(target=stop.wait); after.start()         # one started afterwards
policies = {{tid: policy_description(int(tid)) for tid in os.listdir("/proc/self/task")}}
stop.set()
print(json.dumps({{"problem": problem, "policies": policies, "this": policy_description()}}))
"""


def fifo_allowed(priority: int) -> bool:
    """Whether this machine lets a process of this user use SCHED_FIFO at ``priority``."""
    code = f"import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param({priority}))"
    return subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0


#: runs a command without CAP_SYS_NICE and with an rtprio limit of 0: SCHED_FIFO is refused
WITHOUT_RT = ["setpriv", "--bounding-set", "-sys_nice", "--inh-caps", "-sys_nice"]


def _no_rtprio():
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))


def run_child(priority: int, prefix=()) -> dict:
    done = subprocess.run([*prefix, sys.executable, "-c", CHILD.format(priority=priority)],
                          capture_output=True, text=True, timeout=60, preexec_fn=_no_rtprio if prefix
                          else None)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def test_every_thread_of_the_process_gets_fifo_or_none_does():
    outcome = run_child(7)
    policies = set(outcome["policies"].values())
    assert len(outcome["policies"]) >= 3          # main thread, the thread before, the one after
    if fifo_allowed(7):
        assert outcome["problem"] == ""
        assert policies == {"SCHED_FIFO 7"}, outcome   # the later thread inherited it
    else:
        assert "refused" in outcome["problem"] and "rtprio" in outcome["problem"], outcome
        assert "SCHED_FIFO 7" not in policies, outcome  # nothing half-done


def test_a_refusal_names_how_to_allow_it_and_changes_nothing():
    if shutil.which("setpriv") is None or subprocess.run(
            [*WITHOUT_RT, "true"], capture_output=True).returncode != 0:
        pytest.skip("cannot start a process without CAP_SYS_NICE here (needs setpriv)")
    outcome = run_child(7, WITHOUT_RT)
    assert outcome["problem"].startswith("SCHED_FIFO priority 7 refused"), outcome
    assert "rtprio limit of at least 7" in outcome["problem"] and "CAP_SYS_NICE" in outcome["problem"]
    assert set(outcome["policies"].values()) == {"SCHED_OTHER"}, outcome


@pytest.mark.parametrize("priority", [0, -1, 100])
def test_a_priority_outside_1_to_99_is_refused_with_the_range(priority):
    assert use_fifo(priority) == (f"realtime_priority={priority}: allowed range is [1, 99] "
                                  "(0 = off)")


HOLD = """
import os, sys
from stage_control.nodes.realtime_scheduling import hold_cpu_wakeup_latency, CPU_LATENCY_DEVICE
problem = hold_cpu_wakeup_latency(0)
held = int.from_bytes(open(CPU_LATENCY_DEVICE, "rb").read(4), "little", signed=True) if not problem else None
print(repr((problem, held)))
"""


def test_a_wake_up_latency_is_held_while_the_process_lives_or_the_refusal_names_the_device():
    done = subprocess.run([sys.executable, "-c", HOLD], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    problem, held = eval(done.stdout)
    if os.access(CPU_LATENCY_DEVICE, os.W_OK):
        assert (problem, held) == ("", 0)
    else:
        assert CPU_LATENCY_DEVICE in problem and "running without it" in problem, problem


def test_a_device_that_cannot_be_written_is_a_refusal_not_an_error(tmp_path):
    device = tmp_path / "cpu_dma_latency"
    device.write_bytes(b"")
    device.chmod(0o400)
    if os.access(device, os.W_OK):
        pytest.skip("running as a user who can write a read-only file (root)")
    assert "cannot hold a wake-up latency of 0 us" in hold_cpu_wakeup_latency(0, str(device))


@pytest.mark.parametrize("microseconds", [-2, 100_001])
def test_a_wake_up_latency_outside_its_range_is_refused(microseconds):
    assert hold_cpu_wakeup_latency(microseconds).startswith(
        f"cpu_wakeup_latency_us={microseconds}: allowed range is [0, 100000]")


PIN_CHILD = """
import json, os, threading
from stage_control.nodes.realtime_scheduling import pin_to_cpu
stop = threading.Event()
before = threading.Thread(target=stop.wait); before.start()       # a thread that exists already
problem = pin_to_cpu({cpu})
after = threading.Thread(target=stop.wait); after.start()         # one started afterwards
cores = {{tid: sorted(os.sched_getaffinity(int(tid))) for tid in os.listdir("/proc/self/task")}}
stop.set()
print(json.dumps({{"problem": problem, "cores": cores}}))
"""


def _pinned_child(cpu: int) -> dict:
    done = subprocess.run([sys.executable, "-c", PIN_CHILD.format(cpu=cpu)], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def test_pinning_puts_every_thread_on_the_core_or_names_a_core_it_may_not_use():
    cores = sorted(os.sched_getaffinity(0))
    outcome = _pinned_child(cores[-1])
    assert outcome["problem"] == "" and len(outcome["cores"]) >= 3, outcome
    assert all(on == [cores[-1]] for on in outcome["cores"].values()), outcome  # later ones too
    outside = _pinned_child(4095)
    assert outside["problem"] == (f"cpu=4095: not one of the cores this process may run on "
                                  f"({cores}); on the cores it had"), outside
    assert all(on == cores for on in outside["cores"].values()), outside       # nothing changed


def test_the_emulator_refuses_a_core_outside_its_range_naming_it():
    done = subprocess.run([shutil.which("stage-target-emulator") or
                           os.path.join(os.path.dirname(sys.executable), "stage-target-emulator"),
                           "--cpu", "-2"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert "--cpu: -2 is outside the allowed range [-1, 4095] (-1 = any core)" in done.stderr, done.stderr
