"""Reaction times to frozen and killed nodes under a real ``stage-bringup`` (wall seconds).

Runs the scenarios of ``test/test_kill_freeze.py`` once and prints how long each
reaction took, measured from the signal: lockstep (``stall_timeout`` 1 s,
``recorder_timeout`` 4 s) a SIGSTOPped carriage encoder, a SIGSTOPped recorder,
a SIGKILLed recorder; realtime a SIGSTOPped plant and a SIGKILLed motor encoder.
The figures include the 1 Hz diagnostics period and this machine's load; the
tests assert them only against generous bounds.

Last line: ``key=value`` per reaction, in seconds.
"""
from __future__ import annotations

import os
import signal
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "test")]

import test_kill_freeze as scenarios  # noqa: E402
from ros_helpers import fresh_domain, wait_until  # noqa: E402
from stage_control.nodes import bringup  # noqa: E402


def _since(t0: float, when) -> float:
    """Seconds from ``t0`` to ``when``; NaN when the reaction was not seen (15 s)."""
    return when - t0 if when is not None else float("nan")


def _lockstep(folder: Path) -> dict[str, float]:
    times = {}
    config = scenarios._config(folder, "nano_stage", {"stall_timeout": scenarios.STALL_TIMEOUT,
                                                      "recorder_timeout": scenarios.RECORDER_TIMEOUT})
    stage = scenarios.Stage(fresh_domain(), config, folder / "bags")
    try:
        assert stage.up()
        scenarios._long_move(stage)
        encoder = stage.pid("carriage_main")
        t0 = time.monotonic()
        os.kill(encoder, signal.SIGSTOP)
        stall = stage.wait_status("plant", lambda lv, m, _: lv == 2 and "waiting for the command" in m, 15, t0)
        times["encoder_freeze_stall_s"] = _since(t0, stall[0] if stall else None)
        times["encoder_freeze_bringup_s"] = _since(t0, stage.err_line("plant ERROR: stalled", t0, 15))
        times["encoder_freeze_silent_s"] = _since(t0, stage.err_line("carriage_encoder silent", t0, 15))
        os.kill(encoder, signal.SIGCONT)
        resumed = scenarios._sample(stage)
        stage.probe.spin_until(lambda: scenarios._sample(stage) > resumed + 100, 20.0)
        recorder = stage.pid("recorder_node")
        t0 = time.monotonic()
        os.kill(recorder, signal.SIGSTOP)
        waiting = stage.wait_status("plant", lambda lv, m, _: "waiting for the recorder" in m, 15, t0)
        times["recorder_freeze_wait_reported_s"] = _since(t0, waiting[0] if waiting else None)
        gave_up = stage.wait_status("plant", lambda lv, m, _: "recorder silent" in m, 15, t0)
        times["recorder_freeze_gave_up_s"] = _since(t0, gave_up[0] if gave_up else None)
        going_on = scenarios._sample(stage)       # run on well past the publisher's history
        stage.probe.spin_until(lambda: scenarios._sample(stage) > going_on + 500, 20.0)
        os.kill(recorder, signal.SIGCONT)
        lost = stage.wait_status("recorder", lambda lv, _, v: int(v.get("lost_samples", 0)) > 0, 15, t0)
        times["recorder_lost_samples"] = float(lost[3]["lost_samples"]) if lost else float("nan")
        t0 = time.monotonic()
        os.kill(recorder, signal.SIGKILL)
        wait_until(lambda: stage.process.poll() is not None, 20.0)
        times["recorder_kill_named_s"] = _since(t0, stage.err_line("node recorder exited", t0, 5))
    finally:
        stage.close()
    return times


def _realtime(folder: Path) -> dict[str, float]:
    times = {}
    stage = scenarios.Stage(fresh_domain(), bringup.resolve_config("nano_stage_realtime"),
                            folder / "bags_rt")
    try:
        assert stage.up()
        answer = scenarios._realtime_move(stage)
        plant = stage.pid("plant_node")
        t0 = time.monotonic()
        os.kill(plant, signal.SIGSTOP)
        result = stage.client.wait_result(answer.goal_id, 10.0)   # FAULT: carriage encoder silent
        times["realtime_plant_freeze_fault_result_s"] = time.monotonic() - t0
        times["realtime_fault_code_is_fault"] = float(bool(result) and result["code"] == "FAULT")
        times["realtime_plant_freeze_silent_s"] = _since(t0, stage.err_line("plant silent", t0, 15))
        os.kill(plant, signal.SIGCONT)
        t0 = time.monotonic()
        os.kill(stage.pid("motor_main"), signal.SIGKILL)
        wait_until(lambda: stage.process.poll() is not None, 20.0)
        times["realtime_encoder_kill_named_s"] = _since(t0, stage.err_line("node motor_encoder exited", t0, 5))
    finally:
        stage.close()
    return times


def main() -> int:
    with tempfile.TemporaryDirectory() as folder:
        times = {**_lockstep(Path(folder)), **_realtime(Path(folder))}
    print(" ".join(f"{key}={value:.3f}" for key, value in times.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
