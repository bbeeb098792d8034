"""Cold compile of the numba kernels, and what the inlining policy of ``stage_sim.compiled`` saves.

Each variant runs ``scripts/compile_kernels.py`` (what ``scripts/bootstrap.sh``
runs after an install) in a fresh process with an empty ``NUMBA_CACHE_DIR``,
one after the other:

* ``shipped``: the pieces as shipped (only the per-substep contact solves are
  inlined by numba; LLVM inlines the rest after linking), the script's two compiles side by
  side on two processes, as the bootstrap runs it;
* ``one_process``: the same compiles one after the other in one process (as the script ran
  them before it split them): the wall time the split saves;
* ``all_inlined``: every kernel piece inlined by numba, the policy before this
  benchmark existed (skip it with ``--shipped-only``; it takes minutes).

Then the lane loop's run time of both (four preset/strategy pairs, best of 5
``simulate`` calls each, process CPU time), the variants alternating for
``--rounds`` rounds so that both see the same load: a cheaper compile must not be
bought with a slower kernel.  The load average is printed with every figure.

Last line: ``shipped_s=<float> one_process_s=<float> split_ratio=<float> all_inlined_s=<float>
compile_ratio=<float> run_ratio=<float> loadavg=<1 min before>/<1 min after>`` (split_ratio:
one_process / shipped; the other ratios: all_inlined / shipped; ``nan`` for a variant that was
skipped).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: run in the child before anything imports the kernel: every piece inlined by numba
ALL_INLINED = ("import stage_sim.compiled as c; c.kernel_piece = c.inlined_piece; ")

#: run after the variant's prefix: the script as the bootstrap runs it, or its two compiles in one process
AS_SHIPPED = "import sys; sys.argv = ['compile_kernels.py']; runpy.run_path({path!r}, run_name='__main__')"
ONE_PROCESS = ("script = runpy.run_path({path!r}); script['compile_per_sample_classes'](); "
               "script['compile_lane_loop']()")

#: the lane loop on four presets/strategies, best of 5, CPU s each
RUN_TIMES = """
import time
from stage_control.simulation import build_scenario, simulate
cases = [("nano_stage_fig38", "reset_pid", 40.0), ("flexible_benchmark", "pid", 4.0),
         ("nano_stage_presliding", "switched", 10.0), ("nano_stage", "damped_reset", 10.0)]
total = 0.0
for name, strategy, duration in cases:
    scenario = build_scenario(name, strategy, duration=duration)
    simulate(scenario)
    best = float("inf")
    for _ in range(5):
        begin = time.process_time()
        simulate(scenario)
        best = min(best, time.process_time() - begin)
    total += best
print(total)
"""


def compile_variant(prefix: str, cache: str, how: str = AS_SHIPPED) -> float:
    """Cold compile wall s of one variant, in a fresh process with the empty cache ``cache``."""
    env = dict(os.environ, NUMBA_CACHE_DIR=cache, PYTHONPATH=str(ROOT))
    script = prefix + "import runpy; " + how.format(path=str(ROOT / "scripts" / "compile_kernels.py"))
    begin = time.perf_counter()
    subprocess.run([sys.executable, "-c", script], env=env, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - begin


def run_time(prefix: str, cache: str) -> float:
    """The lane loop's run CPU s of one compiled variant (loaded from ``cache``), fresh process."""
    env = dict(os.environ, NUMBA_CACHE_DIR=cache, PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", prefix + RUN_TIMES], env=env, check=True,
                         capture_output=True, text=True).stdout
    return float(out.split()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shipped-only", action="store_true", help="skip the all-inlined variant")
    parser.add_argument("--rounds", type=int, default=3,
                        help="run-time rounds, the variants alternating (best of each is kept)")
    args = parser.parse_args()
    before = os.getloadavg()[0]
    variants = [("shipped", "")] + ([] if args.shipped_only else [("all_inlined", ALL_INLINED)])
    compiled, ran = {}, {}
    with tempfile.TemporaryDirectory(prefix="numba_cold_") as scratch:
        for name, prefix in variants:
            compiled[name] = compile_variant(prefix, os.path.join(scratch, name))
            print(f"{name}: cold compile {compiled[name]:.1f} s (load {os.getloadavg()[0]:.2f})",
                  flush=True)
        compiled["one_process"] = compile_variant("", os.path.join(scratch, "one_process"), ONE_PROCESS)
        print(f"one_process: cold compile {compiled['one_process']:.1f} s (load {os.getloadavg()[0]:.2f})",
              flush=True)
        for _ in range(args.rounds):     # alternating, so that both see the same load
            for name, prefix in variants:
                ran[name] = min(ran.get(name, float("inf")), run_time(prefix, os.path.join(scratch, name)))
        for name, _ in variants:
            print(f"{name}: lane loop {ran[name] * 1e3:.1f} ms CPU, best of {args.rounds} rounds", flush=True)
    after = os.getloadavg()[0]
    inlined_s, inlined_run = compiled.get("all_inlined", float("nan")), ran.get("all_inlined", float("nan"))
    print(f"shipped_s={compiled['shipped']:.1f} one_process_s={compiled['one_process']:.1f} "
          f"split_ratio={compiled['one_process'] / compiled['shipped']:.2f} all_inlined_s={inlined_s:.1f} "
          f"compile_ratio={inlined_s / compiled['shipped']:.2f} run_ratio={inlined_run / ran['shipped']:.2f} "
          f"loadavg={before:.2f}/{after:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
