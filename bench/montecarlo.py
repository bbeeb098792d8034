"""Benchmark of stage-montecarlo: one chart in process and on a Dask LocalCluster, side by side.

The chart: nano_stage, reset PID, alphas 0-1 (11) x eta2 1 N, static level 0.9-1.2 and asperity
stiffness 0.8-1.5 times the preset's, ``--samples`` samples of 10 s moves in chunks of 8.  Measured
in one run on this machine:

* in process on 2 threads (the kernel releases the GIL);
* on a LocalCluster of ``--workers`` worker processes (1 thread each), timed from submission to the
  last chunk; the cluster's start-up (processes, loading the compiled kernel once per worker by a
  warm-up chunk) is printed separately and not counted;
* both charts are checked to be equal.

A lane is one (sample, grid point) move; a lane-step one controller sample of a lane (with its
10 plant substeps).  The last line is ``lanes= montecarlo_s= lane_steps_per_s= ratio_to_inprocess=``
for the cluster, the ratio being its lane-step rate over the in-process one.
Usage: ``python bench/montecarlo.py [--samples 128] [--workers 2]``.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stage_control.tuning.montecarlo import ChartSpec, chart, run_chunk  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=128)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    spec = ChartSpec(ranges={"level": (0.9, 1.2), "asperity": (0.8, 1.5)}, samples=args.samples)
    lanes = spec.samples * len(spec.grid)
    lane_steps = lanes * int(round(spec.window / 1.0e-3))
    run_chunk(spec, 0, 1)                                     # load the kernel in this process
    started = time.perf_counter()
    in_process = chart(spec, chunk=8, workers=2)
    in_process_s = time.perf_counter() - started
    from distributed import Client, LocalCluster
    started = time.perf_counter()
    cluster = LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True, dashboard_address=None)
    client = Client(cluster)
    client.run(run_chunk, spec, 0, 1)                         # every worker loads the kernel
    startup_s = time.perf_counter() - started
    try:
        started = time.perf_counter()
        on_cluster = chart(spec, chunk=8, client=client)
        cluster_s = time.perf_counter() - started
    finally:
        client.close()
        cluster.close()
    same = np.array_equal(in_process, on_cluster, equal_nan=True)
    rate_in, rate_cluster = lane_steps / in_process_s, lane_steps / cluster_s
    print(f"in_process (2 threads): {in_process_s:.2f} s, {rate_in:.3g} lane-steps/s")
    print(f"local_cluster ({args.workers} processes): {cluster_s:.2f} s, {rate_cluster:.3g} lane-steps/s; "
          f"start-up {startup_s:.2f} s not counted; charts equal: {same}")
    print(f"lanes={lanes} montecarlo_s={cluster_s:.2f} lane_steps_per_s={rate_cluster:.3g} "
          f"ratio_to_inprocess={rate_cluster / rate_in:.2f}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
