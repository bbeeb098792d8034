"""Helpers shared by the command-line tools: argument types with clear range errors."""
from __future__ import annotations

import argparse
import math
import sys


def finite_float(low: float | None = None, high: float | None = None, *, strict_low: bool = False,
                 unit: str = ""):
    """An argparse type: a finite float within ``[low, high]`` (``(low, ...`` if ``strict_low``)."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        too_low = low is not None and (value <= low if strict_low else value < low)
        too_high = high is not None and value > high
        if not math.isfinite(value) or too_low or too_high:
            left = "(" if strict_low else "["
            lo = "-inf" if low is None else f"{low:g}"
            hi = "inf" if high is None else f"{high:g}"
            closing = ")" if high is None else "]"
            raise argparse.ArgumentTypeError(
                f"{text} is outside the allowed range {left}{lo}, {hi}{closing} {unit}".rstrip())
        return value
    return parse


def integer_in(low: int, high: int | None = None, note: str = ""):
    """An argparse type: an integer within ``[low, high]`` (``[low, inf)`` without ``high``);
    ``note`` follows the range when a value is refused."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < low or (high is not None and value > high):
            bounds = f"[{low}, inf)" if high is None else f"[{low}, {high}]"
            raise argparse.ArgumentTypeError(f"{value} is outside the allowed range {bounds}{note}")
        return value
    return parse


def format_metrics_row(label: str, metrics: dict) -> str:
    """One aligned table row: label, settled, settling time, final error, overshoot, resets, cycle."""
    settle = metrics.get("settling_time_s")
    settle_text = f"{settle:9.3f}" if settle is not None else "        -"
    cycle = "yes" if metrics.get("limit_cycle") else "no"
    return (f"{label:<28} {'yes' if metrics['settled'] else 'no':>7} {settle_text} "
            f"{metrics['final_error_m'] * 1e9:12.1f} {metrics['overshoot_m'] * 1e9:12.1f} "
            f"{metrics['resets']:6d} {cycle:>5}")


TABLE_HEADER = (f"{'run':<28} {'settled':>7} {'t_s [s]':>9} {'e_final[nm]':>12} "
                f"{'overshoot[nm]':>12} {'resets':>6} {'cycle':>5}")


def plotting_refused(prog: str) -> bool:
    """True (after saying why on stderr) when ``--plot`` was asked for without matplotlib:
    the command then exits with status 2 before doing any work."""
    from stage_control.bags.plotting import require_matplotlib
    problem = require_matplotlib()
    if problem:
        print(f"{prog}: --plot: {problem}", file=sys.stderr)
    return bool(problem)
