"""``stage-simulate``: one in-process closed-loop run of a preset under one strategy.

Prints a summary (or one JSON object with ``--json``) and optionally a plot.
Every override defaults to the preset's value; bad values exit with status 2
and a message naming the argument and its allowed range.
"""
from __future__ import annotations

import argparse
import json
import sys

from stage_control.cli.common import TABLE_HEADER, finite_float, format_metrics_row, plotting_refused
from stage_control.controllers import STRATEGIES
from stage_control.interface import json_safe
from stage_control.simulation import build_scenario, simulate
from stage_sim.presets import PRESETS, load_preset_file


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stage-simulate", description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="nano_stage")
    parser.add_argument("--preset-file", metavar="FILE",
                        help="a JSON preset file (e.g. from stage-identify fit); overrides --preset")
    parser.add_argument("--strategy", choices=STRATEGIES, default=None,
                        help="controller (default: the preset's)")
    gains = parser.add_argument_group("gains, 1-DOF form (3.7)")
    gains.add_argument("--kp", type=finite_float(0.0, strict_low=True, unit="N/m"))
    gains.add_argument("--ki", type=finite_float(0.0, unit="N/(m s)"))
    gains.add_argument("--kd", type=finite_float(0.0, unit="N s/m"))
    overall = parser.add_argument_group("gains, overall form (4.3): kp = Kc, kd = Kc Td, ki = Kc/Ti")
    overall.add_argument("--kc", type=finite_float(0.0, strict_low=True, unit="N/m"))
    overall.add_argument("--td", type=finite_float(0.0, unit="s"))
    overall.add_argument("--ti", type=finite_float(0.0, strict_low=True, unit="s"))
    overall.add_argument("--kc-pd", type=finite_float(0.0, strict_low=True, unit="N/m"),
                         help="gain of the PD phase of the switched strategy (4.20)")
    overall.add_argument("--td-motor", type=finite_float(0.0, unit="s"),
                         help="Td1 of damped reset (4.21): motor damping Td1 Kc")
    basin = parser.add_argument_group("ic_pid (Sec. 5.2)")
    basin.add_argument("--basin-gain", type=finite_float(1.0, 1.0e3),
                       help="Kc inside the basin over Kc outside it (default: preset's)")
    basin.add_argument("--basin-error", type=finite_float(0.0, 1.0e3, strict_low=True, unit="m"),
                       help="the switching surface |e| <= basin_error, from stage-sweep --basin (default: preset's)")
    reset = parser.add_argument_group("reset (3.10e, 3.13b)")
    reset.add_argument("--alpha", type=finite_float(0.0, 1.0))
    reset.add_argument("--eta1", type=finite_float(0.0, unit="N/s"))
    reset.add_argument("--eta2", type=finite_float(0.0, unit="N"))
    run = parser.add_argument_group("run")
    run.add_argument("--target", type=finite_float(unit="m"), help="setpoint (m)")
    run.add_argument("--duration", type=finite_float(0.0, 3600.0, strict_low=True, unit="s"))
    run.add_argument("--dt", type=finite_float(1e-6, 0.1, unit="s"), help="controller sample time (s)")
    run.add_argument("--band", type=finite_float(0.0, strict_low=True, unit="m"),
                     help="in-position band (m)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--plot", metavar="FILE", help="write a PNG plot of the run")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        preset = load_preset_file(args.preset_file) if args.preset_file else args.preset
        scenario = build_scenario(
            preset, args.strategy, target=args.target, duration=args.duration,
            sample_time=args.dt, band=args.band, kp=args.kp, ki=args.ki, kd=args.kd, kc=args.kc,
            td=args.td, ti=args.ti, kc_pd=args.kc_pd, td_motor=args.td_motor, alpha=args.alpha,
            eta1=args.eta1, eta2=args.eta2, basin_gain=args.basin_gain, basin_error=args.basin_error)
    except ValueError as error:
        parser.error(str(error))
    for warning in scenario.controller.warnings():
        print(f"warning: {warning}", file=sys.stderr)
    trace = simulate(scenario)
    metrics = trace.metrics()
    result = {"preset": scenario.preset.name, "strategy": scenario.controller.strategy,
              "target_m": scenario.target, "duration_s": scenario.duration,
              "sample_time_s": scenario.sample_time, "controller": scenario.controller.as_dict(),
              **metrics.as_dict()}
    if args.plot:
        if plotting_refused("stage-simulate"):
            return 2
        from stage_control.bags.plotting import plot_trace
        plot_trace(trace, args.plot)
        result["plot"] = args.plot
    if args.json:
        print(json.dumps(json_safe(result), allow_nan=False))
    else:
        print(TABLE_HEADER)
        print(format_metrics_row(f"{scenario.preset.name}/{scenario.controller.strategy}", result))
        if args.plot:
            print(f"plot written to {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
