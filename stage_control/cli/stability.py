"""``stage-stability``: the overall gains Kc that stabilise the friction-free closed loop (App. F).

Eigenvalue scan with exact refinement of every bound (:mod:`stage_control.design.stability`),
cross-checked by the Routh-Hurwitz criterion at the middle of each interval.
For 1-DOF presets also checks Assumption 1 (Sec. 3.3.2) for the preset's own gains.
``--lmi circle|synthesis|bendixson`` runs one LMI condition of Sec. 4.5 / App. G instead
(:mod:`stage_control.design.lmi`): feasible, infeasible or borderline, with the solver's status and margin.
Bad values exit with status 2 and a message naming the argument and its range.
"""
from __future__ import annotations

import argparse
import json
import math
import sys

from stage_control.cli.common import finite_float
from stage_control.design.stability import (
    INTEGRATING_STRATEGIES, assumption_one, characteristic_polynomial, is_hurwitz, overall_gains,
    preset_gain_range)
from stage_control.design.lmi import LMI_KINDS, preset_lmi
from stage_control.interface import json_safe
from stage_control.simulation import resolve_gains
from stage_sim.presets import PRESETS, get_preset, load_preset_file

STRATEGIES = ("pd", "pid", "damped_reset")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stage-stability", description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="flexible_benchmark")
    parser.add_argument("--preset-file", metavar="FILE",
                        help="a JSON preset file (e.g. from stage-identify fit); overrides --preset")
    parser.add_argument("--strategy", choices=STRATEGIES, default="pid")
    parser.add_argument("--td", type=finite_float(0.0, unit="s"), help="derivative time Td (default: preset's)")
    parser.add_argument("--ti", type=finite_float(0.0, strict_low=True, unit="s"),
                        help="integral time Ti, ki = Kc / Ti (default: preset's; not used by pd)")
    parser.add_argument("--td-motor", type=finite_float(0.0, unit="s"),
                        help="motor derivative time Td1 of (4.21), kd_motor = Kc Td1 "
                             "(default: preset's for damped_reset, else 0)")
    parser.add_argument("--lmi", choices=LMI_KINDS,
                        help="an LMI condition instead of the range: circle criterion / KYP (G.1) and "
                             "Bendixson-like (4.14) at --kc, or KYP synthesis of K_full (G.2)")
    parser.add_argument("--kc", type=finite_float(0.0, 1.0e12, strict_low=True, unit="N/m"),
                        help="overall gain for --lmi circle|bendixson (default: preset's)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    return parser


def _lmi_main(parser, args, preset) -> int:
    """``--lmi``: one condition of Sec. 4.5; a condition that cannot be posed exits with status 2."""
    if args.lmi == "synthesis":
        for name in ("kc", "td", "ti", "td_motor"):
            if getattr(args, name) is not None:
                parser.error(f"argument --{name.replace('_', '-')}: not used with --lmi synthesis "
                             "(it designs the full-state K of Sec. 4.5.1)")
    try:
        result = preset_lmi(preset, args.lmi, args.strategy, args.kc, args.td, args.ti, args.td_motor)
    except ValueError as error:
        parser.error(f"argument --lmi: {error}")
    output = dict(result.as_dict(), preset=preset.name,
                  strategy=None if args.lmi == "synthesis" else args.strategy)
    if args.json:
        print(json.dumps(json_safe(output), allow_nan=False))
        return 0
    margin = "-" if result.margin is None else f"{result.margin:.3g}"
    where = "" if args.lmi == "synthesis" else f" / {args.strategy}, Kc = {output['kc']:g} N/m"
    print(f"{preset.name}{where}: {args.lmi}: {result.verdict.upper()} (solver {result.solver}, status "
          f"{result.status}, margin {margin}, tolerance {result.tolerance:g})")
    print(f"  {result.reason}")
    if "positive_real" in output:
        check = output["positive_real"]
        zero = '-' if check['g_at_zero'] is None else f"{check['g_at_zero']:.3g}"
        print(f"  Re G(j0) = {zero}, min Re G(jw) = {check['min_re_g']:.3g} "
              f"at w = {check['at_omega_rad_s']:.3g} rad/s")
    if "k_full" in output:
        print("  K_full = [" + ", ".join(f"{k:.6g}" for k in output["k_full"]) + "] on "
              + ", ".join(output["states"]))
    return 0


def routh_check(plant, strategy: str, stability) -> list[dict]:
    """Routh-Hurwitz verdict (App. F) at the geometric middle of each interval."""
    out = []
    for interval in stability.intervals:
        low = interval.kc_min if interval.kc_min > 0.0 else stability.scan[0]
        high = interval.kc_max if math.isfinite(interval.kc_max) else stability.scan[1]
        kc = math.sqrt(low * high)
        kp, ki, kd, kd_motor = overall_gains(kc, stability.td, stability.ti, stability.td_motor)
        coefficients = characteristic_polynomial(plant, kp, ki, kd, kd_motor,
                                                 integral=strategy in INTEGRATING_STRATEGIES)
        out.append({"kc": kc, "hurwitz": is_hurwitz(coefficients)})
    return out


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        preset = load_preset_file(args.preset_file) if args.preset_file else get_preset(args.preset)
    except (OSError, ValueError) as error:
        parser.error(f"argument --preset-file: {error}")
    if args.lmi:
        return _lmi_main(parser, args, preset)
    if args.kc is not None:
        parser.error("argument --kc: only with --lmi circle|bendixson (the range scans every Kc)")
    try:
        stability = preset_gain_range(preset, args.strategy, args.td, args.ti, args.td_motor)
    except ValueError as error:
        parser.error(str(error))
    result = stability.as_dict()
    result["preset"] = preset.name
    result["routh_hurwitz_check"] = routh_check(preset.plant, args.strategy, stability)
    if preset.plant.dof == 1:
        # Assumption 1 concerns the PID gain set, also when the PD range is asked for
        fields_ = resolve_gains(preset.gains("pid" if args.strategy == "pd" else args.strategy))
        result["assumption_1"] = assumption_one(fields_["kp"], fields_["ki"], fields_["kd"],
                                                preset.plant.masses[0]).as_dict()
    if args.json:
        print(json.dumps(json_safe(result), allow_nan=False))
        return 0
    ti_text = "-" if stability.ti is None else f"{stability.ti:g} s"
    print(f"{args.preset} / {args.strategy}: Td = {stability.td:g} s, Ti = {ti_text}, "
          f"Td1 = {stability.td_motor:g} s")
    if not stability.intervals:
        print(f"no Kc in [{stability.scan[0]:g}, {stability.scan[1]:g}] N/m stabilises the linear loop")
    for interval in stability.intervals:
        upper = f"{interval.kc_max:.6g}" if math.isfinite(interval.kc_max) else "inf"
        print(f"  stable for {interval.kc_min:.6g} < Kc < {upper} N/m")
    for check in result["routh_hurwitz_check"]:
        print(f"  Routh-Hurwitz at Kc = {check['kc']:.6g}: {'stable' if check['hurwitz'] else 'NOT stable'}")
    if "assumption_1" in result:
        a1 = result["assumption_1"]
        print(f"  Assumption 1 for the preset's gains (kp={a1['kp']:g}, ki={a1['ki']:g}, kd={a1['kd']:g}): "
              + ("holds" if a1["holds"] else "violated: " + "; ".join(a1["violations"])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
