"""Many closed-loop runs at once: numpy vectorised over lanes (one lane = one gain set and start).

Every lane is the loop of :func:`stage_control.simulation.simulate` for a plant
with one rigid friction contact and a step reference, with the same numbers in
the same order, so a lane reproduces a single run to rounding (bit for bit
where numpy's arithmetic is that of Python floats):

* Controller sample ``k`` at ``t_k = k Ts``: both encoders quantise the plant
  state, ``y = res . round((x + offset) / res)`` (noise-free encoders only);
  the load velocity is the first difference ``(y_k - y_(k-1)) / Ts`` (window 1,
  zero at ``k = 0``); then, as in :mod:`stage_control.controllers`:

  - reset strategies: ``zeta = -ki e``, ``phi = -kp e + i``; where the state is
    in the jump set D (3.13b) the integral term jumps by (3.10e),
    ``i+ = -alpha phi + kp e``;
  - ``u = -kp e + i + (-kd v - kd_motor v_motor)`` (derivative on the
    measurement, reference velocity zero after the step; ``kd_motor`` is the
    motor damping of damped reset, 4.21);
  - flow ``i <- i + Ts (-ki e)`` (PID; reset strategies only where the state
    after the jump is in the flow set C, 3.13c; PD has no integral term).

* Plant: ``substeps`` Moreau steps of ``h = Ts / substeps`` with ``u`` held
  (:mod:`stage_sim.integrator`): trapezoidal free velocity
  ``w = S^-1 (R v - h K q + h B u)``, then the implicit Coulomb impulse
  ``F = clip(w_j / G, -lower, upper)`` with stick (``v_j = 0``) inside the band,
  the band taken at the start of the step (Stribeck drop and ripple, 3.2-3.3),
  and ``q+ = q + h (v + v+) / 2``.

The controller settings the batch does not implement (output limits, integral
clamps, derivative filter, longer velocity windows, the switched strategy,
micro-slip contacts, encoder noise) are refused with ``ValueError`` rather
than ignored.

Besides the final state, each lane records the maximum and minimum of every
state ``(x1, x2, v1, v2, xi)`` over the two halves of a final window (the
max - min plotted in Figs 4.5/4.6, and whether it persists from one half to the
next), where ``xi = -i / ki`` is the error integral of (4.9).
"""
from __future__ import annotations

import math
import multiprocessing
from dataclasses import dataclass, field, fields, replace
from typing import Callable

import numpy as np

from stage_control.controllers import ControllerConfig
from stage_control.design.stability import state_names
from stage_sim.encoder import EncoderSpec
from stage_sim.plant import PlantModel
from stage_sim.presets import Preset

BATCH_STRATEGIES = ("pd", "pid", "reset_pid", "damped_reset")
RESET_STRATEGIES = ("reset_pid", "damped_reset")
#: controller fields of the lanes (per-lane arrays)
GAIN_FIELDS = ("kp", "ki", "kd", "kd_motor", "alpha", "eta1", "eta2")
#: fewer lanes than this per process are not worth a process of their own
MIN_LANES_PER_WORKER = 32
#: controller fields the batch implements only at these values
FIXED_FIELDS = {"output_limit": math.inf, "integral_limit": math.inf,
                "derivative_filter_time": 0.0, "velocity_window": 1}


@dataclass(frozen=True)
class BatchSetup:
    """What all lanes share: plant, timing, step target (m) and encoders."""

    plant: PlantModel
    sample_time: float
    substeps: int
    target: float
    load_encoder: EncoderSpec
    motor_encoder: EncoderSpec

    def __post_init__(self) -> None:
        problems = self.problems()
        if problems:
            raise ValueError("; ".join(problems))

    def problems(self) -> list[str]:
        """Everything the batch simulator cannot run, as sentences."""
        out = []
        contacts = self.plant.contacts()
        if len(contacts) != 1:
            out.append(f"plant {self.plant.name!r} has {len(contacts)} friction contacts; "
                       "the batch simulator needs exactly one")
        elif not contacts[0][1].is_rigid:
            out.append("micro-slip contacts (asperity_stiffness) are not implemented in the batch simulator")
        if not (math.isfinite(self.sample_time) and self.sample_time > 0.0):
            out.append(f"sample_time={self.sample_time!r}: must be > 0 s")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            out.append(f"substeps={self.substeps!r}: must be an integer >= 1")
        if not math.isfinite(self.target):
            out.append(f"target={self.target!r}: must be finite")
        for name in ("load_encoder", "motor_encoder"):
            if getattr(self, name).noise_std != 0.0:
                out.append(f"{name}.noise_std: the batch simulator needs noise-free encoders")
        return out

    @classmethod
    def from_preset(cls, preset: Preset, target: float | None = None) -> "BatchSetup":
        """The setup of ``preset`` (its sample time, substeps, encoders) with a step to ``target``."""
        return cls(preset.plant, preset.sample_time, preset.substeps,
                   preset.target if target is None else float(target),
                   preset.load_encoder, preset.motor_encoder)


@dataclass(frozen=True)
class Lanes:
    """Per-lane controllers (arrays of shape ``(L,)``) and initial states.

    A lane is PD when ``ki = 0`` (its integral term then stays at its initial
    value, 0 for a plain PD), PID otherwise, and reset PID where ``reset`` is
    True; ``kd_motor > 0`` adds the motor damping of damped reset (4.21).
    ``positions`` and ``velocities`` have shape ``(dof, L)`` (absolute m, m/s),
    ``integral`` is the initial integral term (N).
    """

    kp: np.ndarray
    ki: np.ndarray
    kd: np.ndarray
    kd_motor: np.ndarray
    alpha: np.ndarray
    eta1: np.ndarray
    eta2: np.ndarray
    reset: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    integral: np.ndarray

    @property
    def count(self) -> int:
        return int(self.kp.size)

    def subset(self, index) -> "Lanes":
        """The lanes selected by ``index`` (slice or index array)."""
        return Lanes(**{f.name: getattr(self, f.name)[..., index] for f in fields(self)})

    @classmethod
    def concatenate(cls, parts: list["Lanes"]) -> "Lanes":
        """All lanes of ``parts``, in order."""
        return cls(**{f.name: np.concatenate([getattr(p, f.name) for p in parts], axis=-1)
                      for f in fields(cls)})

    @classmethod
    def build(cls, positions, velocities=None, integral=None, reset=False, **gains) -> "Lanes":
        """Lanes from initial positions ``(dof, L)`` and gains (scalars or ``(L,)``, broadcast)."""
        positions = np.atleast_2d(np.asarray(positions, dtype=float))
        shape = positions.shape
        count = shape[1]
        unknown = set(gains) - set(GAIN_FIELDS)
        if unknown:
            raise ValueError(f"unknown lane gain(s): {', '.join(sorted(unknown))}")
        defaults = {"kd_motor": 0.0, "alpha": 1.0, "eta1": 0.0, "eta2": 0.0}
        arrays = {}
        for name in GAIN_FIELDS:
            value = gains.get(name, defaults.get(name))
            if value is None:
                raise ValueError(f"lane gain {name} is required")
            arrays[name] = np.broadcast_to(np.asarray(value, dtype=float), (count,)).copy()
        return cls(
            positions=positions.copy(),
            velocities=np.broadcast_to(np.asarray(0.0 if velocities is None else velocities, dtype=float),
                                       shape).copy(),
            integral=np.broadcast_to(np.asarray(0.0 if integral is None else integral, dtype=float),
                                     (count,)).copy(),
            reset=np.broadcast_to(np.asarray(reset, dtype=bool), (count,)).copy(), **arrays)

    @classmethod
    def from_configs(cls, configs: list[ControllerConfig], positions, velocities=None,
                     integral=None) -> "Lanes":
        """Lanes from one :class:`ControllerConfig` per lane, as the controllers run them.

        PD lanes get ``ki = 0`` and an empty integrator; ``kd_motor`` acts only
        for damped reset.  Settings the batch does not implement raise ``ValueError``.
        """
        for config in configs:
            if config.strategy not in BATCH_STRATEGIES:
                raise ValueError(f"strategy={config.strategy!r}: the batch simulator runs "
                                 f"{', '.join(BATCH_STRATEGIES)}")
            for name, value in FIXED_FIELDS.items():
                if getattr(config, name) != value:
                    raise ValueError(f"{name}={getattr(config, name)!r}: the batch simulator "
                                     f"implements only {name}={value!r}")
        gains = {name: np.array([getattr(c, name) for c in configs], dtype=float) for name in GAIN_FIELDS}
        is_pd = np.array([c.strategy == "pd" for c in configs])
        gains["ki"][is_pd] = 0.0
        gains["kd_motor"][[c.strategy != "damped_reset" for c in configs]] = 0.0
        count = len(configs)
        integral = np.where(is_pd, 0.0, np.broadcast_to(0.0 if integral is None else integral, (count,)))
        reset = np.array([c.strategy in RESET_STRATEGIES for c in configs])
        return cls.build(positions, velocities, integral, reset=reset, **gains)


@dataclass
class BatchResult:
    """States of every lane: final (at the last sample) and the final-window extremes.

    ``half_max``/``half_min`` have shape ``(2, states, L)``: the earlier and the
    later half of the final window, one row per state of
    :func:`~stage_control.design.stability.state_names` (positions absolute, m;
    velocities m/s; ``xi`` in m s).  ``trajectory`` holds the positions
    ``(recorded samples, dof, L)`` at ``trajectory_time`` when recording was asked for.
    """

    names: tuple[str, ...]
    time: float
    positions: np.ndarray
    velocities: np.ndarray
    integral: np.ndarray
    half_max: np.ndarray
    half_min: np.ndarray
    window_start: float
    trajectory_time: np.ndarray = field(default_factory=lambda: np.empty(0))
    trajectory: np.ndarray = field(default_factory=lambda: np.empty((0, 0, 0)))

    @property
    def window_range(self) -> np.ndarray:
        """Max - min of each state over the whole final window, ``(states, L)``."""
        return self.half_max.max(axis=0) - self.half_min.min(axis=0)

    @property
    def half_ranges(self) -> np.ndarray:
        """Max - min of each state over each half of the final window, ``(2, states, L)``."""
        return self.half_max - self.half_min

    def lanes(self, index) -> "BatchResult":
        """The result of the lanes selected by ``index`` (slice or index array)."""
        return replace(self, positions=self.positions[:, index], velocities=self.velocities[:, index],
                       integral=self.integral[index], half_max=self.half_max[..., index],
                       half_min=self.half_min[..., index], trajectory=self.trajectory[..., index])

    @classmethod
    def concatenate(cls, parts: list["BatchResult"]) -> "BatchResult":
        """Join the results of consecutive lane chunks."""
        first = parts[0]
        return replace(
            first,
            positions=np.concatenate([p.positions for p in parts], axis=1),
            velocities=np.concatenate([p.velocities for p in parts], axis=1),
            integral=np.concatenate([p.integral for p in parts]),
            half_max=np.concatenate([p.half_max for p in parts], axis=-1),
            half_min=np.concatenate([p.half_min for p in parts], axis=-1),
            trajectory=np.concatenate([p.trajectory for p in parts], axis=2))


def sample_count(duration: float, sample_time: float) -> int:
    """Controller samples of a run including ``t = 0`` (as :class:`~stage_control.simulation.Scenario`)."""
    return int(round(duration / sample_time)) + 1


class _PlantStep:
    """The single-contact Moreau step of :class:`stage_sim.integrator.MoreauStepper`, over lanes.

    The same matrices and the same order of operations as the stepper's
    ``_advance_one_contact``; each matrix column is a ``(dof, 1)`` array so that
    one multiply serves every mass of every lane.
    """

    def __init__(self, plant: PlantModel, step: float) -> None:
        h = step
        mass, stiff, damp = plant.mass_matrix(), plant.stiffness_matrix(), plant.damping_matrix()
        s_inv = np.linalg.inv(mass + 0.5 * h * damp + 0.25 * h * h * stiff)
        r_matrix = mass - 0.5 * h * damp - 0.25 * h * h * stiff
        from_velocity = s_inv @ r_matrix
        from_position = -h * s_inv @ stiff
        (self.contact, self.law), = plant.contacts()
        self.dof = plant.dof
        self.velocity_columns = [from_velocity[:, [l]] for l in range(self.dof)]
        self.position_columns = [from_position[:, [l]] for l in range(self.dof)]
        self.force_column = (h * s_inv[:, 0])[:, None]
        self.impulse_column = (h * s_inv[:, self.contact])[:, None]
        self.delassus = float(h * s_inv[self.contact, self.contact])
        self.half_step = 0.5 * h
        law = self.law
        self.constant_bounds = law.ripple_amplitude == 0.0 and (
            law.stribeck_shape == 0.0 or (law.coulomb_pos == law.static_pos
                                          and law.coulomb_neg == law.static_neg))

    def bounds(self, position: np.ndarray, velocity: np.ndarray):
        """``(-lower, upper)`` of :func:`stage_sim.friction.friction_bounds`, per lane (3.2-3.3, App. D)."""
        law = self.law
        if self.constant_bounds:
            return -law.static_neg, law.static_pos
        speed = np.abs(velocity)
        upper = law.static_pos - (law.static_pos - law.coulomb_pos) * law.stribeck_shape * speed / (
            1.0 + law.stribeck_shape * speed)
        lower = law.static_neg - (law.static_neg - law.coulomb_neg) * law.stribeck_shape * speed / (
            1.0 + law.stribeck_shape * speed)
        if law.ripple_amplitude != 0.0:
            angle = 2.0 * math.pi * position / law.ripple_period + law.ripple_phase
            scale = 1.0 + law.ripple_amplitude * np.sin(angle)
            return -(scale * lower), scale * upper
        return -lower, upper

    def advance(self, positions: np.ndarray, velocities: np.ndarray, force: np.ndarray,
                steps: int) -> None:
        """``steps`` steps with ``force`` (N, per lane) held; updates ``(dof, L)`` arrays in place."""
        j = self.contact
        pushed = self.force_column * force
        for _ in range(steps):
            negative_lower, upper = self.bounds(positions[j], velocities[j])
            free = self.velocity_columns[0] * velocities[0]
            for l in range(1, self.dof):
                free += self.velocity_columns[l] * velocities[l]
            for l in range(self.dof):
                free += self.position_columns[l] * positions[l]
            free += pushed
            demand = free[j] / self.delassus
            friction = np.minimum(np.maximum(demand, negative_lower), upper)
            stuck = friction == demand
            free -= self.impulse_column * friction
            free[j][stuck] = 0.0
            velocities += free
            velocities *= self.half_step
            positions += velocities
            velocities[...] = free


def simulate_batch(setup: BatchSetup, lanes: Lanes, duration: float, window: float,
                   record_every: int = 0, progress: Callable[[int], None] | None = None,
                   progress_every: int = 2000) -> BatchResult:
    """Run all lanes for ``duration`` s; extremes over the last ``window`` s.

    ``record_every = N > 0`` keeps the positions of every N-th sample.
    ``progress(n)`` is called every ``progress_every`` samples with the number
    of lane-samples done since the last call.
    """
    if not (math.isfinite(duration) and duration > 0.0):
        raise ValueError(f"duration={duration!r}: must be > 0 s")
    if not (math.isfinite(window) and 0.0 < window <= duration):
        raise ValueError(f"window={window!r}: must be in (0, duration] s")
    plant = setup.plant
    dof, load = plant.dof, plant.load_index
    if lanes.positions.shape[0] != dof:
        raise ValueError(f"lanes have {lanes.positions.shape[0]} positions per lane, the plant {dof}")
    ts = setup.sample_time
    step = _PlantStep(plant, ts / setup.substeps)
    samples = sample_count(duration, ts)
    window_samples = min(samples, max(1, int(round(window / ts))))
    first_window_sample = samples - window_samples
    second_half_sample = samples - window_samples // 2
    count = lanes.count
    negative_kp, negative_ki, negative_kd = -lanes.kp, -lanes.ki, -lanes.kd
    negative_alpha, kp = -lanes.alpha, lanes.kp
    eta1, eta2, reset_lanes = lanes.eta1, lanes.eta2, lanes.reset
    any_reset = bool(reset_lanes.any())
    kd_motor = lanes.kd_motor
    any_motor_damping = bool(np.any(kd_motor != 0.0))
    load_res, load_offset = setup.load_encoder.resolution, setup.load_encoder.offset
    motor_res, motor_offset = setup.motor_encoder.resolution, setup.motor_encoder.offset
    target = setup.target

    # one array holds the recorded state (positions, velocities, xi) of every lane
    state = np.zeros((2 * dof + 1, count))
    positions, velocities, xi = state[:dof], state[dof:2 * dof], state[2 * dof]
    positions[...] = lanes.positions
    velocities[...] = lanes.velocities
    integral = lanes.integral.copy()
    has_integrator = lanes.ki > 0.0
    xi_scale = np.where(has_integrator, -1.0 / np.where(has_integrator, lanes.ki, 1.0), 0.0)
    half_max = np.full((2,) + state.shape, -np.inf)
    half_min = np.full((2,) + state.shape, np.inf)
    recorded_times, recorded = [], []
    velocity = np.zeros(count)
    motor_velocity = np.zeros(count)
    previous_load = previous_motor = None
    since_report = 0
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(samples):
            if k >= first_window_sample:
                half = int(k >= second_half_sample)
                np.multiply(xi_scale, integral, out=xi)
                np.maximum(half_max[half], state, out=half_max[half])
                np.minimum(half_min[half], state, out=half_min[half])
            if record_every and k % record_every == 0:
                recorded_times.append(k * ts)
                recorded.append(positions.copy())
            if k == samples - 1:
                break
            # encoders (stage_sim.encoder) and the windowed difference velocity (window 1)
            measured_load = np.rint((positions[load] + load_offset) / load_res) * load_res
            error = measured_load - target
            if previous_load is not None:
                velocity = (measured_load - previous_load) / ts
            previous_load = measured_load
            blocked = None
            if any_reset:
                zeta = negative_ki * error
                phi = negative_kp * error + integral
                jump = (zeta * phi <= 0.0) & (phi * velocity <= 0.0)
                jump &= np.abs(zeta) >= eta1
                jump &= np.abs(phi) >= eta2
                jump &= reset_lanes
                if jump.any():
                    # jump map (3.10e) on D (3.13b), then flow only on C (3.13c) of the new state
                    integral = np.where(jump, negative_alpha * phi + kp * error, integral)
                    phi = negative_kp * error + integral
                    blocked = jump & (zeta * phi < 0.0) & (phi * velocity < 0.0)
                    blocked &= np.abs(zeta) > eta1
                    blocked &= np.abs(phi) > eta2
            derivative = negative_kd * velocity
            if any_motor_damping:
                measured_motor = np.rint((positions[0] + motor_offset) / motor_res) * motor_res
                if previous_motor is not None:
                    motor_velocity = (measured_motor - previous_motor) / ts
                previous_motor = measured_motor
                derivative -= kd_motor * motor_velocity
            force = negative_kp * error
            force += integral
            force += derivative
            flowed = integral + ts * (negative_ki * error)
            integral = flowed if blocked is None else np.where(blocked, integral, flowed)
            step.advance(positions, velocities, force, setup.substeps)
            since_report += 1
            if progress is not None and since_report == progress_every:
                progress(since_report * count)
                since_report = 0
    if progress is not None and since_report:
        progress(since_report * count)
    return BatchResult(
        names=state_names(dof), time=(samples - 1) * ts, positions=positions.copy(),
        velocities=velocities.copy(), integral=integral, half_max=half_max,
        half_min=half_min, window_start=first_window_sample * ts,
        trajectory_time=np.array(recorded_times),
        trajectory=np.array(recorded) if recorded else np.empty((0, dof, count)))


_shared_progress = None


def _share_progress(counter) -> None:
    global _shared_progress
    _shared_progress = counter


def _report_shared(lane_samples: int) -> None:
    with _shared_progress.get_lock():
        _shared_progress.value += lane_samples


def _run_chunk(task) -> BatchResult:
    setup, lanes, duration, window, record_every = task
    return simulate_batch(setup, lanes, duration, window, record_every, progress=_report_shared)


def simulate_parallel(setup: BatchSetup, lanes: Lanes, duration: float, window: float,
                      workers: int = 2, record_every: int = 0,
                      progress: Callable[[int, int], None] | None = None,
                      poll_interval: float = 0.2) -> BatchResult:
    """:func:`simulate_batch` over ``workers`` processes, one contiguous chunk of lanes each.

    A step costs about the same for one lane as for hundreds (numpy's per-call
    overhead dominates), so at most one process is used per
    :data:`MIN_LANES_PER_WORKER` lanes.

    ``progress(done, total)`` receives lane-samples done and in total, from the
    calling process, about every ``poll_interval`` seconds.
    """
    total = lanes.count * (sample_count(duration, setup.sample_time) - 1)
    workers = max(1, min(int(workers), -(-lanes.count // MIN_LANES_PER_WORKER)))
    if workers == 1:
        done = 0

        def report(lane_samples: int) -> None:
            nonlocal done
            done += lane_samples
            progress(done, total)

        return simulate_batch(setup, lanes, duration, window, record_every,
                              progress=report if progress is not None else None)
    context = multiprocessing.get_context()
    counter = context.Value("q", 0)
    chunks = np.array_split(np.arange(lanes.count), workers)
    tasks = [(setup, lanes.subset(chunk), duration, window, record_every) for chunk in chunks]
    with context.Pool(workers, initializer=_share_progress, initargs=(counter,)) as pool:
        pending = pool.map_async(_run_chunk, tasks)
        while not pending.ready():
            pending.wait(poll_interval)
            if progress is not None:
                progress(counter.value, total)
        parts = pending.get()
    return BatchResult.concatenate(parts)
