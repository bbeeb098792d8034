"""``stage-analyze``: settling metrics of recorded runs, a comparison table, repeatability, plots.

Each goal found in the bags is one run.  Prints a table (or, with ``--json``,
a list with one object per run); several runs of the same move also give the
spread of the settling time.  Bad arguments exit with status 2.
"""
from __future__ import annotations

import argparse
import json
import sys

from stage_control.cli.common import finite_float, plotting_refused
from stage_control.interface import json_safe


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stage-analyze", description=__doc__.splitlines()[0])
    parser.add_argument("bags", nargs="+", metavar="BAG",
                        help="bag folder (with metadata.yaml) or a folder of bags, e.g. bags/")
    parser.add_argument("--band", type=finite_float(0.0, strict_low=True, unit="m"),
                        help="in-position band in m (default: each goal's band_m)")
    parser.add_argument("--json", action="store_true", help="print a JSON list, one object per run")
    parser.add_argument("--plot", metavar="DIR", help="write PNG plots of every run into DIR")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from stage_control.bags import analysis
    if args.plot and plotting_refused("stage-analyze"):
        return 2
    try:
        runs = analysis.load_runs(args.bags, true_state=bool(args.plot))
    except FileNotFoundError as error:
        parser.error(str(error))
    if not runs:
        print("stage-analyze: no goal with controller samples in the given bags", file=sys.stderr)
        return 1
    summaries = [run.summary(args.band) for run in runs]
    plots = analysis.write_plots(runs, args.plot, args.band) if args.plot else []
    if args.json:
        print(json.dumps(json_safe(summaries), allow_nan=False))
        return 0
    print("\n".join(analysis.comparison_rows(summaries)))
    spread = analysis.repeatability(summaries)
    if spread:
        print("\nrepeatability (runs of the same move):")
        print("\n".join(analysis.repeatability_rows(spread)))
    if plots:
        print(f"\n{len(plots)} plots written to {args.plot}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
