"""Three studies of docs/nano_experiments.md on nano_stage_presliding (sections 7, 8 and 9), in process.

``stiffness``: every Maxwell-slip element's stiffness scaled (the creep's reach shrinks as 1 /
scale; the damping as its square root, so that the damping ratio stays the identified one), PID and reset PID (alpha 0, 0.8, 1) over seeded start sets as ``stage-repeat``, and the
elastic jump of a reset from 50 N held (alpha 0, 0.25, 0.75, 1; ``reset_jumps`` of
``test/test_presliding.py``, the stage stuck at 0 m).  ``stick-time``: the controllers' stick test
(``stick_time``) lengthened, reset PID (alpha 0.8, 1) and the presliding feedforward over the same
start sets.  ``creep``: a creep junction (``creep_viscosity`` N s/m beyond ``creep_onset`` of the
levels) in the plant, PID and reset PID (alpha 0, 0.3, 0.8, 1) over the same start sets, and how
reset PID's (alpha 0) first reset of each run waits (``first_resets`` of ``test/test_creep.py``).
One line per variant and seed: each controller's median over all runs (``None``: the median run did
not settle), the spread between the quartiles of its settling times (``inf``: the upper quartile did
not settle), settled runs and consecutive-reset bursts.

    .venv/bin/python scripts/presliding_studies.py stiffness --scales 1,3,10
    .venv/bin/python scripts/presliding_studies.py stick-time --times 0.001,0.004,0.008
    .venv/bin/python scripts/presliding_studies.py creep --creeps 0:1,1e6:0.98,3e6:0.99
    .venv/bin/python scripts/presliding_studies.py creep --creeps 0:1,1e6:0.97 \
        --controllers pid,0,0.25,0.5,0.75 --runs 8
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "test"))

from stage_control.cli import repeat  # noqa: E402
from stage_sim.presets import get_preset  # noqa: E402
# the helpers the Fig. 3.10 and creep tests check the preset with, so that both measure the same way
from test_creep import first_resets  # noqa: E402
from test_presliding import reset_jumps  # noqa: E402

PRESET = "nano_stage_presliding"
RUNS, STEP_M, DURATION_S, BURST_GAP_S = 15, 1.0e-6, 120.0, 0.05
#: an unsettled run in the quartiles: longer than any run (s)
UNSETTLED_S = 1.0e300


def stiffer(preset, scale: float):
    """``preset`` with its presliding contacts' stiffness (and so every element's) times ``scale``
    and their damping times its square root: the identified damping ratio is kept."""
    laws = tuple(law if law is None or not law.is_presliding else dataclasses.replace(
        law, asperity_stiffness=law.asperity_stiffness * scale, asperity_damping=law.asperity_damping * scale ** 0.5)
        for law in preset.plant.friction)
    return dataclasses.replace(preset, plant=dataclasses.replace(preset.plant, friction=laws))


def with_stick_time(preset, stick_time: float):
    """``preset`` whose controllers all take ``stick_time`` (s) for their stick test."""
    gains = {name: dict(values) for name, values in preset.strategy_gains.items()}
    gains["common"]["stick_time"] = stick_time
    return dataclasses.replace(preset, strategy_gains=gains)


def quartile_spread(outcome: dict, lane: int) -> float:
    """Upper minus lower quartile (s) of one controller's settling times, an unsettled run as infinitely long
    (``inf`` when the upper quartile did not settle): Fig. 3.9's spread."""
    times = np.array([UNSETTLED_S if r["settling_time_s"] is None else r["settling_time_s"]
                      for r in outcome["runs"] if r["controller"] == lane])
    lower, upper = np.quantile(times, [0.25, 0.75])
    return math.inf if upper > DURATION_S else float(upper - lower)


def summary_line(preset, controllers: str, seed: int, runs: int = RUNS) -> str:
    """One start set's ``stage-repeat`` summary per controller, in one line."""
    outcome = repeat.repeat(preset, repeat.parse_controllers(controllers), repeat.draw_starts(seed, runs),
                            STEP_M, DURATION_S, BURST_GAP_S)
    return " | ".join(f"{s['strategy']}/{s['alpha']}: median {s['settling_median_all_s']}, "
                      f"quartile spread {quartile_spread(outcome, lane):.3g}, "
                      f"settled {s['settled']}/{s['runs']}, bursts {s['consecutive_reset_episodes']}"
                      for lane, s in enumerate(outcome["controllers"]))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("study", choices=("stiffness", "stick-time", "creep"))
    parser.add_argument("--scales", default="1,3,10", help="stiffness factors (stiffness study)")
    parser.add_argument("--times", default="0.001,0.004,0.008", help="stick times in s (stick-time study)")
    parser.add_argument("--creeps", default="0:1,1e6:0.98,3e6:0.99",
                        help="creep_viscosity:creep_onset pairs (creep study; 0: no creep)")
    parser.add_argument("--controllers", default="pid,0,0.3,0.8,1",
                        help="stage-repeat's controllers (creep study; Fig. 3.9's: pid,0,0.25,0.5,0.75)")
    parser.add_argument("--runs", type=int, default=RUNS, help="starts per set (creep study; Fig. 3.9: 8)")
    parser.add_argument("--seeds", default="1,2,3", help="start-set seeds, as stage-repeat --seed")
    args = parser.parse_args()
    base = get_preset(PRESET)
    seeds = [int(s) for s in args.seeds.split(",")]
    if args.study == "stiffness":
        for scale in (float(v) for v in args.scales.split(",")):
            preset = stiffer(base, scale)
            jumps = reset_jumps(preset, 0.0, 50.0, np.array([0.0, 0.25, 0.75, 1.0]))
            print(f"stiffness x {scale:g}: jumps {np.round(jumps * 1e9, 2).tolist()} nm", flush=True)
            for seed in seeds:
                print(f"  seed {seed}: {summary_line(preset, 'pid,0,0.8,1', seed)}", flush=True)
    elif args.study == "creep":
        for pair in args.creeps.split(","):
            viscosity, onset = (float(v) for v in pair.split(":"))
            preset = repeat.PlantVariant(creep_viscosity=viscosity, creep_onset=onset).apply(base)
            for seed in seeds:
                waits = first_resets(preset, seed, runs=args.runs)
                first = ("no reset in 3 s" if len(waits) == 0 else
                         f"{len(waits)} first resets: wait {np.median(waits[:, 0]) * 1e3:.0f} ms, crept "
                         f"{np.median(waits[:, 1]) * 1e9:.0f} nm, |phi| {np.median(waits[:, 2]):.2f} N (medians)")
                print(f"creep {viscosity:g} N s/m beyond {onset:g}, seed {seed}: "
                      f"{summary_line(preset, args.controllers, seed, args.runs)} || alpha 0: {first}", flush=True)
    else:
        for stick_time in (float(v) for v in args.times.split(",")):
            for seed in seeds:
                print(f"stick_time {stick_time:g} s, seed {seed}: "
                      f"{summary_line(with_stick_time(base, stick_time), '0.8,1,ff', seed)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
