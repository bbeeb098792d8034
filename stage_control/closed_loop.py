"""The one closed-loop kernel: any number of lanes (one lane = one controller and start), compiled.

Every in-process simulation runs here: :func:`stage_control.simulation.simulate`
(one lane, every sample recorded) and the sweeps of
:mod:`stage_control.design` (many lanes, final-window extremes).  A lane is the
timing of :mod:`stage_control.simulation`: at sample ``k`` (``t_k = k Ts``)

1. both encoders quantise the plant state (:func:`stage_sim.kernel.encoder_count`,
   noise drawn beforehand by :func:`stage_sim.encoder.noise_sequence`);
2. the controller of the lane's strategy forms the force, as the classes of
   :mod:`stage_control.controllers` do and with the same compiled functions:
   windowed difference velocities, the stick test's count-interval velocity, the jump map / jump set / flow set / flow
   map of the reset strategies (3.13, :mod:`~stage_control.controllers.reset_pid`),
   the switching conditions (4.20, :mod:`~stage_control.controllers.switched`), the basin
   switch of the IC-aware PID (:mod:`~stage_control.controllers.ic_pid`), the presliding
   feedforward jump of :mod:`~stage_control.controllers.presliding_reset`,
   derivative filter, saturation and the integral flow with anti-windup
   (:mod:`~stage_control.controllers.laws`);
3. the plant takes ``substeps`` Moreau steps with the force held
   (:func:`stage_sim.kernel.advance_plant`), except after the last sample.

A non-finite measurement or reference, or a non-finite unsaturated command,
gives 0 N with the controller state kept, and marks the lane faulted at that
sample (``fault_sample``): the refusal rule of the controller classes.

Lanes are independent and the compiled functions release the GIL, so
:func:`run_lanes` runs contiguous chunks of lanes on threads.  Measured with
``bench/sweep.py`` (best of three on the shared 2-core machine), two threads
run 1.9 times the lanes of one; numba's ``prange`` did the same, and worker
processes lose their first second to start-up and loading the kernel.
"""
from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable

import numpy as np

from stage_control.controllers import ic_pid, laws as controllers_laws, presliding_reset, reset_pid, switched
from stage_control.controllers.config import ANTIWINDUP, INTERNAL_FORCE_SOURCES, STRATEGIES, ControllerConfig
from stage_control.controllers.laws import (
    count_interval_velocity, difference_velocity, integral_flow, low_pass, saturate, second_difference,
    stick_hold_samples)
from stage_control.controllers.ic_pid import bumpless_integral, in_basin
from stage_control.controllers.presliding_reset import feedforward_jump
from stage_control.controllers.reset_pid import HybridState, flow_map, in_flow_set, in_jump_set, jump_map
from stage_control.controllers.switched import (
    internal_force_from_acceleration, internal_force_from_model, missing_switch_condition, plateau_update)
from stage_sim import friction, kernel as stage_kernel
from stage_sim.encoder import noise_sequence
from stage_sim.compiled import drop_stale_caches, entry_point, kernel_piece
from stage_sim.kernel import (
    CONTACTS, FRICTION, POSITION, VELOCITY, PlantArrays, advance_plant, encoder_count, initial_plant_state)
from stage_sim.presets import Preset

# the lane loop is built from the compiled pieces of these files: recompile when one changes
drop_stale_caches(__file__, [__file__, controllers_laws.__file__, reset_pid.__file__, switched.__file__,
                             ic_pid.__file__, presliding_reset.__file__,
                             stage_kernel.__file__, friction.__file__])

#: strategies by number, in the order of :data:`STRATEGIES`
PD, PID, RESET_PID, SWITCHED, DAMPED_RESET, IC_PID, PRESLIDING_RESET = range(len(STRATEGIES))
#: the controller's mode (``ControlOutput.mode``) by number
MODES = ("pd", "pid", "reset_pid", "damped_reset")
MODE_PD, MODE_PID, MODE_RESET_PID, MODE_DAMPED_RESET = range(len(MODES))
#: events by number (0: none)
EVENT_KINDS = ("", "reset", "switch")
NO_EVENT, RESET_EVENT, SWITCH_EVENT = range(len(EVENT_KINDS))
#: names of the event values, per kind, in the order of the kernel's event-value columns
EVENT_VALUE_NAMES = {"reset": ("zeta", "phi_before", "phi_after", "velocity"),
                     "switch": ("internal_force", "friction_level")}
#: the switch of the IC-aware PID carries other values than that of (4.20)
IC_PID_SWITCH_VALUE_NAMES = ("basin_error", "basin_gain")
EVENT_VALUES = 4

#: columns of a lane's float settings (SI units of :class:`ControllerConfig`)
(KP, KI, KD, KD_MOTOR, ALPHA, ETA1, ETA2, PD_KP, PD_KD, FRICTION_LEVEL, MOTOR_MASS,
 COUPLING_STIFFNESS, COUPLING_DAMPING, OUTPUT_LIMIT, INTEGRAL_LIMIT, TRACKING_TIME, FILTER_GAIN,
 SWITCH_FORCE_TOLERANCE, BASIN_ERROR, BASIN_GAIN, PRESLIDING_STIFFNESS, PRESLIDING_LEVEL_POS,
 PRESLIDING_LEVEL_NEG, PRESLIDING_DAMPING_RATIO) = range(24)
GAIN_COLUMNS = 24
#: columns of a lane's integer settings
(STRATEGY, ANTIWINDUP_STRATEGY, VELOCITY_WINDOW, INTERNAL_FORCE_SOURCE, STICK_HOLD, SWITCH_HOLD,
 PRESLIDING_ELEMENTS) = range(7)
FLAG_COLUMNS = 7
FORCE_FROM_ACCELERATION, FORCE_FROM_MODEL = range(len(INTERNAL_FORCE_SOURCES))
#: columns of the recorded signals
(MEASURED_MOTOR, MEASURED_LOAD, FORCE, PROPORTIONAL, INTEGRAL, DERIVATIVE) = range(6)
SIGNALS = ("measured_motor", "measured_load", "force", "proportional", "integral", "derivative")


def controller_rows(config: ControllerConfig, sample_time: float) -> tuple[np.ndarray, np.ndarray]:
    """The float and integer settings of one lane for ``config`` at ``sample_time`` (s)."""
    problems = config.problems()
    if problems:
        raise ValueError("; ".join(problems))
    gains = np.zeros(GAIN_COLUMNS)
    for column, name in ((KP, "kp"), (KI, "ki"), (KD, "kd"), (KD_MOTOR, "kd_motor"), (ALPHA, "alpha"),
                         (ETA1, "eta1"), (ETA2, "eta2"), (PD_KP, "pd_kp"), (PD_KD, "pd_kd"),
                         (FRICTION_LEVEL, "friction_level"), (MOTOR_MASS, "motor_mass"),
                         (COUPLING_STIFFNESS, "coupling_stiffness"), (COUPLING_DAMPING, "coupling_damping"),
                         (OUTPUT_LIMIT, "output_limit"), (INTEGRAL_LIMIT, "integral_limit"),
                         (TRACKING_TIME, "tracking_time"), (SWITCH_FORCE_TOLERANCE, "switch_force_tolerance"),
                         (BASIN_ERROR, "basin_error"), (BASIN_GAIN, "basin_gain"),
                         (PRESLIDING_STIFFNESS, "presliding_stiffness"),
                         (PRESLIDING_LEVEL_POS, "presliding_level_pos"),
                         (PRESLIDING_LEVEL_NEG, "presliding_level_neg"),
                         (PRESLIDING_DAMPING_RATIO, "presliding_damping_ratio")):
        gains[column] = float(getattr(config, name))
    # the gain of the derivative filter, as stage_control.controllers.signals.FirstOrderLowPass
    gains[FILTER_GAIN] = sample_time / (config.derivative_filter_time + sample_time)
    flags = np.zeros(FLAG_COLUMNS, dtype=np.int64)
    flags[STRATEGY] = STRATEGIES.index(config.strategy)
    flags[ANTIWINDUP_STRATEGY] = ANTIWINDUP.index(config.antiwindup)
    flags[VELOCITY_WINDOW] = config.velocity_window
    flags[INTERNAL_FORCE_SOURCE] = INTERNAL_FORCE_SOURCES.index(config.internal_force_source)
    flags[STICK_HOLD] = stick_hold_samples.py_func(config.stick_time, sample_time)
    flags[SWITCH_HOLD] = stick_hold_samples.py_func(config.switch_hold_time, sample_time)
    flags[PRESLIDING_ELEMENTS] = config.presliding_elements
    return gains, flags


@kernel_piece
def _push(history, count, value):
    """Append ``value`` to a full-length history kept oldest first; returns the new count."""
    size = history.shape[0]
    if count < size:
        history[count] = value
        return count + 1
    for index in range(size - 1):
        history[index] = history[index + 1]
    history[size - 1] = value
    return count


#: slots of a controller's float state (:func:`controller_step`); the signal histories follow
(X_INTEGRAL, X_STICK_CHANGED_AT, X_STICK_HELD, X_FILTERED, X_PLATEAU_FORCE, X_PLATEAU_COMMAND,
 X_KP, X_KI, X_KD) = range(9)
X_FORCES, X_MOTOR_POSITIONS, X_INTERNAL_FORCES, X_LOAD_HISTORY = 9, 11, 14, 17
#: slots of a controller's integer state (counts, and 0/1 flags)
(N_LOAD_COUNT, N_MOTOR_COUNT, N_STICK_UNCHANGED, N_STICK_INTERVAL, N_STILL_SAMPLES, N_FORCE_COUNT,
 N_MOTOR_POSITION_COUNT, N_INTERNAL_FORCE_COUNT, N_PLATEAU_SAMPLES, N_FILTER_STARTED, N_SWITCHED,
 N_ARMED) = range(12)
COUNT_SLOTS = 12
#: slots of what :func:`controller_step` computed for one sample (forces in N)
(O_FORCE, O_PROPORTIONAL, O_INTEGRAL, O_DERIVATIVE, O_MODE, O_EVENT, O_SATURATED, O_FAULT,
 O_EVENT_VALUES) = range(9)
OUTPUT_SLOTS = O_EVENT_VALUES + EVENT_VALUES


@kernel_piece
def initial_controller_state(g, flags, integral):
    """A controller's state before its first sample: ``(reals, counts)``, integral term ``integral`` (N)."""
    window = flags[VELOCITY_WINDOW]
    reals = np.zeros(X_LOAD_HISTORY + 2 * (window + 1))
    reals[X_INTEGRAL] = integral
    reals[X_KP], reals[X_KI], reals[X_KD] = g[KP], g[KI], g[KD]
    counts = np.zeros(COUNT_SLOTS, dtype=np.int64)
    counts[N_STICK_UNCHANGED] = -1
    return reals, counts


@entry_point
def controller_step(g, flags, reals, counts, measured_load, measured_motor, reference, reference_rate,
                    sample_time, out):
    """One sample of the controller of settings ``g``/``flags`` (a row of :func:`controller_rows`).

    ``reals``/``counts`` are its whole state (:func:`initial_controller_state`),
    updated in place; ``out`` gets the force and its terms (``O_*`` slots).  The
    lane loop and the bridge's servo loop (:mod:`stage_control.bridge.servo`)
    both run the laws through here; the GIL is released.  A non-finite input or
    unsaturated command gives 0 N with ``out[O_FAULT] = 1`` and the state kept.
    """
    strategy = flags[STRATEGY]
    antiwindup = flags[ANTIWINDUP_STRATEGY]
    window = flags[VELOCITY_WINDOW]
    from_model = flags[INTERNAL_FORCE_SOURCE] == FORCE_FROM_MODEL
    kp, ki, kd = reals[X_KP], reals[X_KI], reals[X_KD]
    load_history = reals[X_LOAD_HISTORY:X_LOAD_HISTORY + window + 1]
    motor_history = reals[X_LOAD_HISTORY + window + 1:X_LOAD_HISTORY + 2 * (window + 1)]
    forces = reals[X_FORCES:X_FORCES + 2]                      # the last two commands, oldest first
    motor_positions = reals[X_MOTOR_POSITIONS:X_MOTOR_POSITIONS + 3]  # for the second difference
    internal_forces = reals[X_INTERNAL_FORCES:X_INTERNAL_FORCES + 3]  # the last three |F_int| (4.20b)
    integral = reals[X_INTEGRAL]
    switched = counts[N_SWITCHED] != 0
    feedforward = strategy == PRESLIDING_RESET
    resets = strategy == RESET_PID or strategy == DAMPED_RESET or feedforward
    needs_motor = strategy == SWITCHED or strategy == DAMPED_RESET
    event = NO_EVENT
    values = (0.0, 0.0, 0.0, 0.0)
    if switched or strategy == PID or strategy == IC_PID:
        mode = MODE_PID
    elif strategy == RESET_PID or feedforward:
        mode = MODE_RESET_PID
    elif strategy == DAMPED_RESET:
        mode = MODE_DAMPED_RESET
    else:
        mode = MODE_PD
    saturated = False
    faulted = False
    usable = (math.isfinite(measured_load) and math.isfinite(reference) and math.isfinite(reference_rate)
              and (not needs_motor or math.isfinite(measured_motor)))
    if not usable:
        # refused: 0 N, the state kept (PidController._fault)
        force = proportional = derivative = 0.0
        output_integral = integral
        faulted = True
    else:
        error = measured_load - reference
        counts[N_LOAD_COUNT] = _push(load_history, counts[N_LOAD_COUNT], measured_load)
        load_count = counts[N_LOAD_COUNT]
        load_velocity = difference_velocity(load_history[load_count - 1], load_history[0],
                                            load_count - 1, sample_time)
        relative_velocity = load_velocity - reference_rate
        (stick_velocity, reals[X_STICK_CHANGED_AT], reals[X_STICK_HELD], counts[N_STICK_UNCHANGED],
         counts[N_STICK_INTERVAL]) = count_interval_velocity(
            measured_load, reals[X_STICK_CHANGED_AT], reals[X_STICK_HELD], counts[N_STICK_UNCHANGED],
            counts[N_STICK_INTERVAL], flags[STICK_HOLD], sample_time)
        stick_relative = stick_velocity - reference_rate
        motor_relative = math.nan
        if needs_motor:
            counts[N_MOTOR_COUNT] = _push(motor_history, counts[N_MOTOR_COUNT], measured_motor)
            motor_count = counts[N_MOTOR_COUNT]
            motor_relative = difference_velocity(motor_history[motor_count - 1], motor_history[0],
                                                 motor_count - 1, sample_time) - reference_rate
        flowing = True
        if resets:
            # jump map on the jump set (3.13a-b), then flow only on the flow set (3.13c)
            eta1, eta2 = g[ETA1], g[ETA2]
            q = HybridState(-ki * error, -kp * error + integral, stick_relative)
            if in_jump_set(q, eta1, eta2):
                if feedforward:   # the presliding model of presliding_reset sizes the jump
                    after = feedforward_jump(q, g[ALPHA], ki, flags[PRESLIDING_ELEMENTS],
                                             g[PRESLIDING_STIFFNESS], g[PRESLIDING_LEVEL_POS],
                                             g[PRESLIDING_LEVEL_NEG], g[PRESLIDING_DAMPING_RATIO])
                else:
                    after = jump_map(q, g[ALPHA])
                integral = saturate(after.phi + kp * error, g[INTEGRAL_LIMIT])
                event = RESET_EVENT
                values = (q.zeta, q.phi, after.phi, q.velocity)
                q = HybridState(-ki * error, -kp * error + integral, stick_relative)
            flowing = in_flow_set(q, eta1, eta2)
            rate = flow_map(q)
        else:
            rate = -ki * error
        if strategy == IC_PID and not switched and in_basin(
                error, stick_velocity, load_velocity - relative_velocity, g[BASIN_ERROR]):
            basin_gain = g[BASIN_GAIN]
            switched = True
            integral = saturate(bumpless_integral(integral, error, relative_velocity, kp, kd, basin_gain),
                                g[INTEGRAL_LIMIT])
            kp, ki, kd = basin_gain * kp, basin_gain * ki, basin_gain * kd
            reals[X_KP], reals[X_KI], reals[X_KD] = kp, ki, kd
            event = SWITCH_EVENT
            values = (g[BASIN_ERROR], basin_gain, 0.0, 0.0)
            rate = -ki * error
        pd_kp, pd_kd = g[PD_KP], g[PD_KD]
        if strategy == SWITCHED and not switched:
            counts[N_ARMED] = counts[N_ARMED] != 0 or load_velocity != 0.0
            counts[N_STILL_SAMPLES] = counts[N_STILL_SAMPLES] + 1 if stick_velocity == 0.0 else 0
            motor_velocity = motor_relative + (load_velocity - relative_velocity)
            known = True
            internal_force = 0.0
            force_count = counts[N_FORCE_COUNT]
            if from_model:
                internal_force = internal_force_from_model(
                    g[COUPLING_STIFFNESS], g[COUPLING_DAMPING], measured_load, measured_motor,
                    load_velocity, motor_velocity)
            else:
                counts[N_MOTOR_POSITION_COUNT] = _push(motor_positions, counts[N_MOTOR_POSITION_COUNT],
                                                       measured_motor)
                known = counts[N_MOTOR_POSITION_COUNT] == 3 and force_count == 2
                if known:
                    internal_force = internal_force_from_acceleration(
                        forces[1], forces[0], g[MOTOR_MASS],
                        second_difference(motor_positions[0], motor_positions[1], motor_positions[2],
                                          sample_time))
            if known:
                counts[N_INTERNAL_FORCE_COUNT] = _push(internal_forces, counts[N_INTERNAL_FORCE_COUNT],
                                                       abs(internal_force))
                (counts[N_PLATEAU_SAMPLES], reals[X_PLATEAU_FORCE],
                 reals[X_PLATEAU_COMMAND]) = plateau_update(
                    counts[N_PLATEAU_SAMPLES], reals[X_PLATEAU_FORCE], reals[X_PLATEAU_COMMAND],
                    abs(internal_force), forces[force_count - 1] if force_count > 0 else 0.0,
                    g[SWITCH_FORCE_TOLERANCE])
                if counts[N_INTERNAL_FORCE_COUNT] == 3 and missing_switch_condition(
                        counts[N_ARMED] != 0, counts[N_STILL_SAMPLES], internal_forces[0],
                        internal_forces[1], internal_forces[2], g[FRICTION_LEVEL],
                        counts[N_PLATEAU_SAMPLES], flags[SWITCH_HOLD],
                        load_velocity - relative_velocity == 0.0) == 0:
                    # bumpless: the integral term takes the PD force the stuck carriage feels
                    held = -pd_kp * error - pd_kd * relative_velocity
                    switched = True
                    mode = MODE_PID
                    integral = saturate(held - (-kp * error - kd * relative_velocity), g[INTEGRAL_LIMIT])
                    event = SWITCH_EVENT
                    values = (math.copysign(internal_forces[1], internal_force), g[FRICTION_LEVEL],
                              0.0, 0.0)
                    rate = -ki * error
        gain_p, gain_d = (pd_kp, pd_kd) if strategy == SWITCHED and not switched else (kp, kd)
        proportional = -gain_p * error
        motor_damping = g[KD_MOTOR] * motor_relative if strategy == DAMPED_RESET else 0.0
        raw = -gain_d * relative_velocity - motor_damping
        derivative = low_pass(reals[X_FILTERED], raw, g[FILTER_GAIN]) if counts[N_FILTER_STARTED] else raw
        reals[X_FILTERED] = derivative
        counts[N_FILTER_STARTED] = 1
        unsaturated = proportional + integral + derivative
        output_integral = integral
        if not math.isfinite(unsaturated):
            force = 0.0
            faulted = True
        else:
            output_limit = g[OUTPUT_LIMIT]
            force = saturate(unsaturated, output_limit)
            saturated = force != unsaturated
            if mode != MODE_PD and flowing:
                integral = integral_flow(integral, rate, proportional, derivative, force, unsaturated,
                                         sample_time, antiwindup, g[TRACKING_TIME], output_limit,
                                         g[INTEGRAL_LIMIT])
    if strategy == SWITCHED:
        counts[N_FORCE_COUNT] = _push(forces, counts[N_FORCE_COUNT], force)
    reals[X_INTEGRAL] = integral
    counts[N_SWITCHED] = switched
    out[O_FORCE], out[O_PROPORTIONAL], out[O_INTEGRAL], out[O_DERIVATIVE] = (
        force, proportional, output_integral, derivative)
    out[O_MODE], out[O_EVENT], out[O_SATURATED], out[O_FAULT] = mode, event, saturated, faulted
    for column in range(EVENT_VALUES):
        out[O_EVENT_VALUES + column] = values[column]


@kernel_piece
def run_lane(lane, plant, substeps, sample_time, reference_position, reference_velocity,
             encoders, load_noise, motor_noise, gains, flags, initial_positions, initial_velocities,
             initial_integral, window_start, second_half_start, record_every,
             final_state, half_max, half_min, trace_positions, trace_velocities, trace_friction,
             trace_signals, trace_modes, trace_events, trace_event_values, event_counts, fault_sample):
    """Run lane ``lane`` over ``reference_position.shape[0]`` samples; write its rows of the outputs.

    ``encoders`` is ``(load resolution, load offset, motor resolution, motor offset)`` in m.
    The state ``(positions, velocities, xi = -i / ki)`` at the start of each
    sample from ``window_start`` on updates ``half_max/half_min[lane, half]``
    (half 1 from ``second_half_start``); ``final_state`` is that state at the
    last sample.  Every ``record_every``-th sample (0: none) is written to the traces.
    The controller is :func:`controller_step`.
    """
    load_resolution, load_offset, motor_resolution, motor_offset = encoders
    samples = reference_position.shape[0]
    dof = initial_positions.shape[1]
    load = dof - 1
    contacts = int(plant[CONTACTS])
    g = gains[lane]
    lane_flags = flags[lane]
    strategy = lane_flags[STRATEGY]
    ki = g[KI]
    xi_scale = -1.0 / ki if strategy != PD and ki > 0.0 else 0.0
    load_row = lane if load_noise.shape[0] > 1 else lane - lane     # one row per lane or one shared
    motor_row = lane if motor_noise.shape[0] > 1 else lane - lane

    state = initial_plant_state(initial_positions[lane, 0], initial_positions[lane, dof - 1] if dof == 2 else 0.0,
                                initial_velocities[lane, 0], initial_velocities[lane, dof - 1] if dof == 2 else 0.0)
    reals, counts = initial_controller_state(g, lane_flags, initial_integral[lane])
    out = np.zeros(OUTPUT_SLOTS)
    states = 2 * dof + 1
    for k in range(samples):
        # -- the state at the start of the sample ---------------------------------------------
        if k >= window_start or k == samples - 1:
            half = 1 if k >= second_half_start else 0
            for row in range(states):
                if row < dof:
                    value = state[POSITION + row]
                elif row < 2 * dof:
                    value = state[VELOCITY + row - dof]
                else:
                    value = xi_scale * reals[X_INTEGRAL]
                if k >= window_start:
                    half_max[lane, half, row] = max(half_max[lane, half, row], value)
                    half_min[lane, half, row] = min(half_min[lane, half, row], value)
                if k == samples - 1:
                    final_state[lane, row] = value if row < 2 * dof else reals[X_INTEGRAL]
        recorded = record_every > 0 and k % record_every == 0
        slot = k // record_every if recorded else 0
        if recorded:
            for index in range(dof):
                trace_positions[lane, slot, index] = state[POSITION + index]
                trace_velocities[lane, slot, index] = state[VELOCITY + index]
            for index in range(contacts):
                trace_friction[lane, slot, index] = state[FRICTION + index]
        # -- encoders (stage_sim.encoder) ------------------------------------------------------
        noise = load_noise[load_row, k] if load_noise.shape[1] > 0 else 0.0
        measured_load = encoder_count(state[POSITION + load], load_offset, noise, load_resolution) * load_resolution
        noise = motor_noise[motor_row, k] if motor_noise.shape[1] > 0 else 0.0
        measured_motor = encoder_count(state[POSITION], motor_offset, noise, motor_resolution) * motor_resolution
        # -- controller (stage_control.controllers) --------------------------------------------
        controller_step(g, lane_flags, reals, counts, measured_load, measured_motor, reference_position[k],
                        reference_velocity[k], sample_time, out)
        force = out[O_FORCE]
        if out[O_FAULT] != 0.0 and fault_sample[lane] < 0:
            fault_sample[lane] = k
        event = int(out[O_EVENT])
        if event != NO_EVENT:
            event_counts[lane, event - 1] += 1
        if recorded:
            trace_signals[lane, slot, MEASURED_MOTOR] = measured_motor
            trace_signals[lane, slot, MEASURED_LOAD] = measured_load
            trace_signals[lane, slot, FORCE] = force
            trace_signals[lane, slot, PROPORTIONAL] = out[O_PROPORTIONAL]
            trace_signals[lane, slot, INTEGRAL] = out[O_INTEGRAL]
            trace_signals[lane, slot, DERIVATIVE] = out[O_DERIVATIVE]
            trace_modes[lane, slot] = int(out[O_MODE])
            trace_events[lane, slot] = event
            for column in range(EVENT_VALUES):
                trace_event_values[lane, slot, column] = out[O_EVENT_VALUES + column]
        # -- plant (stage_sim.kernel), force held to the next sample ------------------------------
        if k < samples - 1:
            state = advance_plant(state, force, substeps, plant)


@entry_point
def run_lane_range(first, stop, plant, substeps, sample_time, reference_position, reference_velocity,
                   encoders, load_noise, motor_noise, gains, flags, initial_positions, initial_velocities,
                   initial_integral, window_start, second_half_start, record_every,
                   final_state, half_max, half_min, trace_positions, trace_velocities, trace_friction,
                   trace_signals, trace_modes, trace_events, trace_event_values, event_counts, fault_sample):
    """:func:`run_lane` for lanes ``first`` to ``stop - 1`` (the GIL is released meanwhile)."""
    for lane in range(first, stop):
        run_lane(lane, plant, substeps, sample_time, reference_position, reference_velocity,
                 encoders, load_noise, motor_noise, gains, flags, initial_positions, initial_velocities,
                 initial_integral, window_start, second_half_start, record_every,
                 final_state, half_max, half_min, trace_positions, trace_velocities, trace_friction,
                 trace_signals, trace_modes, trace_events, trace_event_values, event_counts, fault_sample)


@dataclass(frozen=True)
class LoopSetup:
    """What all lanes share: the plant and its step, timing, reference samples and encoders.

    ``reference_position``/``reference_velocity`` (m, m/s) have one entry per
    controller sample (``t_k = k sample_time``); ``load_noise``/``motor_noise``
    (m) are ``(lanes or 1, samples)`` or empty for noise-free encoders.
    """

    plant: PlantArrays
    dof: int
    substeps: int
    sample_time: float
    reference_position: np.ndarray
    reference_velocity: np.ndarray
    load_resolution: float
    load_offset: float
    motor_resolution: float
    motor_offset: float
    load_noise: np.ndarray
    motor_noise: np.ndarray

    @property
    def samples(self) -> int:
        """Controller samples of a lane, including ``t = 0``."""
        return int(self.reference_position.shape[0])

    @classmethod
    def from_preset(cls, preset: Preset, reference_position: np.ndarray,
                    reference_velocity: np.ndarray, sample_time: float | None = None) -> "LoopSetup":
        """The setup of ``preset`` for these reference samples, its encoders' noise drawn for every sample.

        Every lane reads the same noise, that of a single run with the preset's seeds.
        ``sample_time`` (s) replaces the preset's; the plant still takes the
        preset's number of substeps per sample.
        """
        samples = len(reference_position)
        sample_time = preset.sample_time if sample_time is None else float(sample_time)
        return cls(PlantArrays.from_plant(preset.plant, sample_time / preset.substeps),
                   preset.plant.dof, preset.substeps, sample_time,
                   np.asarray(reference_position, dtype=float), np.asarray(reference_velocity, dtype=float),
                   preset.load_encoder.resolution, preset.load_encoder.offset,
                   preset.motor_encoder.resolution, preset.motor_encoder.offset,
                   noise_sequence(preset.load_encoder, samples), noise_sequence(preset.motor_encoder, samples))


@dataclass
class LoopResult:
    """Outputs of :func:`run_lanes`, lanes first.

    ``final_state`` ``(L, 2 dof + 1)``: positions, velocities and the integral
    term (N) at the last sample; ``half_max``/``half_min`` ``(L, 2, 2 dof + 1)``
    the extremes of positions, velocities and ``xi = -i / ki`` (m s) over the
    two halves of the final window; traces ``(L, recorded, ...)``;
    ``event_counts`` ``(L, 2)`` resets and switches; ``fault_sample`` the first
    faulted sample of each lane or -1.
    """

    final_state: np.ndarray
    half_max: np.ndarray
    half_min: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    friction: np.ndarray
    signals: np.ndarray
    modes: np.ndarray
    events: np.ndarray
    event_values: np.ndarray
    event_counts: np.ndarray
    fault_sample: np.ndarray


def run_lanes(setup: LoopSetup, gains: np.ndarray, flags: np.ndarray, positions: np.ndarray,
              velocities: np.ndarray, integral: np.ndarray, window_start: int | None = None,
              second_half_start: int | None = None, record_every: int = 0, workers: int = 1,
              progress: Callable[[int], None] | None = None) -> LoopResult:
    """Run every lane (rows of ``gains``/``flags`` from :func:`controller_rows`).

    ``positions``/``velocities`` ``(L, dof)`` and ``integral`` ``(L,)`` are the
    initial states.  The window defaults to the last sample alone.  Lanes run
    in chunks on ``workers`` threads; ``progress(lane_samples)`` is called from
    this thread after each chunk with the lane-samples it ran.
    """
    samples = setup.samples
    lanes = int(gains.shape[0])
    dof, contacts = setup.dof, int(setup.plant.slopes.shape[0])
    window_start = samples - 1 if window_start is None else int(window_start)
    second_half_start = samples if second_half_start is None else int(second_half_start)
    recorded = -(-samples // record_every) if record_every > 0 else 0
    states = 2 * dof + 1
    out = LoopResult(
        final_state=np.zeros((lanes, states)),
        half_max=np.full((lanes, 2, states), -np.inf), half_min=np.full((lanes, 2, states), np.inf),
        positions=np.zeros((lanes, recorded, dof)), velocities=np.zeros((lanes, recorded, dof)),
        friction=np.zeros((lanes, recorded, contacts)), signals=np.zeros((lanes, recorded, len(SIGNALS))),
        modes=np.zeros((lanes, recorded), dtype=np.int8), events=np.zeros((lanes, recorded), dtype=np.int8),
        event_values=np.zeros((lanes, recorded, EVENT_VALUES)),
        event_counts=np.zeros((lanes, 2), dtype=np.int64), fault_sample=np.full(lanes, -1, dtype=np.int64))
    arguments = (
        setup.plant.vector(), int(setup.substeps), float(setup.sample_time),
        np.ascontiguousarray(setup.reference_position, dtype=float),
        np.ascontiguousarray(setup.reference_velocity, dtype=float),
        (float(setup.load_resolution), float(setup.load_offset),
         float(setup.motor_resolution), float(setup.motor_offset)),
        _noise_rows(setup.load_noise), _noise_rows(setup.motor_noise),
        np.ascontiguousarray(gains, dtype=float), np.ascontiguousarray(flags, dtype=np.int64),
        np.ascontiguousarray(positions, dtype=float), np.ascontiguousarray(velocities, dtype=float),
        np.ascontiguousarray(integral, dtype=float), window_start, second_half_start, int(record_every),
        out.final_state, out.half_max, out.half_min, out.positions, out.velocities, out.friction,
        out.signals, out.modes, out.events, out.event_values, out.event_counts, out.fault_sample)
    workers = max(1, min(int(workers), lanes))
    # a few chunks per worker so that progress moves and the threads finish together
    chunks = min(lanes, workers * 4) if (workers > 1 or progress is not None) else 1
    bounds = np.linspace(0, lanes, chunks + 1).astype(int)
    ranges = [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
    if workers == 1:
        for first, stop in ranges:
            run_lane_range(first, stop, *arguments)
            if progress is not None:
                progress((stop - first) * (samples - 1))
        return out
    with ThreadPoolExecutor(workers) as pool:
        futures = [(pool.submit(run_lane_range, first, stop, *arguments), stop - first) for first, stop in ranges]
        for future, count in futures:
            future.result()
            if progress is not None:
                progress(count * (samples - 1))
    return out


def _noise_rows(noise: np.ndarray) -> np.ndarray:
    noise = np.asarray(noise, dtype=float)
    return np.ascontiguousarray(noise.reshape(1, 0) if noise.size == 0 else np.atleast_2d(noise))
