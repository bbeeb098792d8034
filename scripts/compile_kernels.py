"""Compile the numba kernels once, into their on-disk cache, so that no test, node or demo waits.

``scripts/bootstrap.sh`` runs it after installing; with a warm cache it takes about a second.
Two independent compiles (about 27 s and 38 s cold here, one after the other) run side by side
on two processes (a forked child, so that whatever the caller set up before, as
bench/compile.py's variants do, holds in both):

* the per-sample classes the nodes use: ``MoreauStepper`` per preset and one sample of every
  controller class (they call the compiled pieces' cached twins), then the scans of the servo
  records' block bookkeeping (goal, band watch, monitor, marks);
* the lane loop of ``stage_control.closed_loop``: one short closed loop per preset and strategy.
"""
from __future__ import annotations

import multiprocessing
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stage_control.controllers import Measurement, ReferenceSample, make_controller  # noqa: E402
from stage_control.servo import load_block_scans  # noqa: E402
from stage_control.simulation import build_scenario, simulate  # noqa: E402
from stage_sim.integrator import MoreauStepper  # noqa: E402
from stage_sim.presets import PRESETS  # noqa: E402


def _scenarios():
    """A ten-sample scenario of every preset and strategy."""
    for name, preset in PRESETS.items():
        for strategy in sorted(k for k in preset.strategy_gains if k != "common"):
            yield build_scenario(name, strategy, duration=10 * preset.sample_time)


def compile_per_sample_classes() -> None:
    """The nodes' per-sample classes: each preset's stepper, one sample of every controller."""
    for preset in PRESETS.values():
        stepper = MoreauStepper(preset.plant, preset.sample_time / preset.substeps)
        stepper.advance(0.0, preset.substeps)
    for scenario in _scenarios():
        controller = make_controller(scenario.controller, scenario.sample_time)
        controller.update(Measurement(0.0, 0.0, 0.0), ReferenceSample(0.0))
    load_block_scans()


def compile_lane_loop() -> None:
    """The lane loop, once per preset and strategy."""
    for scenario in _scenarios():
        simulate(scenario)


def main() -> int:
    started = time.perf_counter()
    child = multiprocessing.get_context("fork").Process(target=compile_per_sample_classes)
    child.start()
    compile_lane_loop()
    child.join()
    if child.exitcode != 0:
        print(f"compile_kernels: the per-sample classes' compile failed (exit {child.exitcode})",
              file=sys.stderr)
        return 1
    print(f"numba kernels ready ({time.perf_counter() - started:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
