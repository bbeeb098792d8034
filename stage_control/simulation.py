"""Closed-loop simulation of a preset under one controller, in process (no ROS).

Timing of one controller sample ``k`` at ``t_k = k Ts``:

1. both encoders read the plant state at ``t_k``;
2. the controller turns the readings and the reference at ``t_k`` into a force;
3. the plant advances ``substeps`` Moreau steps of ``Ts / substeps`` with that
   force held (zero-order hold) to ``t_{k+1}``.

The ROS nodes run exactly this sequence, one message per step, so a lockstep
run over ROS reproduces :func:`simulate`.  The loop itself is the compiled
kernel of :mod:`stage_control.closed_loop`, which the sweeps share.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from stage_control.closed_loop import (
    EVENT_KINDS, EVENT_VALUE_NAMES, IC_PID_SWITCH_VALUE_NAMES, MODES, SIGNALS, LoopSetup, controller_rows,
    run_lanes)
from stage_control.controllers import ControllerConfig, ControllerEvent, gains_from_overall
from stage_control.metrics import SettlingMetrics, compute_metrics
from stage_control.reference import MotionLimits, make_reference
from stage_sim.presets import Preset, get_preset

#: overrides that are given in the overall-gain form (4.3) rather than as controller fields
OVERALL_GAIN_KEYS = ("kc", "td", "ti", "kc_pd", "td_motor")


def resolve_gains(gains: dict) -> dict:
    """Controller fields from a gain dictionary that may use ``kc, td, ti, kc_pd, td_motor``.

    ``kc, td, ti`` give ``kp = Kc, kd = Kc Td, ki = Kc / Ti`` (4.3) unless
    ``kp``/``kd``/``ki`` are given explicitly; ``kc_pd`` gives the PD phase of the
    switched strategy (``pd_kp = Kc_pd``, ``pd_kd = Kc_pd Td``); ``td_motor``
    gives the damped-reset motor gain ``kd_motor = Td1 Kc`` (4.21).
    """
    fields_ = {k: v for k, v in gains.items() if k not in OVERALL_GAIN_KEYS}
    if "kc" in gains:
        kp, ki, kd = gains_from_overall(gains["kc"], gains["td"], gains["ti"])
        fields_.setdefault("kp", kp)
        fields_.setdefault("ki", ki)
        fields_.setdefault("kd", kd)
    if "kc_pd" in gains:
        fields_.setdefault("pd_kp", gains["kc_pd"])
        fields_.setdefault("pd_kd", gains["kc_pd"] * gains["td"])
    if "td_motor" in gains:
        fields_.setdefault("kd_motor", gains["td_motor"] * gains.get("kc", fields_.get("kp")))
    return fields_


@dataclass(frozen=True)
class Scenario:
    """Everything one run needs: preset, controller, move and analysis settings."""

    preset: Preset
    controller: ControllerConfig
    target: float
    duration: float
    sample_time: float
    band: float
    dwell: float
    start: float = 0.0
    reference_kind: str = "step"
    motion_limits: MotionLimits = field(default_factory=MotionLimits)

    def reference(self):
        """The reference of this run."""
        return make_reference(self.reference_kind, self.start, self.target, self.motion_limits)

    @property
    def samples(self) -> int:
        """Number of controller samples, including the one at t = 0."""
        return int(round(self.duration / self.sample_time)) + 1


def build_scenario(preset_name: str | Preset, strategy: str | None = None, *, target: float | None = None,
                   duration: float | None = None, sample_time: float | None = None,
                   band: float | None = None, dwell: float | None = None,
                   **gain_overrides) -> Scenario:
    """A :class:`Scenario` from a preset's defaults and overrides.

    ``preset_name`` is a preset name or a :class:`Preset` itself (e.g. one read
    by :func:`stage_sim.presets.load_preset_file`).

    ``gain_overrides`` are controller fields (``kp``, ``alpha``, ...) or the
    overall-gain keys of :func:`resolve_gains`; ``None`` values are ignored.
    Raises ``ValueError`` naming the first bad argument.
    """
    preset = preset_name if isinstance(preset_name, Preset) else get_preset(preset_name)
    strategy = strategy or preset.default_strategy
    gains = preset.gains(strategy)
    overrides = {k: v for k, v in gain_overrides.items() if v is not None}
    if any(k in overrides for k in ("kc", "td", "ti")):
        # an overall-gain override: express the preset's gains in that form first
        if "kc" not in gains:
            ti = gains["kp"] / gains["ki"] if gains.get("ki") else math.inf  # PD: no integral
            gains.update(kc=gains["kp"], td=gains["kd"] / gains["kp"], ti=ti)
        for name in ("kp", "ki", "kd"):
            gains.pop(name, None)
    gains.update(overrides)
    fields_ = resolve_gains(gains)
    unknown = set(fields_) - set(ControllerConfig.field_names())
    if unknown:
        raise ValueError(f"unknown controller field(s): {', '.join(sorted(unknown))}")
    controller = ControllerConfig(strategy=strategy, **fields_)
    problems = controller.problems()
    if problems:
        raise ValueError(problems[0])
    scenario = Scenario(
        preset=preset, controller=controller,
        target=preset.target if target is None else float(target),
        duration=preset.duration if duration is None else float(duration),
        sample_time=preset.sample_time if sample_time is None else float(sample_time),
        band=preset.band if band is None else float(band),
        dwell=preset.dwell if dwell is None else float(dwell),
        start=preset.start, reference_kind=preset.reference,
        motion_limits=MotionLimits(**preset.motion_limits) if preset.motion_limits else MotionLimits(),
    )
    problems = scenario_problems(scenario)
    if problems:
        raise ValueError(problems[0])
    return scenario


def scenario_problems(scenario: Scenario) -> list[str]:
    """Run settings outside their allowed ranges."""
    out = []
    low, high = scenario.preset.travel
    if not (math.isfinite(scenario.target) and low <= scenario.target <= high):
        out.append(f"target={scenario.target!r} is outside the allowed range: [{low:g}, {high:g}] m "
                   f"(travel of {scenario.preset.name})")
    if not (math.isfinite(scenario.duration) and 0.0 < scenario.duration <= 3600.0):
        out.append(f"duration={scenario.duration!r} is outside the allowed range: (0, 3600] s")
    if not (math.isfinite(scenario.sample_time) and 1.0e-6 <= scenario.sample_time <= 0.1):
        out.append(f"dt={scenario.sample_time!r} is outside the allowed range: [1e-06, 0.1] s")
    if not (math.isfinite(scenario.band) and scenario.band > 0.0):
        out.append(f"band={scenario.band!r} is outside the allowed range: > 0 m")
    if not (math.isfinite(scenario.dwell) and scenario.dwell >= 0.0):
        out.append(f"dwell={scenario.dwell!r} is outside the allowed range: >= 0 s")
    return out


@dataclass
class Trace:
    """Sampled signals of a run (one row per controller sample)."""

    time: np.ndarray                 # s
    positions: np.ndarray            # m, (samples, dof): motor then load
    velocities: np.ndarray           # m/s, (samples, dof)
    measured_motor: np.ndarray       # m
    measured_load: np.ndarray        # m
    reference: np.ndarray            # m
    reference_velocity: np.ndarray   # m/s
    force: np.ndarray                # N, command held from this sample to the next
    proportional: np.ndarray         # N
    integral: np.ndarray             # N
    derivative: np.ndarray           # N
    friction: np.ndarray             # N, (samples, contacts): force resisting + motion
    modes: list[str]
    events: list
    reference_end: float
    scenario: Scenario
    fault_sample: int = -1           # first sample whose command was refused (0 N), or -1

    @property
    def error(self) -> np.ndarray:
        """Measured load position minus the target (m)."""
        return self.measured_load - self.scenario.target

    def metrics(self, band: float | None = None) -> SettlingMetrics:
        """Settling metrics of this run (band defaults to the scenario's)."""
        return compute_metrics(
            self.time, self.measured_load, self.scenario.target, self.scenario.start,
            self.reference_end, band=self.scenario.band if band is None else band,
            dwell=self.scenario.dwell,
            resets=sum(1 for e in self.events if e.kind == "reset"),
            switches=sum(1 for e in self.events if e.kind == "switch"),
            force=self.force)


def simulate(scenario: Scenario) -> Trace:
    """Run the closed loop of ``scenario`` (one lane of :mod:`stage_control.closed_loop`) and return its :class:`Trace`."""
    preset = scenario.preset
    plant = preset.plant
    n = scenario.samples
    time = np.arange(n) * scenario.sample_time
    reference = scenario.reference()
    samples = [reference.sample(float(t)) for t in time]
    reference_position = np.array([s.position for s in samples])
    reference_velocity = np.array([s.velocity for s in samples])
    gains, flags = controller_rows(scenario.controller, scenario.sample_time)
    result = run_lanes(LoopSetup.from_preset(preset, reference_position, reference_velocity,
                                             scenario.sample_time),
                       gains[None], flags[None], np.full((1, plant.dof), scenario.start),
                       np.zeros((1, plant.dof)), np.zeros(1), record_every=1)
    signals = {name: result.signals[0, :, column].copy() for column, name in enumerate(SIGNALS)}
    events = []
    for k in np.flatnonzero(result.events[0]):
        kind = EVENT_KINDS[result.events[0, k]]
        names = (IC_PID_SWITCH_VALUE_NAMES if kind == "switch" and scenario.controller.strategy == "ic_pid"
                 else EVENT_VALUE_NAMES[kind])
        values = {name: float(v) for name, v in zip(names, result.event_values[0, k])}
        events.append(ControllerEvent(kind, float(time[k]),
                                      float(signals["measured_load"][k] - reference_position[k]), values))
    return Trace(time=time, positions=result.positions[0], velocities=result.velocities[0],
                 friction=result.friction[0], modes=[MODES[m] for m in result.modes[0]], events=events,
                 reference=reference_position, reference_velocity=reference_velocity,
                 reference_end=reference.end_time, scenario=scenario,
                 fault_sample=int(result.fault_sample[0]), **signals)
