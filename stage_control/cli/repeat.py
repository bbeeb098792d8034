"""``stage-repeat``: repeated 1 um moves with slightly varied starts, per controller (Sec. 3.5.4, Fig. 3.9).

Each of ``--runs`` starts is drawn from a seeded generator as the thesis varies
them: the carriage (and the motor with it) starts anywhere within 1 um, and the
spindle orientation anywhere within 2 pi / 100 rad, which shifts the phase of a
position-dependent friction level by ``orientation x lead / period`` (lead
0.5 mm per turn, App. D.1; no effect when the preset's friction has no ripple).
Every controller makes the same move (``--step``, default 1 um) from every
start, in process on the compiled kernel (one lane per controller, one kernel
call per start), over ``--duration`` (120 s).

Per controller it reports the settled-for-good time (last entry into the 10 nm
band, held for the dwell to the end) as min / median / max over the settled
runs, the fraction of runs settled, and the consecutive-reset episodes: two or
more resets less than ``--burst-gap`` apart (the elastic overshoot after a large
reset that Sec. 3.5.3 describes).  Same seed, same numbers.  ``--plot FILE``
draws the error of every run per controller, the fastest one highlighted, like
Fig. 3.9.  Bad arguments exit with status 2.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import sys

import numpy as np

from stage_control.cli.common import finite_float, json_safe

SPINDLE_LEAD_M = 5.0e-4                  # carriage travel per spindle turn (App. D.1)
CARRIAGE_SPREAD_M = 1.0e-6               # Sec. 3.5.4
ORIENTATION_SPREAD_RAD = 2.0 * math.pi / 100.0
DEFAULT_CONTROLLERS = "pid,0,0.25,0.5,0.75"   # Fig. 3.9


def parse_controllers(text: str) -> list[tuple[str, float | None]]:
    """``pid`` or an alpha in [0, 1] (reset PID), comma-separated."""
    out = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        if part == "pid":
            out.append(("pid", None))
            continue
        try:
            alpha = float(part)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{part!r}: expected 'pid' or an alpha in [0, 1]") from None
        if not 0.0 <= alpha <= 1.0:
            raise argparse.ArgumentTypeError(f"alpha={part}: must lie in [0, 1]")
        out.append(("reset_pid", alpha))
    if not out:
        raise argparse.ArgumentTypeError("no controller given")
    return out


def draw_starts(seed: int, runs: int) -> list[tuple[float, float]]:
    """``(carriage offset m, spindle orientation rad)`` of each run."""
    rng = np.random.default_rng(seed)
    return [(float(rng.uniform(0.0, CARRIAGE_SPREAD_M)), float(rng.uniform(0.0, ORIENTATION_SPREAD_RAD)))
            for _ in range(runs)]


def _oriented(preset, orientation: float):
    """``preset`` with its position-dependent friction turned by the spindle ``orientation`` (rad)."""
    laws = []
    for law in preset.plant.friction:
        if law is not None and law.ripple_amplitude > 0.0:
            shift = orientation * SPINDLE_LEAD_M / law.ripple_period
            law = dataclasses.replace(law, ripple_phase=(law.ripple_phase + shift) % (2.0 * math.pi))
        laws.append(law)
    return dataclasses.replace(preset, plant=dataclasses.replace(preset.plant, friction=tuple(laws)))


def consecutive_reset_episodes(reset_times, gap: float) -> int:
    """Runs of two or more resets, each less than ``gap`` s after the one before."""
    episodes, previous, in_episode = 0, None, False
    for t in reset_times:
        close = previous is not None and t - previous < gap
        if close and not in_episode:
            episodes += 1
        in_episode = close
        previous = t
    return episodes


def repeat(preset_name: str, controllers, starts, step: float, duration: float, burst_gap: float,
           keep_errors: bool = False) -> dict:
    """Every controller from every start; per-run outcomes and per-controller summaries."""
    from stage_control.closed_loop import EVENT_KINDS, LoopSetup, controller_rows, run_lanes
    from stage_control.metrics import settling_time
    from stage_control.simulation import build_scenario
    base = build_scenario(preset_name, "pid")
    preset = base.preset
    configs = [build_scenario(preset_name, strategy, alpha=alpha).controller for strategy, alpha in controllers]
    rows = [controller_rows(config, preset.sample_time) for config in configs]
    gains, flags = np.array([g for g, _ in rows]), np.array([f for _, f in rows])
    samples = int(round(duration / preset.sample_time)) + 1
    time = np.arange(samples) * preset.sample_time
    lanes, dof = len(controllers), preset.plant.dof
    reset_code = EVENT_KINDS.index("reset")
    runs = []
    for offset, orientation in starts:
        setup = LoopSetup.from_preset(_oriented(preset, orientation), np.full(samples, offset + step),
                                      np.zeros(samples))
        result = run_lanes(setup, gains, flags, np.full((lanes, dof), offset), np.zeros((lanes, dof)),
                           np.zeros(lanes), record_every=1, workers=2)
        for lane in range(lanes):
            error = result.signals[lane, :, 1] - (offset + step)
            settle = settling_time(time, error, 0.0, base.band, base.dwell)
            resets = time[result.events[lane] == reset_code]
            run = {"controller": lane, "carriage_offset_m": offset, "orientation_rad": orientation,
                   "settling_time_s": settle, "resets": int(resets.size),
                   "consecutive_reset_episodes": consecutive_reset_episodes(resets, burst_gap)}
            if keep_errors:
                run["error"] = error
            runs.append(run)
    summaries = []
    for lane, (strategy, alpha) in enumerate(controllers):
        mine = [r for r in runs if r["controller"] == lane]
        times = [r["settling_time_s"] for r in mine if r["settling_time_s"] is not None]
        summaries.append({
            "strategy": strategy, "alpha": alpha, "runs": len(mine), "settled": len(times),
            "fraction_settled": len(times) / len(mine) if mine else 0.0,
            "settling_min_s": min(times) if times else None,
            "settling_median_s": statistics.median(times) if times else None,
            "settling_max_s": max(times) if times else None,
            "consecutive_reset_episodes": sum(r["consecutive_reset_episodes"] for r in mine)})
    return {"preset": preset_name, "step_m": step, "duration_s": duration, "band_m": base.band,
            "dwell_s": base.dwell, "sample_time_s": preset.sample_time, "controllers": summaries,
            "runs": runs}


def _label(summary: dict) -> str:
    return "pid" if summary["alpha"] is None else f"reset alpha={summary['alpha']:g}"


def table_rows(outcome: dict) -> list[str]:
    """The summary table, one row per controller."""
    def seconds(value):
        return f"{value:9.2f}" if value is not None else f"{'-':>9}"
    rows = [f"{'controller':<20} {'settled':>8} {'min [s]':>9} {'median [s]':>10} {'max [s]':>9} "
            f"{'reset bursts':>12}"]
    for s in outcome["controllers"]:
        rows.append(f"{_label(s):<20} {str(s['settled']) + '/' + str(s['runs']):>8} "
                    f"{seconds(s['settling_min_s'])} {seconds(s['settling_median_s']):>10} "
                    f"{seconds(s['settling_max_s'])} {s['consecutive_reset_episodes']:12d}")
    return rows


def write_plot(outcome: dict, path: str) -> None:
    """Fig. 3.9: the error of every run per controller (grey), the fastest settled one in red."""
    from stage_control.plotting import _pyplot
    plt = _pyplot()
    summaries = outcome["controllers"]
    figure, axes = plt.subplots(len(summaries), 1, sharex=True, figsize=(8, 2.2 * len(summaries)))
    axes = np.atleast_1d(axes)
    time = np.arange(len(outcome["runs"][0]["error"])) * outcome["sample_time_s"]
    band_nm = outcome["band_m"] * 1e9
    for lane, (axis, summary) in enumerate(zip(axes, summaries)):
        mine = [r for r in outcome["runs"] if r["controller"] == lane]
        settled = [r for r in mine if r["settling_time_s"] is not None]
        fastest = min(settled, key=lambda r: r["settling_time_s"]) if settled else None
        for run in mine:
            if run is not fastest:
                axis.plot(time, run["error"] * 1e9, color="0.6", linewidth=0.6)
        if fastest is not None:
            axis.plot(time, fastest["error"] * 1e9, color="tab:red", linewidth=0.9)
        for level in (-band_nm, band_nm):
            axis.axhline(level, color="black", linestyle="--", linewidth=0.6)
        axis.set_ylim(-6 * band_nm, 6 * band_nm)
        axis.set_ylabel("error [nm]")
        axis.set_title(_label(summary), fontsize=9)
    axes[-1].set_xlabel("time [s]")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="stage-repeat", description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="nano_stage", help="preset (default nano_stage)")
    parser.add_argument("--controllers", type=parse_controllers, default=parse_controllers(DEFAULT_CONTROLLERS),
                        help=f"'pid' and reset alphas, comma-separated (default {DEFAULT_CONTROLLERS})")
    parser.add_argument("--runs", type=int, default=8, help="starts per controller (default 8, Fig. 3.9)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the starts (default 0)")
    parser.add_argument("--step", type=finite_float(0.0, 1.0e-3, strict_low=True, unit="m"), default=1.0e-6,
                        help="move length in m (default 1e-6)")
    parser.add_argument("--duration", type=finite_float(0.0, 3600.0, strict_low=True, unit="s"),
                        default=120.0, help="stage seconds per run (default 120)")
    parser.add_argument("--burst-gap", type=finite_float(0.0, 10.0, strict_low=True, unit="s"),
                        default=0.05, help="resets closer than this (s) form a burst (default 0.05)")
    parser.add_argument("--json", action="store_true", help="print a JSON object instead of the table")
    parser.add_argument("--plot", metavar="FILE", help="write a PNG like Fig. 3.9")
    args = parser.parse_args(argv)
    if not 1 <= args.runs <= 1000:
        parser.error(f"--runs={args.runs}: must be in [1, 1000]")
    if args.plot:
        from stage_control.plotting import require_matplotlib
        problem = require_matplotlib()
        if problem:
            print(f"stage-repeat: --plot: {problem}", file=sys.stderr)
            return 2
    from stage_sim.presets import PRESETS
    if args.preset not in PRESETS:
        parser.error(f"--preset={args.preset!r}: allowed values are {', '.join(PRESETS)}")
    outcome = repeat(args.preset, args.controllers, draw_starts(args.seed, args.runs), args.step,
                     args.duration, args.burst_gap, keep_errors=bool(args.plot))
    if args.plot:
        write_plot(outcome, args.plot)
    for run in outcome["runs"]:
        run.pop("error", None)
    if args.json:
        print(json.dumps(json_safe(outcome), allow_nan=False))
        return 0
    print(f"stage-repeat: {args.preset}, {args.step * 1e6:g} um, {args.runs} starts (seed {args.seed}), "
          f"{args.duration:g} s each")
    print("\n".join(table_rows(outcome)))
    if args.plot:
        print(f"plot: {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
