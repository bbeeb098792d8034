"""Fig. 3.8 over a start set: how a nano_stage friction model ranks PID and reset PID (kernel lanes).

For one friction model (the shipped preset, or it with the changes given on the
command line) it runs PID and reset PID with alpha = 0, 0.3, 0.8 and 1 for
120 s over the start set of Sec. 3.5.4: steps of 1 um +- 4 % and spindle
orientations spread over 2 pi / 100 rad.  The spindle orientation enters as the
phase of the position-dependent friction level (``ripple_*`` and the seeded
``roughness_*`` profile of :class:`stage_sim.friction.FrictionLaw`, App. D):
one spindle turn moves the stage by the lead, 0.5 mm (App. D.1), so an
orientation ``theta`` adds ``theta lead / P`` to the phase of a ripple of period
``P`` and moves the roughness profile by ``theta lead / (2 pi)``.

Per controller it prints the median, min and max settled-for-good time (the
last entry into the 10 nm band, ``inf`` when not settled within 120 s) and
checks the claims of Fig. 3.8 on the medians: PID not settled; alpha 0 > 0.3 >
0.8 > 1; alpha = 1 within 5-20 s; alpha = 0 at least 4 times slower; and the
R^2 of a straight line through the medians against alpha.  ``--grid`` searches
the product of the given values and prints one line per model, best first.
``--sequence STEP,THETA`` prints, for one start, the sticks of every controller
(error and duration of each stick of 0.1 s or more) and its resets, to check
that the controllers visit the same sticks, as the thesis' linear times imply.

    .venv/bin/python scripts/calibrate_nano.py                       # the shipped preset
    .venv/bin/python scripts/calibrate_nano.py --set asperity_stiffness=None --set static_pos=100 \
        --set stribeck_drop=0.002 --set roughness_amplitude=0.005 --set roughness_wavelength_min=5e-9 \
        --set roughness_wavelength_max=1e-7
    .venv/bin/python scripts/calibrate_nano.py --grid roughness_amplitude=0.005,0.01 --grid static_pos=60,100
    .venv/bin/python scripts/calibrate_nano.py --set ... --sequence 0.98e-6,0

Last line: ``key=value`` pairs of the first (or best) model.
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import math
import statistics
import sys
import time

import numpy as np

from stage_control.cli.repeat import oriented
from stage_control.closed_loop import MEASURED_LOAD, RESET_EVENT, LoopSetup, controller_rows, run_lanes
from stage_control.metrics import settling_time
from stage_control.simulation import build_scenario
from stage_sim.presets import get_preset

CONTROLLERS = (("pid", None), ("reset_pid", 0.0), ("reset_pid", 0.3), ("reset_pid", 0.8),
               ("reset_pid", 1.0))
DURATION_S = 120.0               # Fig. 3.8
RECORD_EVERY = 10                # samples between recorded errors (10 ms at 1 kHz)


def friction_variant(preset, changes: dict):
    """``preset`` with its (first) friction contact changed by ``changes``.

    ``changes`` holds FrictionLaw fields and optionally ``stribeck_drop``, the
    relative drop ``1 - F_c / F_s`` (sets ``coulomb_pos``)."""
    changes = dict(changes)
    drop = changes.pop("stribeck_drop", None)
    laws = list(preset.plant.friction)
    index = next(i for i, law in enumerate(laws) if law is not None)
    static = changes.get("static_pos", laws[index].static_pos)
    if drop is not None:
        changes["coulomb_pos"] = static * (1.0 - drop)
    elif "static_pos" in changes and "coulomb_pos" not in changes:
        changes["coulomb_pos"] = static * laws[index].coulomb_pos / laws[index].static_pos
    laws[index] = dataclasses.replace(laws[index], **{"static_neg": None, "coulomb_neg": None, **changes})
    return dataclasses.replace(preset, plant=dataclasses.replace(preset.plant, friction=tuple(laws)))


def run_start(preset, step: float, orientation: float, record_every: int = RECORD_EVERY):
    """Every controller from one start, one lane each: the recorded time axis (s) and the lanes' result."""
    preset = oriented(preset, orientation)
    rows = [controller_rows(build_scenario("nano_stage", strategy, alpha=alpha).controller,
                            preset.sample_time) for strategy, alpha in CONTROLLERS]
    gains, flags = np.array([g for g, _ in rows]), np.array([f for _, f in rows])
    samples = int(round(DURATION_S / preset.sample_time)) + 1
    setup = LoopSetup.from_preset(preset, np.full(samples, step), np.zeros(samples))
    lanes = len(CONTROLLERS)
    result = run_lanes(setup, gains, flags, np.zeros((lanes, preset.plant.dof)),
                       np.zeros((lanes, preset.plant.dof)), np.zeros(lanes),
                       record_every=record_every, workers=2)
    return np.arange(result.signals.shape[1]) * record_every * preset.sample_time, result


def settle_times(preset, step: float, orientation: float) -> list[float]:
    """Settled-for-good time (s, inf if none) of every controller."""
    time_axis, result = run_start(preset, step, orientation)
    out = []
    for lane in range(len(CONTROLLERS)):
        error = result.signals[lane, :, MEASURED_LOAD] - step
        settle = settling_time(time_axis, error, 0.0, 1.0e-8, 0.5)
        out.append(math.inf if settle is None else settle)
    return out


def stick_sequence(preset, step: float, orientation: float, shortest: float = 0.1) -> list[dict]:
    """Per controller: its sticks (start s, duration s, error nm; ``shortest`` s or longer) and reset times (s)."""
    time_axis, result = run_start(preset, step, orientation, record_every=1)
    out = []
    for lane in range(len(CONTROLLERS)):
        reading = result.signals[lane, :, MEASURED_LOAD]
        edges = np.concatenate([[0], np.flatnonzero(np.diff(reading) != 0.0) + 1, [reading.size]])
        sticks = [(float(time_axis[a]), float(time_axis[b - 1] - time_axis[a]), (reading[a] - step) * 1e9)
                  for a, b in zip(edges[:-1], edges[1:]) if time_axis[b - 1] - time_axis[a] >= shortest]
        out.append({"sticks": sticks, "resets": time_axis[result.events[lane] == RESET_EVENT].tolist()})
    return out


def evaluate(preset, steps, orientations) -> dict:
    """Median/min/max per controller over the start set and the Fig. 3.8 checks."""
    per_controller = [[] for _ in CONTROLLERS]
    for step, orientation in itertools.product(steps, orientations):
        for column, value in enumerate(settle_times(preset, step, orientation)):
            per_controller[column].append(value)
    medians = [statistics.median(v) for v in per_controller]
    pid, a0, a03, a08, a1 = medians
    alphas = np.array([0.0, 0.3, 0.8, 1.0])
    finite = np.isfinite(medians[1:])
    r2 = math.nan
    if finite.all():
        fit = np.polyfit(alphas, medians[1:], 1)
        residual = np.array(medians[1:]) - np.polyval(fit, alphas)
        total = np.array(medians[1:]) - np.mean(medians[1:])
        r2 = 1.0 - float(residual @ residual) / float(total @ total) if total @ total > 0 else math.nan
    checks = {"pid_not_settled": math.isinf(pid), "ranked": a0 > a03 > a08 > a1,
              "alpha1_5_20s": 5.0 <= a1 <= 20.0, "alpha0_4x": a0 >= 4.0 * a1,
              "linear": bool(r2 >= 0.9)}
    return {"medians": medians, "min": [min(v) for v in per_controller],
            "max": [max(v) for v in per_controller], "r2": r2, "checks": checks,
            "score": sum(checks.values())}


def _value(text: str):
    return None if text == "None" else float(text)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="a FrictionLaw field of the nano_stage contact, or stribeck_drop "
                             "(1 - F_c/F_s) (repeatable)")
    parser.add_argument("--grid", action="append", default=[], metavar="FIELD=V1,V2,...",
                        help="search over these values of a FrictionLaw field (repeatable)")
    parser.add_argument("--steps", type=int, default=5, help="steps over 1 um +- 4 %% (default 5)")
    parser.add_argument("--sequence", metavar="STEP,THETA",
                        help="print the sticks and resets of every controller for one start (step m, "
                             "spindle orientation rad) of the first model, instead of the medians")
    parser.add_argument("--orientations", type=int, default=3,
                        help="spindle orientations over 2 pi / 100 rad (default 3)")
    args = parser.parse_args(argv)
    fields = {f.name for f in dataclasses.fields(type(next(
        law for law in get_preset("nano_stage").plant.friction if law is not None)))} | {"stribeck_drop"}
    base, grid = {}, {}
    for text, target in [(t, base) for t in args.set] + [(t, grid) for t in args.grid]:
        name, _, value = text.partition("=")
        if name not in fields:
            parser.error(f"{name!r}: not a FrictionLaw field ({', '.join(sorted(fields))})")
        target[name] = _value(value) if target is base else [_value(v) for v in value.split(",")]
    steps = np.linspace(0.96e-6, 1.04e-6, args.steps) if args.steps > 1 else np.array([1.0e-6])
    orientations = np.linspace(0.0, 2.0 * math.pi / 100.0, args.orientations, endpoint=False)
    names = list(grid)
    models = [dict(base, **dict(zip(names, values))) for values in itertools.product(*grid.values())]
    if args.sequence:
        try:
            step, orientation = (float(v) for v in args.sequence.split(","))
        except ValueError:
            parser.error(f"--sequence={args.sequence!r}: expected STEP,THETA (m, rad)")
        for (strategy, alpha), run in zip(CONTROLLERS, stick_sequence(
                friction_variant(get_preset("nano_stage"), models[0]), step, orientation)):
            name = strategy if alpha is None else f"alpha={alpha}"
            sticks = " ".join(f"{e:+.0f}nm/{d:.2f}s" for _, d, e in run["sticks"])
            print(f"{name:10s} {len(run['resets'])} resets; sticks (error/duration): {sticks}")
        return 0
    rows = []
    for changes in models:
        started = time.monotonic()
        try:
            variant = friction_variant(get_preset("nano_stage"), changes)
        except ValueError as error:
            print(f"{changes}: skipped ({error})", flush=True)
            continue
        outcome = evaluate(variant, steps, orientations)
        rows.append((changes, outcome))
        text = " ".join(f"{'inf' if math.isinf(m) else f'{m:.1f}':>6}" for m in outcome["medians"])
        print(f"{changes or 'shipped'}: medians pid/a0/a0.3/a0.8/a1 [s] {text}  R2 {outcome['r2']:.3f}  "
              f"checks {sum(outcome['checks'].values())}/5 {outcome['checks']}  "
              f"({time.monotonic() - started:.0f} s)", flush=True)
    if not rows:
        parser.error("no valid model in the grid")
    best_changes, best = max(rows, key=lambda row: row[1]["score"])
    pairs = {"model": ",".join(f"{k}={v}" for k, v in best_changes.items()) or "shipped",
             **{f"median_{s}{'' if a is None else a}": m for (s, a), m in zip(CONTROLLERS, best["medians"])},
             "r2": round(best["r2"], 4) if math.isfinite(best["r2"]) else "nan",
             "checks_passed": best["score"]}
    print(" ".join(f"{k}={v}" for k, v in pairs.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
