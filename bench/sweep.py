"""Benchmark of the compiled closed-loop kernel: the Fig. 4.5 + 4.6 sweeps, a C reference, a nano_stage sweep.

Measures, in one run on this machine:

* ``single_steps_per_s``: controller samples per second of one in-process run
  (:func:`stage_control.simulation.simulate`, a 2 s PID run of ``flexible_benchmark``);
* ``sweep_s``: wall time of both bifurcation sweeps of Sec. 4.4 as one batch:
  PD and PID, 100 gains each spread over the linear stability range
  (4.12-4.13), 4 initial conditions, 20 s each, on ``--workers`` threads;
* ``lane_steps_per_s``: lane-samples per second of that sweep (one lane-sample is
  one controller sample of one lane, with its plant substeps), and ``ratio`` to
  the single-run rate;
* ``c_lane_steps_per_s``: a plain C loop of the same arithmetic (2-mass plant,
  rigid Coulomb contact on the load, quantised load encoder, PD/PID lanes,
  final-window extremes), compiled here with ``cc``/``gcc`` into a temporary
  directory and run on one thread over the sweep's PID lanes for 2 s; ``nan``
  without a compiler.  ``ratio_to_c`` is the kernel's rate on the same lanes
  on one thread divided by the C rate; the C loop's final states are checked
  against the kernel's;
* lanes on one thread, two threads (the kernel releases the GIL), two
  processes and numba's ``prange``, side by side (``parallel_*`` lines);
* ``nano_s``: a ``nano_stage`` reset-PID sweep of 200 lanes x 20 s (micro-slip
  contact, Stribeck), which the earlier numpy batch could not run;
* ``td1_sweep_s``: the Td1 sweep of damped reset (``stage-sweep --damped-reset-td1``,
  :mod:`stage_control.design.reset_sweep`) of ``test_damped_reset_sweep.py``
  (18 runs of 20 s, every sample recorded for the settling metrics), and
  ``td1_ratio``: the same runs one :func:`simulate` at a time over the sweep's
  time; their settling times are checked to be equal.

The last line is ``sweep_s= lane_steps_per_s= single_steps_per_s= ratio= c_lane_steps_per_s= ratio_to_c=
td1_sweep_s= td1_ratio=``.
Usage: ``python bench/sweep.py [--workers N] [--gains N] [--duration S]``.
"""
from __future__ import annotations

import argparse
import math
import multiprocessing
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from numba import njit, prange

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stage_control.closed_loop import run_lane, run_lanes  # noqa: E402
from stage_control.design.batch import BatchSetup, Lanes, sample_count  # noqa: E402
from stage_control.design.reset_sweep import NO_RESET_ETA1, ResetSweepSpec, sweep_reset_alpha  # noqa: E402
from stage_control.design.stability import preset_gain_range  # noqa: E402
from stage_control.design.sweep import SweepSpec, run_sweeps  # noqa: E402
from stage_control.simulation import build_scenario, simulate  # noqa: E402
from stage_sim.kernel import PlantArrays  # noqa: E402
from stage_sim.presets import get_preset  # noqa: E402

PRESET = "flexible_benchmark"

C_SOURCE = r"""
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

/* One lane per line of the input: kp ki kd x1 x2 is_pd; the header holds the plant and timing. */
int main(int argc, char **argv) {
    FILE *in = fopen(argv[1], "r");
    long samples, substeps, lanes, window_start, second_half;
    double ts, h, fv[4], fq[4], fu[2], g, c0, c1, lower, upper, res, off, target;
    if (fscanf(in, "%ld %ld %ld %ld %ld %lf %lf", &samples, &substeps, &lanes, &window_start,
               &second_half, &ts, &h) != 7) return 2;
    for (int i = 0; i < 4; i++) if (fscanf(in, "%lf", &fv[i]) != 1) return 2;
    for (int i = 0; i < 4; i++) if (fscanf(in, "%lf", &fq[i]) != 1) return 2;
    if (fscanf(in, "%lf %lf %lf %lf %lf %lf %lf %lf %lf %lf", &fu[0], &fu[1], &g, &c0, &c1, &lower,
               &upper, &res, &off, &target) != 10) return 2;
    double *gains = malloc(sizeof(double) * 6 * lanes);
    for (long l = 0; l < 6 * lanes; l++) if (fscanf(in, "%lf", &gains[l]) != 1) return 2;
    double *out = malloc(sizeof(double) * 15 * lanes);
    struct timespec start, stop;
    clock_gettime(CLOCK_MONOTONIC, &start);
    for (long l = 0; l < lanes; l++) {
        double kp = gains[6 * l], ki = gains[6 * l + 1], kd = gains[6 * l + 2];
        double x0 = gains[6 * l + 3], x1 = gains[6 * l + 4];
        int is_pd = gains[6 * l + 5] != 0.0;
        double xi_scale = (!is_pd && ki > 0.0) ? -1.0 / ki : 0.0;
        double v0 = 0.0, v1 = 0.0, integral = 0.0, previous = 0.0;
        int have_previous = 0;
        double hmax[2][5], hmin[2][5];
        for (int a = 0; a < 2; a++) for (int b = 0; b < 5; b++) { hmax[a][b] = -INFINITY; hmin[a][b] = INFINITY; }
        for (long k = 0; k < samples; k++) {
            if (k >= window_start) {
                int half = k >= second_half;
                double s[5] = {x0, x1, v0, v1, xi_scale * integral};
                for (int b = 0; b < 5; b++) {
                    if (s[b] > hmax[half][b]) hmax[half][b] = s[b];
                    if (s[b] < hmin[half][b]) hmin[half][b] = s[b];
                }
            }
            if (k == samples - 1) break;
            double y = rint((x1 + off + 0.0) / res) * res;
            double e = y - target;
            double velocity = have_previous ? (y - previous) / (1 * ts) : 0.0;
            previous = y; have_previous = 1;
            double u = -kp * e + integral + (-kd * velocity - 0.0);
            if (!is_pd) integral = integral + ts * (-ki * e);
            for (long s = 0; s < substeps; s++) {
                double n0 = fv[0] * v0 + fv[1] * v1 + fq[0] * x0 + fq[1] * x1 + fu[0] * u;
                double n1 = fv[2] * v0 + fv[3] * v1 + fq[2] * x0 + fq[3] * x1 + fu[1] * u;
                double demand = n1 / g, friction;
                int stuck = 0;
                if (demand > upper) friction = upper;
                else if (demand < -lower) friction = -lower;
                else { friction = demand; stuck = 1; }
                n0 -= c0 * friction; n1 -= c1 * friction;
                if (stuck) n1 = 0.0;
                x0 = x0 + 0.5 * h * (v0 + n0); x1 = x1 + 0.5 * h * (v1 + n1);
                v0 = n0; v1 = n1;
            }
        }
        out[15 * l] = x0; out[15 * l + 1] = x1; out[15 * l + 2] = v0; out[15 * l + 3] = v1;
        out[15 * l + 4] = integral;
        for (int b = 0; b < 5; b++) { out[15 * l + 5 + b] = hmax[1][b]; out[15 * l + 10 + b] = hmin[1][b]; }
    }
    clock_gettime(CLOCK_MONOTONIC, &stop);
    printf("%.9f\n", (stop.tv_sec - start.tv_sec) + 1e-9 * (stop.tv_nsec - start.tv_nsec));
    for (long l = 0; l < lanes; l++) {
        for (int b = 0; b < 15; b++) printf("%.17g ", out[15 * l + b]);
        printf("\n");
    }
    return 0;
}
"""


def gains_over_linear_range(strategy: str, count: int) -> tuple[float, ...]:
    """``count`` gains at the middles of equal slices of the linear stability range (4.12-4.13)."""
    stability = preset_gain_range(get_preset(PRESET), strategy)
    low, high = stability.kc_min, stability.kc_max
    return tuple(low + (high - low) * (index + 0.5) / count for index in range(count))


def single_run_rate(duration: float = 2.0) -> float:
    """Controller samples per second of one in-process run."""
    scenario = build_scenario(PRESET, "pid", kc=2500.0, duration=duration)
    simulate(build_scenario(PRESET, "pid", kc=2500.0, duration=0.01))   # load (or compile) the kernel first
    started = time.perf_counter()
    simulate(scenario)
    return scenario.samples / (time.perf_counter() - started)


def reference_lanes(count: int, duration: float):
    """PID lanes of the Fig. 4.6 sweep from the step, and the batch setup."""
    preset = get_preset(PRESET)
    configs = [build_scenario(PRESET, "pid", kc=kc).controller for kc in gains_over_linear_range("pid", count)]
    lanes = Lanes.from_configs(configs, preset.sample_time, np.full((2, count), preset.start))
    return BatchSetup.from_preset(preset), lanes, sample_count(duration, preset.sample_time)


def kernel_arguments(setup: BatchSetup, lanes: Lanes, samples: int):
    """Everything :func:`run_lanes` needs for these lanes, final window the last quarter."""
    window = samples // 4
    return (setup.loop_setup(samples), lanes.gains, lanes.flags, lanes.positions.T, lanes.velocities.T,
            lanes.integral, samples - window, samples - window // 2)


def run_c_reference(setup: BatchSetup, lanes: Lanes, samples: int):
    """(lane-samples per second, final states (L, 15)) of the C loop, or (nan, None) without a compiler."""
    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        return math.nan, None
    preset = setup.preset
    arrays = PlantArrays.from_plant(preset.plant, preset.sample_time / preset.substeps)
    law = preset.plant.friction[1]
    window = samples // 4
    with tempfile.TemporaryDirectory() as folder:
        source, binary, data = (Path(folder) / name for name in ("lanes.c", "lanes", "lanes.txt"))
        source.write_text(C_SOURCE)
        subprocess.run([compiler, "-O2", "-o", str(binary), str(source), "-lm"], check=True)
        counts = [samples, preset.substeps, lanes.count, samples - window, samples - window // 2]
        header = [preset.sample_time, arrays.step, *arrays.free_from_velocity.ravel(),
                  *arrays.free_from_position.ravel(), *arrays.free_from_force, arrays.delassus[0, 0],
                  *arrays.impulse_columns[0], law.static_neg, law.static_pos, preset.load_encoder.resolution,
                  preset.load_encoder.offset, setup.target]
        rows = [[g[0], lanes.ki[i], g[2], lanes.positions[0, i], lanes.positions[1, i],
                 float(lanes.ki[i] == 0.0)] for i, g in enumerate(lanes.gains)]
        data.write_text(" ".join(str(int(v)) for v in counts) + " "
                        + " ".join(repr(float(v)) for v in header) + "\n"
                        + "\n".join(" ".join(repr(float(v)) for v in row) for row in rows) + "\n")
        completed = subprocess.run([str(binary), str(data)], check=True, capture_output=True, text=True)
    lines = completed.stdout.split("\n")
    elapsed = float(lines[0])
    finals = np.array([[float(v) for v in line.split()] for line in lines[1:] if line.strip()])
    return lanes.count * (samples - 1) / elapsed, finals


@njit(parallel=True, cache=True)
def _prange_lanes(count, plant, substeps, sample_time, reference_position, reference_velocity, encoders,
                  load_noise, motor_noise, gains, flags, initial_positions, initial_velocities,
                  initial_integral, window_start, second_half_start, record_every, final_state, half_max,
                  half_min, trace_positions, trace_velocities, trace_friction, trace_signals, trace_modes,
                  trace_events, trace_event_values, event_counts, fault_sample):
    for lane in prange(count):
        run_lane(lane, plant, substeps, sample_time, reference_position, reference_velocity, encoders,
                 load_noise, motor_noise, gains, flags, initial_positions, initial_velocities,
                 initial_integral, window_start, second_half_start, record_every, final_state, half_max,
                 half_min, trace_positions, trace_velocities, trace_friction, trace_signals, trace_modes,
                 trace_events, trace_event_values, event_counts, fault_sample)


def prange_rate(arguments, threads: int) -> float:
    """Lane-samples per second of the lanes under numba's ``prange`` on ``threads`` threads."""
    import numba
    setup, gains, flags, positions, velocities, integral, window_start, second_half_start = arguments
    lanes, samples, dof = gains.shape[0], setup.samples, setup.dof
    states = 2 * dof + 1
    outputs = (np.zeros((lanes, states)), np.full((lanes, 2, states), -np.inf), np.full((lanes, 2, states), np.inf),
               np.zeros((lanes, 0, dof)), np.zeros((lanes, 0, dof)), np.zeros((lanes, 0, 1)),
               np.zeros((lanes, 0, 6)), np.zeros((lanes, 0), dtype=np.int8), np.zeros((lanes, 0), dtype=np.int8),
               np.zeros((lanes, 0, 4)), np.zeros((lanes, 2), dtype=np.int64), np.full(lanes, -1, dtype=np.int64))
    inputs = (setup.plant.vector(), setup.substeps, setup.sample_time, setup.reference_position,
              setup.reference_velocity, (setup.load_resolution, setup.load_offset, setup.motor_resolution,
                                         setup.motor_offset),
              np.zeros((1, 0)), np.zeros((1, 0)), gains, flags, np.ascontiguousarray(positions),
              np.ascontiguousarray(velocities), integral, window_start, second_half_start, 0)
    numba.set_num_threads(threads)
    _prange_lanes(1, *inputs, *outputs)   # compile (or load) outside the timing
    started = time.perf_counter()
    _prange_lanes(lanes, *inputs, *outputs)
    return lanes * (samples - 1) / (time.perf_counter() - started)


def _process_chunk(task):
    setup, gains, flags, positions, velocities, integral, window_start, second_half_start = task
    return run_lanes(setup, gains, flags, positions, velocities, integral, window_start, second_half_start)


def process_rate(arguments, processes: int) -> float:
    """Lane-samples per second over ``processes`` worker processes (start-up included)."""
    setup, gains, flags, positions, velocities, integral, window_start, second_half_start = arguments
    chunks = np.array_split(np.arange(gains.shape[0]), processes)
    tasks = [(setup, gains[c], flags[c], positions[c], velocities[c], integral[c], window_start,
              second_half_start) for c in chunks]
    started = time.perf_counter()
    with multiprocessing.get_context("spawn").Pool(processes) as pool:
        pool.map(_process_chunk, tasks)
    return gains.shape[0] * (setup.samples - 1) / (time.perf_counter() - started)


def thread_rate(arguments, workers: int) -> float:
    started = time.perf_counter()
    run_lanes(*arguments, workers=workers)
    setup, gains = arguments[0], arguments[1]
    return gains.shape[0] * (setup.samples - 1) / (time.perf_counter() - started)


def nano_sweep_seconds(lanes: int = 200, duration: float = 20.0, workers: int = 2) -> float:
    """Wall time of a nano_stage reset-PID sweep: ``lanes / 4`` gains x 4 starts, ``duration`` s each."""
    gains = tuple(np.linspace(9.0e6, 2.0e7, lanes // 4))
    spec = SweepSpec("nano_stage", "reset_pid", gains, duration=duration)
    started = time.perf_counter()
    result = run_sweeps([spec], workers=workers)[0]
    elapsed = time.perf_counter() - started
    counts = {c: sum(p.classification == c for p in result.points)
              for c in ("equilibrium", "limit_cycle", "undetermined", "diverged")}
    print(f"nano_stage reset_pid: {len(result.points)} lanes x {duration:g} s, {counts}")
    return elapsed


def td1_sweep_timing(workers: int) -> tuple[float, float]:
    """Wall s of a small Td1 sweep as lanes, and of the same runs one ``simulate()`` at a time."""
    spec = ResetSweepSpec(PRESET, (0.005, 0.02), (0.0, 0.2, 0.3, 0.8, 1.0))
    started = time.perf_counter()
    result = sweep_reset_alpha(spec, workers=workers)
    batch_s = time.perf_counter() - started
    started = time.perf_counter()
    for curve in (result.plain,) + result.damped:
        extra = {"td_motor": curve.td1} if curve.strategy == "damped_reset" else {}
        runs = [(p.alpha, {}, p.metrics[0]) for p in curve.points]
        runs.append((spec.alphas[0], {"eta1": NO_RESET_ETA1}, curve.without_reset.metrics[0]))
        for alpha, resets_off, expected in runs:
            metrics = simulate(build_scenario(PRESET, curve.strategy, target=spec.target, alpha=alpha,
                                              **extra, **resets_off)).metrics()
            if metrics.settling_time_s != expected.settling_time_s:
                raise SystemExit(f"Td1 sweep: {curve.strategy} Td1={curve.td1} alpha={alpha}: lane "
                                 f"{expected.settling_time_s} s, simulate() {metrics.settling_time_s} s")
    return batch_s, time.perf_counter() - started


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--gains", type=int, default=100)
    parser.add_argument("--duration", type=float, default=20.0)
    args = parser.parse_args()
    started = time.perf_counter()
    single = single_run_rate()
    print(f"kernel loaded (or compiled) and a 2 s single run done in {time.perf_counter() - started:.2f} s")

    setup, lanes, samples = reference_lanes(args.gains, 2.0)
    arguments = kernel_arguments(setup, lanes, samples)
    c_rate, c_finals = run_c_reference(setup, lanes, samples)
    kernel_one_thread = thread_rate(arguments, 1)
    if c_finals is not None:
        ours = run_lanes(*arguments)
        difference = np.max(np.abs(c_finals[:, :4] - ours.final_state[:, :4]))
        print(f"C reference: {lanes.count} PID lanes x 2 s, final states differ from the kernel's by "
              f"at most {difference:.3g} (m, m/s)")
    print(f"parallel_one_thread_lane_steps_per_s={kernel_one_thread:.6g}")
    print(f"parallel_two_threads_lane_steps_per_s={thread_rate(arguments, 2):.6g}")
    print(f"parallel_two_processes_lane_steps_per_s={process_rate(arguments, 2):.6g}")
    print(f"parallel_prange_two_threads_lane_steps_per_s={prange_rate(arguments, 2):.6g}")

    specs = [SweepSpec(PRESET, strategy, gains_over_linear_range(strategy, args.gains), duration=args.duration)
             for strategy in ("pd", "pid")]
    started = time.perf_counter()
    results = run_sweeps(specs, workers=args.workers)
    sweep_s = time.perf_counter() - started
    swept = sum(len(r.points) for r in results)
    lane_rate = swept * (sample_count(args.duration, get_preset(PRESET).sample_time) - 1) / sweep_s
    for result, thesis in zip(results, (6700.0, 2730.0)):
        counts = {c: sum(p.classification == c for p in result.points)
                  for c in ("equilibrium", "limit_cycle", "undetermined", "diverged")}
        print(f"{result.strategy}: gains {result.kc_values[0]:.1f}..{result.kc_values[-1]:.1f} N/m, "
              f"limit-cycle onset Kc = {result.limit_cycle_onset_kc} N/m (thesis fold {thesis:g}), {counts}")
    print(f"{swept} lanes x {args.duration:g} s on {args.workers} thread(s), {os.cpu_count()} cores")
    print(f"nano_s={nano_sweep_seconds(workers=args.workers):.3f}")
    td1_batch_s, td1_single_s = td1_sweep_timing(args.workers)
    print(f"Td1 sweep (18 runs x 20 s): lanes {td1_batch_s:.2f} s, one simulate() at a time "
          f"{td1_single_s:.2f} s, same settling times")
    print(f"sweep_s={sweep_s:.3f} lane_steps_per_s={lane_rate:.6g} single_steps_per_s={single:.6g} "
          f"ratio={lane_rate / single:.6g} c_lane_steps_per_s={c_rate:.6g} "
          f"ratio_to_c={kernel_one_thread / c_rate:.6g} td1_sweep_s={td1_batch_s:.3f} "
          f"td1_ratio={td1_single_s / td1_batch_s:.4g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
