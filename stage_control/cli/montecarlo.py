"""``stage-montecarlo``: settling-time distribution per alpha/eta2 over friction uncertainty (design chart).

Draws ``--samples`` friction laws and starts (uniform in the given ranges,
sample ``i`` from its own seeded generator) and runs every grid point of
``--alphas`` x ``--eta2`` on each, in process on the compiled kernel
(``--workers`` threads), on a new Dask LocalCluster (``--local-cluster N``
worker processes) or on an existing Dask scheduler (``--scheduler ADDRESS``).
The chunks (``--chunk`` samples each) are deterministic, so every way of
running gives the same chart.  Prints one row per grid point (fraction settled,
median, 90th and 95th percentile of the settling time; ``-`` where the
percentile falls on a move not settled within ``--window``) and the grid point
with the best 95th percentile.  ``--csv`` writes that table, ``--raw-csv`` one
row per sample, ``--plot`` the chart.  Bad arguments exit with status 2.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import sys

import numpy as np

from stage_control.cli.common import finite_float, plotting_refused
from stage_control.interface import json_safe


def parse_values(text: str) -> tuple[float, ...]:
    """``a,b,c`` or ``low:high:count`` (``count`` points including both ends)."""
    try:
        if ":" in text:
            low, high, count = text.split(":")
            return tuple(float(v) for v in np.round(np.linspace(float(low), float(high), int(count)), 6))
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a,b,c or low:high:count") from None


def parse_range(text: str) -> tuple[float, float]:
    """``low,high`` (or one value for no uncertainty)."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected low,high") from None
    if len(values) == 1:
        values *= 2
    if len(values) != 2 or not all(math.isfinite(v) for v in values) or values[0] > values[1]:
        raise argparse.ArgumentTypeError(f"{text!r}: expected finite low,high with low <= high")
    return values[0], values[1]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stage-montecarlo", description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="nano_stage", help="preset (default nano_stage)")
    parser.add_argument("--strategy", default="reset_pid", choices=("reset_pid", "damped_reset"))
    parser.add_argument("--alphas", type=parse_values, default=parse_values("0:1:11"),
                        help="alphas, a,b,c or low:high:count (default 0:1:11)")
    parser.add_argument("--eta2", type=parse_values, default=None,
                        help="eta2 values in N (default: the preset's)")
    parser.add_argument("--level", type=parse_range, default=(0.9, 1.2),
                        help="static friction level factor low,high (default 0.9,1.2)")
    parser.add_argument("--drop", type=parse_range, help="Stribeck drop factor low,high (default: none)")
    parser.add_argument("--asymmetry", type=parse_range, help="asymmetry low,high in (-1, 1) (default: none)")
    parser.add_argument("--ripple-phase", type=parse_range, help="ripple phase low,high in rad (default: none)")
    parser.add_argument("--asperity", type=parse_range, help="asperity stiffness factor low,high (default: none)")
    parser.add_argument("--start-spread", type=finite_float(0.0, 1.0e-3, unit="m"), default=1.0e-6,
                        help="starts within this many m (default 1e-6)")
    parser.add_argument("--step", type=finite_float(0.0, 1.0e-3, strict_low=True, unit="m"), default=1.0e-6,
                        help="move length in m (default 1e-6)")
    parser.add_argument("--window", type=finite_float(0.0, 3600.0, strict_low=True, unit="s"), default=10.0,
                        help="stage seconds per move (default 10)")
    parser.add_argument("--samples", type=int, default=64, help="friction/start samples (default 64)")
    parser.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    parser.add_argument("--chunk", type=int, default=8, help="samples per chunk (default 8)")
    parser.add_argument("--workers", type=int, default=2, help="threads in process (default 2)")
    parser.add_argument("--scheduler", metavar="ADDRESS", help="run the chunks on this Dask scheduler")
    parser.add_argument("--local-cluster", type=int, metavar="N",
                        help="run the chunks on a new Dask LocalCluster of N worker processes")
    parser.add_argument("--csv", metavar="FILE", help="write the table (one row per grid point)")
    parser.add_argument("--raw-csv", metavar="FILE", help="write every sample's draws and settling times")
    parser.add_argument("--plot", metavar="FILE", help="write the chart as PNG")
    parser.add_argument("--json", action="store_true", help="print a JSON object instead of the table")
    return parser


def _spec(args, parser):
    from stage_control.simulation import build_scenario
    from stage_control.tuning.montecarlo import ChartSpec
    from stage_sim.presets import PRESETS
    if args.preset not in PRESETS:
        parser.error(f"--preset={args.preset!r}: allowed values are {', '.join(PRESETS)}")
    for name, low, high in (("--samples", 1, 1_000_000), ("--chunk", 1, 100_000), ("--workers", 1, 256)):
        value = getattr(args, name[2:])
        if not low <= value <= high:
            parser.error(f"{name}={value}: must be in [{low}, {high}]")
    if args.scheduler and args.local_cluster:
        parser.error("--scheduler and --local-cluster exclude each other")
    if args.local_cluster is not None and not 1 <= args.local_cluster <= 64:
        parser.error(f"--local-cluster={args.local_cluster}: must be in [1, 64]")
    eta2 = args.eta2 or (build_scenario(args.preset, args.strategy).controller.eta2,)
    ranges = {name: getattr(args, attribute) for name, attribute in
              (("level", "level"), ("drop", "drop"), ("asymmetry", "asymmetry"),
               ("ripple_phase", "ripple_phase"), ("asperity", "asperity"))
              if getattr(args, attribute) is not None}
    try:
        spec = ChartSpec(args.preset, args.strategy, tuple(args.alphas), tuple(eta2), ranges, args.start_spread,
                         args.step, args.window, args.samples, args.seed)
        for alpha, value in spec.grid:       # every grid point must be a valid controller
            build_scenario(args.preset, args.strategy, alpha=alpha, eta2=value)
        spec.draw(0)
        for name, (low, high) in ranges.items():
            from stage_control.tuning.uncertainty import varied_friction
            varied_friction(PRESETS[args.preset], **{name: low})
            varied_friction(PRESETS[args.preset], **{name: high})
    except ValueError as error:
        parser.error(str(error))
    return spec


def _client(args):
    """A Dask client for --scheduler / --local-cluster (with what to close afterwards), or None."""
    if not (args.scheduler or args.local_cluster):
        return None, []
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        print("stage-montecarlo: --scheduler/--local-cluster need dask and distributed "
              "(pinned in requirements.txt)", file=sys.stderr)
        raise SystemExit(2)
    if args.scheduler:
        client = Client(args.scheduler)
        return client, [client]
    cluster = LocalCluster(n_workers=args.local_cluster, threads_per_worker=1, processes=True,
                           dashboard_address=None)
    client = Client(cluster)
    return client, [client, cluster]


def _text(value: float) -> str:
    return f"{value:8.3f}" if math.isfinite(value) else f"{'-':>8}"


def write_plot(path: str, spec, rows: list[dict], times: np.ndarray) -> None:
    """Quantiles and fraction settled against alpha (one line per eta2), and the spread per alpha."""
    from stage_control.bags.plotting import _pyplot
    plt = _pyplot()
    figure, (top, middle, bottom) = plt.subplots(3, 1, sharex=True, figsize=(8, 8.5))
    ceiling = spec.window
    for number, eta2 in enumerate(spec.eta2s):
        mine = [r for r in rows if r["eta2_n"] == eta2]
        alphas = [r["alpha"] for r in mine]
        color = f"C{number % 10}"
        for key, style in (("p50_s", ":"), ("p90_s", "--"), ("p95_s", "-")):
            values = [min(r[key], ceiling) for r in mine]
            top.plot(alphas, values, style, color=color, marker="o", markersize=3,
                     label=f"{key[:-2]} eta2={eta2:g} N")
        bottom.plot(alphas, [r["fraction_settled"] for r in mine], color=color, marker="o",
                    label=f"eta2={eta2:g} N")
    top.axhline(ceiling, color="black", linewidth=0.6)
    top.text(spec.alphas[0], ceiling, " not settled in the window", va="bottom", fontsize=7)
    top.set_ylabel("settling time [s]")
    top.legend(fontsize=6, ncol=3)
    first = [lane for lane, (_, e) in enumerate(spec.grid) if e == spec.eta2s[0]]
    data = [np.where(np.isnan(times[:, lane]), ceiling, times[:, lane]) for lane in first]
    width = 0.6 * (spec.alphas[1] - spec.alphas[0]) if len(spec.alphas) > 1 else 0.1
    middle.boxplot(data, positions=list(spec.alphas), widths=width, whis=(5, 95), showfliers=True,
                   manage_ticks=False)
    span = max(spec.alphas) - min(spec.alphas) or 1.0
    middle.set_xlim(min(spec.alphas) - 0.05 * span - width, max(spec.alphas) + 0.05 * span + width)
    middle.set_ylabel(f"settling [s], eta2={spec.eta2s[0]:g} N")
    bottom.set_ylabel("fraction settled")
    bottom.set_xlabel("alpha")
    bottom.legend(fontsize=7)
    ranges = ", ".join(f"{k} {lo:g}-{hi:g}" for k, (lo, hi) in spec.ranges.items())
    top.set_title(f"{spec.preset}, {spec.samples} samples: {ranges}", fontsize=9)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.plot and plotting_refused("stage-montecarlo"):
        return 2
    spec = _spec(args, parser)
    from stage_control.tuning.montecarlo import FACTORS, best, chart, summarise

    def progress(done: int, total: int) -> None:
        filled = int(30 * done / total)
        print(f"\rchunks [{'#' * filled}{'.' * (30 - filled)}] {done}/{total}", end="", file=sys.stderr,
              flush=True)
        if done == total:
            print(file=sys.stderr)

    client, to_close = _client(args)
    try:
        times = chart(spec, args.chunk, args.workers, client, progress)
    finally:
        for thing in to_close:
            thing.close()
    rows = summarise(spec, times)
    chosen = best(rows)
    if args.csv:
        with open(args.csv, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    if args.raw_csv:
        names = [n for n in FACTORS if n in spec.ranges]
        with open(args.raw_csv, "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["sample", *names, "start_m", *[f"settling_s_alpha{a:g}_eta2{e:g}" for a, e in spec.grid]])
            for index in range(spec.samples):
                factors, start = spec.draw(index)
                writer.writerow([index, *[f"{factors[n]:.9g}" for n in names], f"{start:.9g}",
                                 *["" if math.isnan(t) else f"{t:.6g}" for t in times[index]]])
    if args.plot:
        write_plot(args.plot, spec, rows, times)
    if args.json:
        print(json.dumps(json_safe({"preset": spec.preset, "strategy": spec.strategy, "samples": spec.samples,
                                    "seed": spec.seed, "ranges": spec.ranges, "window_s": spec.window,
                                    "rows": rows, "best_p95": chosen}), allow_nan=False))
        return 0
    ranges = ", ".join(f"{k} {lo:g}..{hi:g}" for k, (lo, hi) in spec.ranges.items()) or "none"
    print(f"stage-montecarlo: {spec.preset}, {spec.strategy}, {spec.samples} samples (seed {spec.seed}), "
          f"uncertainty: {ranges}; starts within {spec.start_spread * 1e6:g} um; {spec.window:g} s per move")
    print(f"{'alpha':>6} {'eta2 [N]':>9} {'settled':>8} {'p50 [s]':>8} {'p90 [s]':>8} {'p95 [s]':>8}")
    for r in rows:
        print(f"{r['alpha']:6.3g} {r['eta2_n']:9.3g} {r['fraction_settled']:8.2f} {_text(r['p50_s'])} "
              f"{_text(r['p90_s'])} {_text(r['p95_s'])}")
    if math.isfinite(chosen["p95_s"]):
        print(f"best 95th percentile: alpha={chosen['alpha']:g}, eta2={chosen['eta2_n']:g} N: "
              f"{chosen['p95_s']:.3f} s ({chosen['fraction_settled']:.0%} settled)")
    else:
        print("no grid point settles 95 % of the moves within the window")
    for label, path in (("csv", args.csv), ("raw csv", args.raw_csv), ("plot", args.plot)):
        if path:
            print(f"{label}: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
