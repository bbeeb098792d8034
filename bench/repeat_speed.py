"""``stage-repeat`` throughput on the rough nano stage: the issue-25 target and the cost of the roughness.

Runs, in this process and one after the other, what ``stage-repeat --controllers
pid,0,0.3,0.8,1 --runs 15`` runs (5 controllers x 15 seeded starts x 120 s of
stage time, kernel lanes on two threads):

* on ``nano_stage_fig38`` as shipped (a rough contact, App. D);
* on the same preset with the roughness switched off (``roughness_amplitude = 0``,
  constant friction bounds), which is the cost floor of the kernel.

The ratio rough / smooth is the price of the position-dependent profile; it
was about 11 before the profile's coefficients were precomputed into the
plant data (issue 25).  The target of issue 25 is the rough run under 30 s.
``--preset`` runs another preset the same way.  The load average is printed
before and after, since the figures vary with it (the machine is shared).

Last line: ``rough_s=<float> smooth_s=<float> ratio=<float> loadavg=<1 min before>/<1 min after>``
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stage_control.cli import repeat  # noqa: E402
from stage_sim import presets  # noqa: E402


def timed_repeat(name: str, runs: int, duration: float) -> tuple[float, dict]:
    controllers = repeat.parse_controllers("pid,0,0.3,0.8,1")
    starts = repeat.draw_starts(0, runs)
    begin = time.perf_counter()
    outcome = repeat.repeat(name, controllers, starts, 1.0e-6, duration, 0.05)
    return time.perf_counter() - begin, outcome


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="nano_stage_fig38")
    parser.add_argument("--runs", type=int, default=15)
    parser.add_argument("--duration", type=float, default=120.0)
    args = parser.parse_args()
    base = presets.get_preset(args.preset)
    smooth_name = f"{args.preset}_smooth_bench"
    laws = tuple(None if law is None else dataclasses.replace(law, roughness_amplitude=0.0, ripple_amplitude=0.0)
                 for law in base.plant.friction)
    presets.PRESETS[smooth_name] = dataclasses.replace(
        base, name=smooth_name, plant=dataclasses.replace(base.plant, friction=laws))
    timed_repeat(args.preset, 1, 0.01)          # load the compiled kernel before timing
    before = os.getloadavg()[0]
    rough_s, rough = timed_repeat(args.preset, args.runs, args.duration)
    smooth_s, _ = timed_repeat(smooth_name, args.runs, args.duration)
    after = os.getloadavg()[0]
    print("\n".join(repeat.table_rows(rough)))
    print(f"rough_s={rough_s:.2f} smooth_s={smooth_s:.2f} ratio={rough_s / smooth_s:.2f} "
          f"loadavg={before:.2f}/{after:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
