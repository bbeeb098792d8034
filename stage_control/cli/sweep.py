"""``stage-sweep``: bifurcation sweep over the overall gain Kc (Sec. 4.4) and alpha (Sec. 4.6.2).

For every gain (and alpha), every initial condition is simulated as one lane of the
compiled closed-loop kernel and classified as equilibrium, limit cycle, undetermined or diverged
(:mod:`stage_control.design.sweep`).  Prints a table, or one JSON object with
``--json``; ``--plot`` draws the bifurcation diagram (Figs 4.5/4.6) and
``--phase-plane KC`` the x1-x2 trajectories at one gain (Figs 4.7/4.8).

``--basin KC`` is a third mode: the basin sweep of Sec. 5.2 for the IC-aware PID
(:func:`stage_control.design.sweep.basin_sweep`): PID at gain KC from rest at errors
``+-e`` (``--basin-errors``, default a log grid from the band to the step), the class of each,
and the basin's radius ``basin_error_m`` that ``ic_pid`` switches on.

``--damped-reset-td1 T1,T2,..`` is the other mode: the Td1 sweep of damped reset
(4.21) against plain reset PID on the step of Figs 4.13-4.15
(:mod:`stage_control.design.reset_sweep`): settling time against alpha per Td1,
the largest safe alpha, the best alpha and its gain over plain reset PID, and
the chosen Td1; ``--plot`` draws settling time against alpha.
Bad values exit with status 2 and a message naming the argument and its range.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from stage_control.cli.common import finite_float, integer_in, plotting_refused
from stage_control.controllers import STRATEGIES
from stage_control.design.batch import RESET_STRATEGIES
from stage_control.design.reset_sweep import FIG_4_14_TARGET_M, ResetSweepSpec, sweep_reset_alpha
from stage_control.design.stability import preset_gain_range
from stage_control.design.sweep import (
    SweepSpec, basin_sweep, linear_strategy, parse_initial_conditions, phase_plane, run_sweep)
from stage_control.interface import json_safe
from stage_sim.presets import PRESETS, get_preset

MAX_KC_STEPS = 10000


def alpha_list(text: str) -> tuple[float, ...]:
    """An argparse type: comma-separated reset factors, each in [0, 1]."""
    parse_one = finite_float(0.0, 1.0)
    values = tuple(parse_one(part) for part in text.split(",") if part.strip())
    if not values:
        raise argparse.ArgumentTypeError("needs at least one alpha in [0, 1]")
    return values


def td1_list(text: str) -> tuple[float, ...]:
    """An argparse type: comma-separated motor derivative times Td1, each in (0, 10] s."""
    parse_one = finite_float(0.0, 10.0, strict_low=True, unit="s")
    values = tuple(parse_one(part) for part in text.split(",") if part.strip())
    if not values:
        raise argparse.ArgumentTypeError("needs at least one Td1 in (0, 10] s")
    return values


def scale_list(text: str) -> tuple[float, ...]:
    """An argparse type: comma-separated step multiples, each in (0, 100]."""
    parse_one = finite_float(0.0, 100.0, strict_low=True)
    values = tuple(parse_one(part) for part in text.split(",") if part.strip())
    if not values:
        raise argparse.ArgumentTypeError("needs at least one step multiple in (0, 100]")
    return values


def error_list(text: str) -> tuple[float, ...]:
    """An argparse type: comma-separated initial errors, each in (0, 1] m."""
    parse_one = finite_float(0.0, 1.0, strict_low=True, unit="m")
    values = tuple(parse_one(part) for part in text.split(",") if part.strip())
    if not values:
        raise argparse.ArgumentTypeError("needs at least one error in (0, 1] m")
    return values


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stage-sweep", description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="flexible_benchmark")
    parser.add_argument("--strategy", choices=STRATEGIES, help="controller (default pid)")
    parser.add_argument("--damped-reset-td1", type=td1_list, metavar="T1,T2,..",
                        help="Td1 sweep mode (s): damped reset at each Td1 and plain reset PID, each over "
                             "--alpha-sweep (default 0, 0.1, .., 1), step --target (default 5e-5 m), "
                             "Kc from --kc-min = --kc-max (default: the preset's)")
    parser.add_argument("--basin", type=finite_float(0.0, 1.0e12, strict_low=True, unit="N/m"), metavar="KC",
                        help="basin sweep mode (Sec. 5.2): PID at this Kc from rest at +-each error of "
                             "--basin-errors; prints the basin radius basin_error_m for ic_pid")
    parser.add_argument("--basin-errors", type=error_list, metavar="E1,E2,..",
                        help="with --basin: initial errors (m, each in (0, 1]); default: 4 per decade "
                             "from the preset's band to the step")
    parser.add_argument("--step-scales", type=scale_list, metavar="S1,S2,..",
                        help="with --damped-reset-td1: step sizes as multiples of the step, each in (0, 100]; "
                             "a point is safe only if it settles at every size (default 1)")
    gains = parser.add_argument_group("gains, overall form (4.3): kp = Kc, kd = Kc Td, ki = Kc/Ti")
    gains.add_argument("--kc-min", type=finite_float(0.0, strict_low=True, unit="N/m"),
                       help="smallest gain (required, except with --damped-reset-td1)")
    gains.add_argument("--kc-max", type=finite_float(0.0, strict_low=True, unit="N/m"),
                       help="largest gain (required, except with --damped-reset-td1)")
    gains.add_argument("--kc-steps", type=integer_in(1, MAX_KC_STEPS), default=20,
                       help="number of gains, evenly spaced from --kc-min to --kc-max (default 20)")
    gains.add_argument("--td", type=finite_float(0.0, unit="s"), help="derivative time Td (default: preset's)")
    gains.add_argument("--ti", type=finite_float(0.0, strict_low=True, unit="s"),
                       help="integral time Ti (default: preset's)")
    gains.add_argument("--td-motor", type=finite_float(0.0, unit="s"),
                       help="Td1 of damped reset (4.21) (default: preset's)")
    reset = parser.add_argument_group("reset (3.10e, 3.13b)")
    reset.add_argument("--alpha-sweep", type=alpha_list, metavar="A,B,..",
                       help="reset factors to sweep (reset strategies; default: the preset's alpha)")
    reset.add_argument("--eta1", type=finite_float(0.0, unit="N/s"))
    reset.add_argument("--eta2", type=finite_float(0.0, unit="N"))
    run = parser.add_argument_group("runs")
    run.add_argument("--initial-conditions", metavar="SPEC",
                     help="';'-separated starts 'e1,e2,v1,v2,i' (2-DOF) or 'e,v,i' (1-DOF): position "
                          "errors from the target (m), velocities (m/s), integral term (N); missing "
                          "fields are 0. Write --initial-conditions=SPEC when SPEC starts with '-'. "
                          "Default: from rest at 1, 3, 0.5 and 0.2 times the step")
    run.add_argument("--target", type=finite_float(unit="m"), help="step target (default: preset's)")
    run.add_argument("--duration", type=finite_float(0.0, 3600.0, strict_low=True, unit="s"),
                     help="length of each run (default: preset's)")
    run.add_argument("--window", type=finite_float(0.0, strict_low=True, unit="s"),
                     help="final window for the classification (default: last quarter of the run)")
    run.add_argument("--cycle-threshold", type=finite_float(0.0, strict_low=True, unit="m"),
                     help="max - min of the load position that counts as a limit cycle "
                          "(default: 1%% of the step, at least 10 encoder counts)")
    run.add_argument("--tolerance", type=finite_float(0.0, strict_low=True, unit="m"),
                     help="distance to the equilibrium set that counts as inside "
                          "(default: 1%% of the step, at least 2 encoder counts)")
    run.add_argument("--workers", type=integer_in(1, max(1, os.cpu_count() or 1)),
                     default=min(2, os.cpu_count() or 1), help="threads running the lanes (default: 2)")
    output = parser.add_argument_group("output")
    output.add_argument("--json", action="store_true", help="print one JSON object")
    output.add_argument("--plot", metavar="FILE",
                        help="write the bifurcation diagram (or, with several alphas, the alpha map) as PNG")
    output.add_argument("--phase-plane", type=finite_float(0.0, strict_low=True, unit="N/m"), metavar="KC",
                        help="also draw the x1-x2 phase plane at this gain (2-DOF presets)")
    output.add_argument("--phase-plane-file", metavar="FILE", default="phase_plane.png",
                        help="where --phase-plane writes its PNG (default: phase_plane.png)")
    return parser


class ProgressBar:
    """A one-line progress bar on stderr, drawn only when stderr is a terminal."""

    def __init__(self, stream=sys.stderr, width: int = 40) -> None:
        self.stream = stream
        self.width = width
        self.enabled = stream.isatty()
        self.started = time.monotonic()

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled or total <= 0:
            return
        fraction = min(1.0, done / total)
        filled = int(round(self.width * fraction))
        elapsed = time.monotonic() - self.started
        self.stream.write(f"\r[{'#' * filled}{'.' * (self.width - filled)}] {100 * fraction:5.1f}% "
                          f"{elapsed:6.1f} s")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.basin is not None:
        return _basin_main(parser, args)
    if args.basin_errors is not None:
        parser.error("argument --basin-errors: only with --basin")
    if args.damped_reset_td1 is not None:
        return _td1_main(parser, args)
    if args.step_scales is not None:
        parser.error("argument --step-scales: only with --damped-reset-td1")
    for name in ("kc_min", "kc_max"):
        if getattr(args, name) is None:
            parser.error(f"argument --{name.replace('_', '-')} is required (except with --damped-reset-td1)")
    args.strategy = args.strategy or "pid"
    if args.kc_min > args.kc_max:
        parser.error(f"argument --kc-min: {args.kc_min:g} is outside the allowed range "
                     f"(0, --kc-max={args.kc_max:g}] N/m")
    if args.alpha_sweep and args.strategy not in RESET_STRATEGIES:
        parser.error(f"argument --alpha-sweep: only for the strategies {', '.join(RESET_STRATEGIES)}")
    preset = get_preset(args.preset)
    if args.phase_plane is not None and preset.plant.dof != 2:
        parser.error(f"argument --phase-plane: preset {args.preset} has one mass; the x1-x2 plane needs two")
    initial_conditions = None
    if args.initial_conditions is not None:
        try:
            initial_conditions = parse_initial_conditions(args.initial_conditions, preset.plant.dof)
        except ValueError as error:
            parser.error(f"argument --initial-conditions: {error}")
    overrides = {name: value for name, value in (("td", args.td), ("ti", args.ti),
                                                 ("td_motor", args.td_motor), ("eta1", args.eta1),
                                                 ("eta2", args.eta2)) if value is not None}
    kc_values = tuple(float(k) for k in np.linspace(args.kc_min, args.kc_max, args.kc_steps))
    spec = SweepSpec(args.preset, args.strategy, kc_values, initial_conditions, args.alpha_sweep,
                     args.target, args.duration, args.window, args.cycle_threshold, args.tolerance,
                     overrides)
    bar = ProgressBar()
    try:
        result = run_sweep(spec, workers=args.workers, progress=bar)
    except ValueError as error:
        bar.close()
        parser.error(str(error))
    bar.close()
    linear = preset_gain_range(preset, linear_strategy(args.strategy), args.td, args.ti, args.td_motor)
    outside = [kc for kc in kc_values if not linear.contains(kc)]
    if outside:
        print(f"warning: {len(outside)} swept gain(s) lie outside the linear stability range "
              f"{[i.as_dict() for i in linear.intervals]} N/m", file=sys.stderr)
    output = result.as_dict()
    output["linear_stability"] = linear.as_dict()
    problem = _plots(args, result, spec, output)
    if problem:
        print(problem, file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(json_safe(output), allow_nan=False))
    else:
        _print_table(result, output)
    return 0


#: arguments of the gain sweep that the basin sweep does not take
_NOT_IN_BASIN_MODE = ("kc_min", "kc_max", "kc_steps", "alpha_sweep", "eta1", "eta2", "initial_conditions",
                      "window", "cycle_threshold", "tolerance", "phase_plane", "plot", "damped_reset_td1",
                      "step_scales")


def _basin_main(parser, args) -> int:
    """``--basin KC``: the basin sweep of the high-gain PID (Sec. 5.2)."""
    defaults = build_parser().parse_args(["--basin", "1"])
    for name in _NOT_IN_BASIN_MODE:
        if getattr(args, name) != getattr(defaults, name):
            parser.error(f"argument --{name.replace('_', '-')}: not used with --basin "
                         "(it sweeps the initial error at one gain)")
    if args.strategy not in (None, "pid"):
        parser.error("argument --strategy: --basin sweeps pid (the law ic_pid runs inside the basin)")
    overrides = {name: value for name, value in (("td", args.td), ("ti", args.ti)) if value is not None}
    try:
        result = basin_sweep(args.preset, args.basin, errors=args.basin_errors, target=args.target,
                             duration=args.duration, workers=args.workers, overrides=overrides)
    except ValueError as error:
        parser.error(str(error))
    output = result.as_dict()
    if args.json:
        print(json.dumps(json_safe(output), allow_nan=False))
        return 0
    print(f"{args.preset} / pid at Kc = {args.basin:g} N/m: starts from rest at +-e, {result.sweep.duration:g} s "
          f"runs; settled = within the band {get_preset(args.preset).band:g} m at the end")
    print(f"{'e [m]':>12} {'+e':>13} {'-e':>13}")
    for error, (positive, negative) in zip(result.errors, result.classes):
        print(f"{error:12.3e} {positive:>13} {negative:>13}")
    basin = "none (the smallest start does not settle)" if result.basin_error is None else f"{result.basin_error:g} m"
    print(f"basin_error: {basin}; first start outside: "
          + ("none swept" if result.first_outside is None else f"{result.first_outside:g} m"))
    return 0


#: arguments of the gain sweep that the Td1 sweep does not take
_NOT_IN_TD1_MODE = ("strategy", "kc_steps", "td", "ti", "td_motor", "eta1", "eta2", "initial_conditions",
                    "window", "cycle_threshold", "tolerance", "phase_plane")


def _td1_main(parser, args) -> int:
    """``--damped-reset-td1``: the Td1 sweep of damped reset against plain reset PID."""
    defaults = build_parser().parse_args(["--damped-reset-td1", "1"])
    for name in _NOT_IN_TD1_MODE:
        if getattr(args, name) != getattr(defaults, name):
            parser.error(f"argument --{name.replace('_', '-')}: not used with --damped-reset-td1 "
                         "(it sweeps reset_pid and damped_reset over Td1 and alpha)")
    if (args.kc_min is None) != (args.kc_max is None) or (args.kc_min is not None and args.kc_min != args.kc_max):
        parser.error("argument --kc-min/--kc-max: with --damped-reset-td1 give one gain as "
                     "--kc-min K --kc-max K, or neither (the preset's)")
    spec = ResetSweepSpec(preset=args.preset, td1_values=args.damped_reset_td1,
                          target=FIG_4_14_TARGET_M if args.target is None else args.target,
                          duration=args.duration, kc=args.kc_min, step_scales=args.step_scales or (1.0,),
                          **({"alphas": tuple(sorted(set(args.alpha_sweep)))} if args.alpha_sweep else {}))
    if args.plot and plotting_refused("stage-sweep"):
        return 2
    try:
        result = sweep_reset_alpha(spec, workers=args.workers)
    except ValueError as error:
        parser.error(str(error))
    output = result.as_dict()
    if args.plot:
        plot_td1_sweep(result, args.plot)
        output["plot"] = args.plot
    if args.json:
        print(json.dumps(json_safe(output), allow_nan=False))
    else:
        print("\n".join(td1_table_rows(result)))
        if args.plot:
            print(f"plot written to {args.plot}")
    return 0


def _seconds(value) -> str:
    return "-" if value is None else f"{value:.2f}"


def td1_table_rows(result) -> list[str]:
    """The Td1 sweep as text: settling time (s, ``-`` not settled) per alpha, then the summary per curve."""
    alphas = result.spec.alphas
    steps = ", ".join(f"{target:g}" for target in result.targets)
    worst = " (the slowest of the steps)" if len(result.targets) > 1 else ""
    rows = [f"{result.spec.preset}: step to {steps} m, Kc = {result.kc:g} N/m, {result.duration:g} s "
            f"runs, settled for good in {result.band:g} m for {result.dwell:g} s; settling time [s]{worst} per alpha",
            f"{'controller':<22}" + "".join(f"{a:>7g}" for a in alphas)]
    curves = (result.plain,) + result.damped
    for curve in curves:
        rows.append(f"{_curve_label(curve):<22}" + "".join(f"{_seconds(p.settling_time_s):>7}"
                                                         for p in curve.points))
    rows.append("")
    rows.append(f"{'controller':<22} {'safe alpha':>10} {'best alpha':>10} {'best [s]':>9} "
                f"{'no reset [s]':>12} {'gain':>6}")
    for curve in curves:
        best = curve.best
        gain = result.gain(curve)
        safe = curve.largest_safe_alpha
        rows.append(f"{_curve_label(curve):<22} {'-' if safe is None else f'{safe:g}':>10} "
                    f"{'-' if best is None else f'{best.alpha:g}':>10} "
                    f"{_seconds(None if best is None else best.settling_time_s):>9} "
                    f"{_seconds(curve.without_reset.settling_time_s):>12} "
                    f"{'-' if gain is None else f'{gain:.2f}':>6}")
    chosen = result.chosen()
    rows.append("chosen Td1: " + ("none settles" if chosen is None else
                                  f"{chosen.td1:g} s (largest safe alpha, then largest gain)"))
    return rows


def _curve_label(curve) -> str:
    return "reset_pid" if curve.strategy == "reset_pid" else f"damped Td1={curve.td1:g} s"


def plot_td1_sweep(result, path: str) -> None:
    """Settling time against alpha, one line per curve; a cross at the top where a run does not settle."""
    from stage_control.bags.plotting import _pyplot
    plt = _pyplot()
    figure, ax = plt.subplots(figsize=(8, 4.5))
    ceiling = result.duration
    for index, curve in enumerate((result.plain,) + result.damped):
        color = "black" if curve.strategy == "reset_pid" else f"C{index - 1}"
        alphas = [p.alpha for p in curve.points]
        times = [p.settling_time_s if p.settling_time_s is not None else np.nan for p in curve.points]
        ax.plot(alphas, times, "o-", color=color, ms=4, lw=1.2 if curve.strategy == "reset_pid" else 0.9,
                label=_curve_label(curve))
        misses = [p.alpha for p in curve.points if p.settling_time_s is None]
        ax.plot(misses, [ceiling] * len(misses), "x", color=color, ms=6)
        safe = curve.largest_safe_alpha
        if safe is not None:
            ax.axvline(safe, color=color, lw=0.5, ls=":")
    ax.set_xlabel("alpha")
    ax.set_ylabel("settling time [s] (x: not settled)")
    ax.set_ylim(0.0, ceiling * 1.05)
    steps = ", ".join(f"{target:g}" for target in result.targets)
    ax.set_title(f"{result.spec.preset}, step to {steps} m: damped reset (4.21) against reset PID", fontsize=9)
    ax.legend(fontsize=7, ncol=2)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def _plots(args, result, spec, output: dict) -> str:
    if not (args.plot or args.phase_plane is not None):
        return ""
    from stage_control.bags.plotting import plot_phase_plane, require_matplotlib
    problem = require_matplotlib()
    if problem:
        return problem
    if args.plot:
        if len(result.alphas) > 1:
            plot_alpha_map(result, args.plot)
        else:
            plot_bifurcation(result, args.plot)
        output["plot"] = args.plot
    if args.phase_plane is not None:
        trajectories, x2_interval = phase_plane(spec, args.phase_plane)
        low, high = x2_interval
        if high - low < 2 * result.tolerance:  # the PID set is the line x2 = 0: show the tolerance
            low, high = low - result.tolerance, high + result.tolerance
        plot_phase_plane(trajectories, args.phase_plane_file,
                         title=f"{result.preset} / {result.strategy}, Kc = {args.phase_plane:g} N/m",
                         equilibrium_x2=(low, high))
        output["phase_plane"] = args.phase_plane_file
    return ""


def _print_table(result, output: dict) -> None:
    labels = [ic.label for ic in result.initial_conditions]
    print(f"{result.preset} / {result.strategy}: {len(result.points)} runs of {result.duration:g} s, "
          f"classified over the last {result.window:g} s")
    print(f"{'Kc [N/m]':>10} {'alpha':>6}  " + "  ".join(f"{label:>13}" for label in labels)
          + f"  {'max x2 range [m]':>16}")
    for kc in result.kc_values:
        for alpha in result.alphas:
            row = [p for p in result.points if p.kc == kc and p.alpha == alpha]
            ranges = [p.window_range["x2" if "x2" in p.window_range else "x1"] for p in row]
            finite = [r for r in ranges if r is not None]
            alpha_text = "-" if alpha is None else f"{alpha:g}"
            print(f"{kc:10.1f} {alpha_text:>6}  " + "  ".join(f"{p.classification:>13}" for p in row)
                  + f"  {max(finite) if finite else float('nan'):16.3e}")
    if len(result.alphas) > 1:
        for kc, alphas in result.alphas_without_cycle().items():
            print(f"Kc = {kc:g} N/m: no limit cycle at alpha = {', '.join(f'{a:g}' for a in alphas) or 'none'}")
    onset = result.limit_cycle_onset_kc
    print("limit-cycle onset: " + ("none in the swept range" if onset is None else f"Kc = {onset:g} N/m"))
    for name in ("plot", "phase_plane"):
        if name in output:
            print(f"{name.replace('_', ' ')} written to {output[name]}")


def plot_bifurcation(result, path: str) -> None:
    """Bifurcation diagram (Figs 4.5/4.6): one panel per state against Kc.

    Limit cycles are drawn as their max - min over the final window (open
    markers, dashed), the other runs as their final value (dots); the grey band
    is the analytic equilibrium set of App. E at each gain.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = tuple(n for n in result.names if n != "xi" or result.strategy != "pd")  # PD has no xi
    kcs = np.array(result.kc_values)
    bands = [result.equilibrium_intervals(kc) for kc in result.kc_values]
    figure, axes = plt.subplots(len(names), 1, figsize=(8, 2.0 * len(names)), sharex=True)
    units = {"x": "m", "v": "m/s", "xi": "m s"}
    for ax, name in zip(axes, names):
        low = np.array([b[name][0] for b in bands])
        high = np.array([b[name][1] for b in bands])
        ax.fill_between(kcs, low, high, color="0.8", label="equilibrium set (App. E)")
        ax.plot(kcs, low, color="black", lw=0.8)
        ax.plot(kcs, high, color="black", lw=0.8)
        for index, ic in enumerate(result.initial_conditions):
            points = [p for p in result.points if p.initial_condition == index and p.alpha == result.alphas[0]]
            cycle = [(p.kc, p.window_range[name]) for p in points if p.classification == "limit_cycle"]
            rest = [(p.kc, p.final[name]) for p in points
                    if p.classification != "limit_cycle" and p.final[name] is not None]
            color = f"C{index}"
            if cycle:
                ax.plot(*zip(*cycle), "o--", mfc="none", ms=3, lw=0.6, color=color,
                        label=f"{ic.label}: max - min of limit cycle")
            if rest:
                ax.plot(*zip(*rest), ".", ms=3, color=color, label=f"{ic.label}: final value")
        unit = units["xi" if name == "xi" else name[0]]
        ax.set_ylabel(f"{name} [{unit}]")
    axes[0].set_title(f"{result.preset} / {result.strategy}: bifurcation diagram")
    handles, labels = axes[0].get_legend_handles_labels()
    figure.legend(handles, labels, loc="lower center", ncol=3, fontsize=7)
    axes[-1].set_xlabel("Kc [N/m]")
    figure.tight_layout(rect=(0.0, 0.08, 1.0, 1.0))
    figure.savefig(path, dpi=110)
    plt.close(figure)


def plot_alpha_map(result, path: str) -> None:
    """Kc against alpha (Sec. 4.6.2): red where some start ends in a limit cycle."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    figure, ax = plt.subplots(figsize=(7, 4))
    for kc in result.kc_values:
        for alpha in result.alphas:
            hunts = any(p.kc == kc and p.alpha == alpha and p.classification == "limit_cycle"
                        for p in result.points)
            ax.plot(kc, alpha, "s", color="tab:red" if hunts else "tab:green", ms=6)
    ax.plot([], [], "s", color="tab:red", label="limit cycle from some start")
    ax.plot([], [], "s", color="tab:green", label="no limit cycle")
    ax.set_xlabel("Kc [N/m]")
    ax.set_ylabel("alpha")
    ax.set_title(f"{result.preset} / {result.strategy}: reset factor without hunting")
    ax.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


if __name__ == "__main__":
    sys.exit(main())
