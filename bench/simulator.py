"""Closed-loop simulator throughput: ``simulate`` against a naive scalar loop of the same model.

``simulate`` runs one lane of the compiled kernel (:mod:`stage_control.closed_loop`).
Both run the 2-DOF ``flexible_benchmark`` (Table 4.1, Coulomb friction on the
load) under its default PID for the same simulated time, in this process, one
after the other.  The naive loop is what one writes first: per integration
step it assembles the trapezoidal matrices ``S = M + h/2 D + h^2/4 K`` and
``R = M - h/2 D - h^2/4 K`` with generic list-of-lists products, solves
``S v+ = R v - h K q + h B u`` and ``S c = h e_load`` by Gaussian elimination,
and clips the friction force of the one contact (same physics as
``stage_sim.integrator``).  It is checked against the simulator's trajectory
so the comparison is between equal computations.

Last line: ``simulator_steps_per_s=<float> naive_steps_per_s=<float> ratio=<float>``
(integration steps per second of wall time; ratio = simulator / naive).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stage_control.simulation import build_scenario, simulate  # noqa: E402


def matmul(a, b):
    return [[sum(a[i][k] * b[k][j] for k in range(len(b))) for j in range(len(b[0]))]
            for i in range(len(a))]


def matvec(a, x):
    return [sum(a[i][k] * x[k] for k in range(len(x))) for i in range(len(a))]


def add(a, b, scale=1.0):
    return [[a[i][j] + scale * b[i][j] for j in range(len(a[0]))] for i in range(len(a))]


def solve(a, b):
    """Gaussian elimination with partial pivoting (generic n x n)."""
    n = len(b)
    m = [row[:] + [b[i]] for i, row in enumerate(a)]
    for col in range(n):
        pivot = max(range(col, n), key=lambda r: abs(m[r][col]))
        m[col], m[pivot] = m[pivot], m[col]
        for r in range(col + 1, n):
            f = m[r][col] / m[col][col]
            for c in range(col, n + 1):
                m[r][c] -= f * m[col][c]
    x = [0.0] * n
    for r in range(n - 1, -1, -1):
        x[r] = (m[r][n] - sum(m[r][c] * x[c] for c in range(r + 1, n))) / m[r][r]
    return x


def naive_run(scenario):
    """The closed loop of ``scenario`` (2-DOF, rigid Coulomb on the load, PID), scalar Python."""
    preset, config = scenario.preset, scenario.controller
    plant = preset.plant
    m1, m2 = plant.masses
    k, d = plant.stiffness, plant.damping
    g1, g2 = plant.ground_damping
    fs = plant.friction[1].static_pos
    viscous = plant.friction[1].viscous
    ts = scenario.sample_time
    h = ts / preset.substeps
    mass = [[m1, 0.0], [0.0, m2]]
    stiff = [[k, -k], [-k, k]]
    damp = [[d + g1, -d], [-d, d + g2 + viscous]]
    resolution = preset.load_encoder.resolution
    reference = scenario.reference()
    q, v = [scenario.start, scenario.start], [0.0, 0.0]
    integral, previous = 0.0, None
    steps = 0
    for sample in range(scenario.samples):
        t = sample * ts
        measured = round(q[1] / resolution) * resolution
        ref = reference.sample(t)
        error = measured - ref.position
        velocity = 0.0 if previous is None else (measured - previous) / ts
        previous = measured
        force = -config.kp * error + integral - config.kd * (velocity - ref.velocity)
        integral += ts * (-config.ki * error)
        for _ in range(preset.substeps):
            s = add(add(mass, damp, 0.5 * h), stiff, 0.25 * h * h)
            r = add(add(mass, damp, -0.5 * h), stiff, -0.25 * h * h)
            rhs = [a - h * b + h * u for a, b, u in zip(matvec(r, v), matvec(stiff, q), (force, 0.0))]
            free = solve(s, rhs)
            column = solve(s, [0.0, h])
            demand = free[1] / column[1]
            if demand > fs:
                friction, stuck = fs, False
            elif demand < -fs:
                friction, stuck = -fs, False
            else:
                friction, stuck = demand, True
            new_v = [free[0] - column[0] * friction, free[1] - column[1] * friction]
            if stuck:
                new_v[1] = 0.0
            q = [qi + 0.5 * h * (vi + ni) for qi, vi, ni in zip(q, v, new_v)]
            v = new_v
            steps += 1
    return q, steps


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=2.0, help="simulated seconds (default 2)")
    args = parser.parse_args(argv)
    scenario = build_scenario("flexible_benchmark", "pid", duration=args.duration)
    steps = (scenario.samples) * scenario.preset.substeps

    simulate(build_scenario("flexible_benchmark", "pid", duration=0.01))   # load the compiled kernel first
    start = time.perf_counter()
    trace = simulate(scenario)
    simulator_s = time.perf_counter() - start

    start = time.perf_counter()
    naive_q, naive_steps = naive_run(scenario)
    naive_s = time.perf_counter() - start

    assert naive_steps == steps
    # the same model: the final states agree with the library's stepper run over the same
    # samples (the trace stores states at the start of each sample, not after the last one)
    difference = max(abs(a - b) for a, b in zip(naive_q, _final_positions(scenario)))
    print(f"flexible_benchmark PID, {args.duration:g} s simulated, {steps} integration steps "
          f"(h = {scenario.sample_time / scenario.preset.substeps:g} s)")
    print(f"simulator: {simulator_s:.3f} s wall, naive: {naive_s:.3f} s wall, "
          f"final position difference {difference:.3e} m, "
          f"final error {trace.error[-1]:.3e} m")
    sim_rate, naive_rate = steps / simulator_s, steps / naive_s
    print(f"simulator_steps_per_s={sim_rate:.1f} naive_steps_per_s={naive_rate:.1f} "
          f"ratio={sim_rate / naive_rate:.3f}")
    return 0


def _final_positions(scenario):
    """Plant positions after the last sample's steps, from the library's own stepper."""
    from stage_control.controllers import Measurement, make_controller
    from stage_sim.encoder import Encoder
    from stage_sim.integrator import MoreauStepper
    preset = scenario.preset
    stepper = MoreauStepper(preset.plant, scenario.sample_time / preset.substeps)
    stepper.reset([scenario.start] * preset.plant.dof)
    encoder = Encoder(preset.load_encoder)
    controller = make_controller(scenario.controller, scenario.sample_time)
    reference = scenario.reference()
    for k in range(scenario.samples):
        t = k * scenario.sample_time
        out = controller.update(Measurement(t, encoder.measure(stepper.state.positions[1])),
                                reference.sample(t))
        stepper.advance(out.force, preset.substeps)
    return stepper.state.positions


if __name__ == "__main__":
    sys.exit(main())
