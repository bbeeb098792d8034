"""The compiled closed-loop kernel against the per-sample Python path, preset by preset, strategy by strategy.

The reference is the loop :func:`stage_control.simulation.simulate` ran before
the kernel: the pure-Python Moreau stepper (a verbatim copy in
``reference_stepper.py``), the :class:`~stage_sim.encoder.Encoder` objects and
the controller classes the ROS nodes use, one sample at a time.
"""
import dataclasses
import math

import numpy as np
import pytest

from presliding_reference import PreslidingReference
from reference_stepper import ReferenceStepper
from stage_control.closed_loop import LoopSetup, controller_rows, run_lanes
from stage_control.controllers import Measurement, make_controller
from stage_control.simulation import build_scenario, simulate
from stage_sim.encoder import Encoder, EncoderSpec
from stage_sim.friction import FrictionLaw
from stage_sim.plant import PlantModel
from stage_sim.presets import PRESETS

TOLERANCE = 1.0e-12   # m


def reference_run(scenario):
    """The per-sample loop: positions (samples, dof), forces, integral terms, modes, controller events."""
    preset = scenario.preset
    presliding = any(law is not None and law.is_presliding for law in preset.plant.friction)
    stepper = (PreslidingReference if presliding else ReferenceStepper)(preset.plant,
                                                                       scenario.sample_time / preset.substeps)
    stepper.reset([scenario.start] * preset.plant.dof)
    motor_encoder, load_encoder = Encoder(preset.motor_encoder), Encoder(preset.load_encoder)
    controller = make_controller(scenario.controller, scenario.sample_time)
    reference = scenario.reference()
    positions, forces, integrals, modes = [], [], [], []
    for k in range(scenario.samples):
        t = k * scenario.sample_time
        state = stepper.state
        positions.append(list(state.positions))
        measurement = Measurement(t, load_encoder.measure(state.positions[-1]),
                                  motor_encoder.measure(state.positions[0]))
        output = controller.update(measurement, reference.sample(t))
        forces.append(output.force)
        integrals.append(output.integral)
        modes.append(output.mode)
        stepper.advance(output.force, preset.substeps)
    return np.array(positions), np.array(forces), np.array(integrals), modes, controller.events


def assert_agrees(scenario):
    trace = simulate(scenario)
    positions, forces, integrals, modes, events = reference_run(scenario)
    assert np.max(np.abs(trace.positions - positions)) <= TOLERANCE
    assert trace.modes == modes
    assert [(e.kind, e.time) for e in trace.events] == [(e.kind, e.time) for e in events]
    for mine, theirs in zip(trace.events, events):
        assert mine.values.keys() == theirs.values.keys()
        for name in theirs.values:
            assert mine.values[name] == pytest.approx(theirs.values[name], rel=1e-9, abs=1e-9)
    scale = 1.0 + np.max(np.abs(forces))
    assert np.max(np.abs(trace.force - forces)) <= 1e-9 * scale
    assert np.max(np.abs(trace.integral - integrals)) <= 1e-9 * scale
    return trace


#: every preset with every strategy it has defaults for, over a short run that still has its events
PRESET_RUNS = [
    ("single_mass", "pd", 3.0), ("single_mass", "pid", 3.0), ("single_mass", "reset_pid", 3.0),
    ("single_mass_stribeck", "pd", 3.0), ("single_mass_stribeck", "pid", 3.0),
    ("single_mass_stribeck", "reset_pid", 6.0),
    ("flexible_benchmark", "pd", 0.6), ("flexible_benchmark", "pid", 0.6),
    ("flexible_benchmark", "reset_pid", 1.0), ("flexible_benchmark", "damped_reset", 0.6),
    ("flexible_benchmark", "switched", 1.0), ("flexible_benchmark", "ic_pid", 1.0),
    ("nano_stage", "pd", 1.5), ("nano_stage", "pid", 1.5), ("nano_stage", "reset_pid", 1.5),
    ("nano_stage", "damped_reset", 1.5), ("nano_stage", "switched", 1.5),
    ("nano_stage_fig38", "pd", 1.5), ("nano_stage_fig38", "pid", 1.5), ("nano_stage_fig38", "reset_pid", 2.0),
    ("nano_stage_fig38", "damped_reset", 1.5), ("nano_stage_fig38", "switched", 1.5),
    # the presliding reference is plain Python per step (presliding_reference.py): short runs, the
    # reset run long enough for its first resets
    ("nano_stage_presliding", "pd", 0.4), ("nano_stage_presliding", "pid", 0.5),
    ("nano_stage_presliding", "reset_pid", 1.2), ("nano_stage_presliding", "damped_reset", 0.4),
    ("nano_stage_presliding", "switched", 0.4), ("nano_stage_presliding", "presliding_reset", 1.2),
    # the reference runs the same contact solve with other numbers: its resets are in the next test
    ("nano_stage_presliding_reference", "pd", 0.3), ("nano_stage_presliding_reference", "pid", 0.3),
    ("nano_stage_presliding_reference", "reset_pid", 0.3), ("nano_stage_presliding_reference", "damped_reset", 0.3),
    ("nano_stage_presliding_reference", "switched", 0.3), ("nano_stage_presliding_reference", "presliding_reset", 0.3),
]


def test_every_preset_strategy_pair_is_listed():
    listed = {(p, s) for p, s, _ in PRESET_RUNS}
    expected = {(name, strategy) for name, preset in PRESETS.items()
                for strategy in preset.strategy_gains if strategy != "common"}
    assert listed == expected


@pytest.mark.parametrize("preset,strategy,duration", PRESET_RUNS, ids=[f"{p}-{s}" for p, s, _ in PRESET_RUNS])
def test_kernel_equals_the_per_sample_loop_on_every_preset(preset, strategy, duration):
    assert_agrees(build_scenario(preset, strategy, duration=duration))


def test_the_comparison_sees_resets_and_switches():
    # the hybrid strategies above do jump within their runs, so the event comparison is not empty
    assert len(simulate(build_scenario("nano_stage", "reset_pid", duration=1.5)).events) >= 2
    assert any(e.kind == "switch" for e in simulate(
        build_scenario("flexible_benchmark", "switched", duration=1.0, target=0.01)).events)
    assert any(e.kind == "reset" for e in simulate(
        build_scenario("single_mass", "reset_pid", duration=3.0)).events)
    # ic_pid switches into the basin within its 1 s run above
    assert [e.kind for e in simulate(build_scenario("flexible_benchmark", "ic_pid", duration=1.0)).events] == ["switch"]


def test_the_presliding_feedforward_s_own_jump_agrees():
    # on the reference plant from this start (the second of stage-repeat --seed 1) the first reset is the
    # model's, smaller than reset PID's bound -alpha phi
    scenario = build_scenario("nano_stage_presliding_reference", "presliding_reset", duration=1.0)
    start = 1.4415961271963372e-07
    scenario = dataclasses.replace(scenario, start=start, target=start + 1.0e-6)
    trace = assert_agrees(scenario)
    first = trace.events[0].values
    assert 0.0 < -first["phi_after"] < scenario.controller.alpha * first["phi_before"]


def test_a_creeping_presliding_contact_agrees():
    """The creep junction in series with the Maxwell-slip elements (creep_viscosity > 0), in the lanes and
    in the per-sample loop, over a run whose last approach is a creep and whose first reset waits for it."""
    base = PRESETS["nano_stage_presliding"]
    law = dataclasses.replace(base.plant.friction[0], creep_viscosity=1.0e6, creep_onset=0.98)
    preset = dataclasses.replace(base, plant=dataclasses.replace(base.plant, friction=(law, None)))
    scenario = dataclasses.replace(build_scenario("nano_stage_presliding", "reset_pid", duration=1.0),
                                   preset=preset)
    trace = assert_agrees(scenario)
    assert [e.kind for e in trace.events][:1] == ["reset"]
    # the junction did flow in the run: without it the same run goes otherwise
    plain = simulate(build_scenario("nano_stage_presliding", "reset_pid", duration=1.0))
    assert np.max(np.abs(trace.positions - plain.positions)) > 1.0e-8
    stepper = PreslidingReference(preset.plant, preset.sample_time / preset.substeps)
    stepper.reset([scenario.start] * 2)
    stepper.advance(0.99 * law.static_pos, 2000)       # held above the onset, below the level: it creeps
    assert stepper.creep > 1.0e-8


FEATURES = {
    "output-limit-none": dict(output_limit=0.8, antiwindup="none"),
    "output-limit-clamping": dict(output_limit=0.8, antiwindup="clamping"),
    "output-limit-back-calculation": dict(output_limit=0.8, antiwindup="back_calculation", tracking_time=0.05),
    "output-limit-conditional": dict(output_limit=0.8, antiwindup="conditional_integration"),
    "integral-limit": dict(integral_limit=0.3),
    "derivative-filter": dict(derivative_filter_time=0.004),
    "velocity-window": dict(velocity_window=5),
    "stick-time": dict(stick_time=0.02),
    "fine-sample-time": dict(sample_time=1.0e-4),
}


@pytest.mark.parametrize("name", list(FEATURES))
def test_limits_filter_and_window_agree(name):
    trace = assert_agrees(build_scenario("single_mass", "reset_pid", duration=2.0, **FEATURES[name]))
    if "output_limit" in FEATURES[name]:
        assert np.max(np.abs(trace.force)) == pytest.approx(0.8)


def test_switched_from_the_motor_acceleration_agrees():
    assert_agrees(build_scenario("flexible_benchmark", "switched", duration=1.0, target=0.01,
                                 internal_force_source="acceleration"))


def test_fourth_order_reference_and_noisy_offset_encoders_agree():
    preset = PRESETS["nano_stage"]
    noisy = dataclasses.replace(
        preset, load_encoder=EncoderSpec(1.0e-9, noise_std=2.0e-9, offset=3.0e-9, seed=5),
        motor_encoder=EncoderSpec(1.0e-7, noise_std=5.0e-8, seed=6))
    scenario = dataclasses.replace(build_scenario("nano_stage", "damped_reset", duration=1.0),
                                   preset=noisy, reference_kind="fourth_order")
    trace = assert_agrees(scenario)
    assert np.any(np.diff(trace.reference) > 0.0) and trace.reference[-1] == pytest.approx(scenario.target)


def test_two_contacts_with_ripple_asymmetry_and_micro_slip_agree():
    base = PRESETS["flexible_benchmark"]
    plant = PlantModel(masses=(1.0, 0.1), stiffness=1000.0, damping=10.0, friction=(
        FrictionLaw(static_pos=0.3, static_neg=0.25, coulomb_pos=0.2, stribeck_shape=30.0,
                    asperity_stiffness=2.0e5, asperity_damping=20.0),
        FrictionLaw(static_pos=0.5, coulomb_pos=0.4, stribeck_shape=50.0, ripple_amplitude=0.2,
                    ripple_period=1.0e-4)))
    preset = dataclasses.replace(base, plant=plant)
    scenario = dataclasses.replace(build_scenario("flexible_benchmark", "reset_pid", duration=0.6), preset=preset)
    trace = assert_agrees(scenario)
    assert trace.friction.shape[1] == 2


@pytest.mark.parametrize("asperity_stiffness", [None, 3.0e9], ids=["rigid", "micro-slip"])
def test_nano_stage_with_a_roughness_profile_agrees(asperity_stiffness):
    """The seeded roughness of the levels (App. D) in the lanes and in the per-sample loop."""
    base = PRESETS["nano_stage"]
    law = FrictionLaw(static_pos=60.0, coulomb_pos=59.8, stribeck_shape=1.0e6, ripple_amplitude=0.01,
                      ripple_phase=0.4, roughness_amplitude=0.02, roughness_wavelength_min=5.0e-9,
                      roughness_wavelength_max=1.0e-7, roughness_harmonics=6, roughness_seed=11,
                      asperity_stiffness=asperity_stiffness)
    preset = dataclasses.replace(base, plant=dataclasses.replace(base.plant, friction=(law, None)))
    scenario = dataclasses.replace(build_scenario("nano_stage", "reset_pid", duration=2.0), preset=preset)
    trace = assert_agrees(scenario)
    # the stage moved over the profile and stuck again: the comparison covered slip and stick
    assert np.ptp(trace.positions[:, 1]) > 5.0e-7 and abs(trace.velocities[-1, 0]) < 1.0e-6


def test_lanes_equal_single_runs_in_any_grouping():
    scenarios = [build_scenario("single_mass", "reset_pid", duration=1.0, kp=kp, alpha=alpha)
                 for kp, alpha in ((18.0, 1.0), (30.0, 0.5), (20.0, 0.0))]
    preset = scenarios[0].preset
    rows = [controller_rows(s.controller, s.sample_time) for s in scenarios]
    gains, flags = np.array([r[0] for r in rows]), np.array([r[1] for r in rows])
    n = scenarios[0].samples
    setup = LoopSetup.from_preset(preset, np.full(n, scenarios[0].target), np.zeros(n))
    starts = np.zeros((3, 1))
    together = run_lanes(setup, gains, flags, starts, starts, np.zeros(3), record_every=1, workers=2)
    for lane, scenario in enumerate(scenarios):
        trace = simulate(scenario)
        assert np.array_equal(together.positions[lane], trace.positions)
        assert together.event_counts[lane, 0] == len(trace.events)


def test_a_non_finite_command_gives_zero_force_and_marks_the_fault():
    scenario = build_scenario("single_mass", "pid", duration=0.1)
    n = scenario.samples
    gains, flags = controller_rows(scenario.controller, scenario.sample_time)
    reference = np.full(n, scenario.target)
    reference[50] = math.inf
    setup = LoopSetup.from_preset(scenario.preset, reference, np.zeros(n))
    result = run_lanes(setup, gains[None], flags[None], np.zeros((1, 1)), np.zeros((1, 1)), np.zeros(1),
                       record_every=1)
    assert result.fault_sample[0] == 50
    assert result.signals[0, 50, 2] == 0.0 and np.all(np.isfinite(result.signals[0, :, 2]))
    # a gain so large that the unsaturated command overflows
    huge = gains.copy()
    huge[0] = 1.0e308
    result = run_lanes(LoopSetup.from_preset(scenario.preset, np.full(n, 10.0), np.zeros(n)), huge[None],
                       flags[None], np.zeros((1, 1)), np.zeros((1, 1)), np.zeros(1), record_every=1)
    assert result.fault_sample[0] == 0 and result.signals[0, 0, 2] == 0.0
