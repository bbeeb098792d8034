"""Compile the numba kernels once, into their on-disk cache, so that no test, node or demo waits.

``scripts/bootstrap.sh`` runs it after installing; with a warm cache it takes about a second.
Every preset and strategy runs one short closed loop (the lane loop of
``stage_control.closed_loop``) and one sample of the per-sample classes the nodes use
(``MoreauStepper``, the controller classes), which call the compiled pieces' cached twins;
then the scans of the servo records' block bookkeeping (goal, band watch, monitor, marks).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stage_control.controllers import Measurement, ReferenceSample, make_controller  # noqa: E402
from stage_control.servo import load_block_scans  # noqa: E402
from stage_control.simulation import build_scenario, simulate  # noqa: E402
from stage_sim.integrator import MoreauStepper  # noqa: E402
from stage_sim.presets import PRESETS  # noqa: E402


def main() -> int:
    started = time.perf_counter()
    for name, preset in PRESETS.items():
        stepper = MoreauStepper(preset.plant, preset.sample_time / preset.substeps)
        stepper.advance(0.0, preset.substeps)
        for strategy in sorted(k for k in preset.strategy_gains if k != "common"):
            scenario = build_scenario(name, strategy, duration=10 * preset.sample_time)
            simulate(scenario)
            controller = make_controller(scenario.controller, scenario.sample_time)
            controller.update(Measurement(0.0, 0.0, 0.0), ReferenceSample(0.0))
    load_block_scans()
    print(f"numba kernels ready ({time.perf_counter() - started:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
