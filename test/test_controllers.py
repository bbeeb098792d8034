"""Controllers fed hand-made measurements: PID terms, anti-windup, faults, the hybrid reset, config checks."""
import math

import pytest

from stage_control.controllers import (
    ControllerConfig, Measurement, PidController, ReferenceSample, ResetPidController, make_controller)
from stage_control.controllers.reset_pid import HybridState, in_flow_set, in_jump_set, jump_map

TS = 0.01
ZERO = ReferenceSample(0.0, 0.0)


def pid(**changes):
    fields = dict(strategy="pid", kp=10.0, ki=2.0, kd=3.0)
    fields.update(changes)
    return make_controller(ControllerConfig(**fields), TS)


def feed(controller, positions, t0=0.0, reference=ZERO):
    return [controller.update(Measurement(t0 + k * TS, y), reference) for k, y in enumerate(positions)]


# -- PID --------------------------------------------------------------------------------

def test_pid_terms_follow_3_7():
    out = feed(pid(), [0.1, 0.12, 0.12])
    assert out[0].proportional == pytest.approx(-1.0)
    assert out[0].derivative == 0.0 and out[0].integral == 0.0
    assert out[0].force == pytest.approx(-1.0)
    # second sample: v = (0.12 - 0.1) / Ts = 2 m/s; i = Ts * (-ki * 0.1)
    assert out[1].derivative == pytest.approx(-3.0 * 2.0)
    assert out[1].integral == pytest.approx(-TS * 2.0 * 0.1)
    assert out[1].force == pytest.approx(-1.2 - 0.002 - 6.0)
    assert out[2].integral == pytest.approx(-TS * 2.0 * (0.1 + 0.12))
    assert out[2].derivative == 0.0


def test_derivative_acts_on_measurement_minus_reference_velocity():
    controller = pid(kp=1.0, ki=1.0, kd=2.0)
    ref = ReferenceSample(0.0, 1.0)
    out = [controller.update(Measurement(k * TS, 0.01 * k), ReferenceSample(0.01 * k, 1.0))
           for k in range(3)]
    assert out[2].derivative == pytest.approx(0.0, abs=1e-9)
    assert ref.velocity == 1.0


def test_derivative_filter_is_first_order_backward_euler():
    tau = 0.03
    controller = pid(kp=1.0, ki=1.0, kd=1.0, derivative_filter_time=tau)
    out = feed(controller, [0.0, 0.01, 0.02, 0.03])
    raw = -1.0  # -kd * v with v = 1 m/s from the second sample on
    gain = TS / (tau + TS)
    expected = 0.0
    for k in range(1, 4):
        expected += gain * (raw - expected)
        assert out[k].derivative == pytest.approx(expected)


def test_retuning_ki_is_bumpless():
    controller = pid(kd=0.0)
    out = feed(controller, [0.05] * 50)
    before = out[-1].force
    controller.retune(controller.config.with_changes(ki=200.0))
    after = controller.update(Measurement(50 * TS, 0.05), ZERO).force
    # the output moves by one sample of the old integral rate, not by (ki_new - ki_old) * int(e)
    assert after - before == pytest.approx(-TS * 2.0 * 0.05)
    error_integral = 50 * TS * 0.05
    assert abs(after - before) < 1e-3 * (200.0 - 2.0) * error_integral
    following = controller.update(Measurement(51 * TS, 0.05), ZERO).force
    assert following - after == pytest.approx(-TS * 200.0 * 0.05)


def test_retune_refuses_bad_values_and_keeps_the_old_config():
    controller = pid()
    with pytest.raises(ValueError, match="kp"):
        controller.retune(controller.config.with_changes(kp=-1.0))
    assert controller.config.kp == 10.0


def _saturated_run(antiwindup, samples=400):
    controller = pid(kp=0.5, ki=10.0, kd=0.0, output_limit=1.0, antiwindup=antiwindup,
                     tracking_time=0.1)
    outputs = feed(controller, [1.0] * samples)
    return controller, outputs


def test_antiwindup_none_keeps_integrating():
    controller, out = _saturated_run("none")
    assert all(o.force == -1.0 for o in out[10:])
    assert controller.integral == pytest.approx(-10.0 * 1.0 * TS * 400)


def test_antiwindup_clamping_keeps_the_unsaturated_output_within_the_limit():
    controller, out = _saturated_run("clamping")
    assert controller.integral == pytest.approx(-0.5)
    assert all(abs(o.proportional + o.integral + o.derivative) <= 1.0 + 1e-12 for o in out)


def test_antiwindup_back_calculation_tracks_to_the_equilibrium():
    controller, _ = _saturated_run("back_calculation")
    # i' = -ki e + (u - u_unsat) / Tt = 0 with u = -1, u_unsat = p + i, p = -0.5
    expected = -1.0 - 10.0 * 1.0 * 0.1 + 0.5
    assert controller.integral == pytest.approx(expected, rel=1e-6)


def test_antiwindup_conditional_integration_stops_while_driving_into_saturation():
    controller, out = _saturated_run("conditional_integration")
    first_saturated = next(k for k, o in enumerate(out) if o.saturated)
    frozen = out[first_saturated + 1].integral
    assert all(o.integral == frozen for o in out[first_saturated + 1:])
    assert abs(frozen) <= 0.5 + 10.0 * TS + 1e-12
    # an error of the other sign integrates again at once
    nxt = controller.update(Measurement(1.0, -1.0), ZERO)
    again = controller.update(Measurement(1.01, -1.0), ZERO)
    assert again.integral > nxt.integral


def test_integral_limit_clamps_in_every_strategy():
    controller = pid(integral_limit=0.3)
    feed(controller, [1.0] * 100)
    assert controller.integral == pytest.approx(-0.3)


def test_non_finite_measurement_gives_zero_force_and_a_fault_without_changing_state():
    faulty, clean = pid(), pid()
    feed(faulty, [0.1, 0.11, 0.13])
    feed(clean, [0.1, 0.11, 0.13])
    for bad in (math.nan, math.inf):
        out = faulty.update(Measurement(0.03, bad), ZERO)
        assert out.force == 0.0 and "load_position" in out.fault
    out = faulty.update(Measurement(0.03, 0.1), ReferenceSample(math.nan))
    assert out.force == 0.0 and "reference" in out.fault
    assert faulty.integral == clean.integral
    a = faulty.update(Measurement(0.03, 0.14), ZERO)
    b = clean.update(Measurement(0.03, 0.14), ZERO)
    assert (a.force, a.integral, a.derivative) == (b.force, b.integral, b.derivative)
    assert math.isfinite(a.force) and a.fault == ""


def test_pd_has_no_integral_action():
    controller = make_controller(ControllerConfig(strategy="pd", kp=10.0, kd=1.0), TS)
    out = feed(controller, [0.1] * 20)
    assert all(o.integral == 0.0 for o in out) and out[-1].force == pytest.approx(-1.0)
    assert controller.mode == "pd"


# -- reset PID as a hybrid system -------------------------------------------------------

ETA1, ETA2 = 1.0, 1.0
INSIDE = HybridState(zeta=2.0, phi=-3.0, velocity=1.0)


def test_jump_set_holds_when_all_four_conditions_hold():
    assert in_jump_set(INSIDE, ETA1, ETA2)
    assert in_jump_set(HybridState(2.0, -3.0, 0.0), ETA1, ETA2)        # stuck: phi v = 0


@pytest.mark.parametrize("state, broken", [
    (HybridState(2.0, 3.0, -1.0), "zeta phi <= 0"),
    (HybridState(2.0, -3.0, -1.0), "phi v <= 0"),
    (HybridState(0.5, -3.0, 1.0), "|zeta| >= eta1"),
    (HybridState(2.0, -0.5, 1.0), "|phi| >= eta2"),
])
def test_each_jump_set_condition_matters(state, broken):
    conditions = {
        "zeta phi <= 0": state.zeta * state.phi <= 0.0,
        "phi v <= 0": state.phi * state.velocity <= 0.0,
        "|zeta| >= eta1": abs(state.zeta) >= ETA1,
        "|phi| >= eta2": abs(state.phi) >= ETA2,
    }
    assert [name for name, ok in conditions.items() if not ok] == [broken]
    assert not in_jump_set(state, ETA1, ETA2)
    assert in_flow_set(state, ETA1, ETA2)


@pytest.mark.parametrize("alpha", [0.0, 0.3, 0.8, 1.0])
def test_jump_map_is_minus_alpha_phi(alpha):
    after = jump_map(INSIDE, alpha)
    assert after == HybridState(INSIDE.zeta, -alpha * INSIDE.phi, INSIDE.velocity)


def test_flow_set_is_the_closure_of_the_complement():
    assert not in_flow_set(INSIDE, ETA1, ETA2)                    # interior of D
    boundary = HybridState(1.0, -3.0, 1.0)                        # |zeta| = eta1
    assert in_jump_set(boundary, ETA1, ETA2) and in_flow_set(boundary, ETA1, ETA2)
    assert in_flow_set(HybridState(0.0, 0.0, 0.0), ETA1, ETA2)


def test_reset_controller_jumps_to_minus_alpha_phi_and_reports_it():
    kp, ki, alpha = 10.0, 5.0, 0.5
    config = ControllerConfig(strategy="reset_pid", kp=kp, ki=ki, kd=0.0, alpha=alpha,
                              eta1=0.1, eta2=0.1)
    controller = ResetPidController(config, TS)
    controller.integral = 3.0                 # built up while approaching from above... and overshot
    e = 0.1
    out = controller.update(Measurement(0.5, e), ZERO)      # first sample: velocity 0 (stuck)
    phi_before = -kp * e + 3.0
    assert out.event is not None and out.event.kind == "reset"
    assert out.event.time == 0.5 and out.event.error == e
    assert out.event.values["phi_before"] == pytest.approx(phi_before)
    assert out.event.values["phi_after"] == pytest.approx(-alpha * phi_before)
    # the force the stage feels, P + I, is the reset value
    assert out.proportional + out.integral == pytest.approx(-alpha * phi_before)
    assert controller.reset_count == 1
    # now zeta phi > 0: no second reset, ordinary flow
    nxt = controller.update(Measurement(0.51, e), ZERO)
    assert nxt.event is None
    assert nxt.integral == pytest.approx(out.integral - TS * ki * e)


def test_reset_controller_does_not_reset_while_moving_with_the_force():
    config = ControllerConfig(strategy="reset_pid", kp=10.0, ki=5.0, kd=0.0, alpha=1.0,
                              eta1=0.1, eta2=0.1)
    controller = ResetPidController(config, TS)
    controller.integral = 3.0
    # moving away from the target (v > 0) with phi > 0: phi v > 0, no reset
    out = feed(controller, [0.1, 0.11, 0.12])
    assert all(o.event is None for o in out[1:])


# -- configuration ----------------------------------------------------------------------

@pytest.mark.parametrize("field, value, range_text", [
    ("alpha", 1.5, "[0, 1]"),
    ("kp", 0.0, "(0, 1e+12] N/m"),
    ("kp", 1.0e308, "(0, 1e+12] N/m"),
    ("eta1", -1.0, "[0, 1e+15] N/s"),
    ("strategy", "bang_bang", "one of pd"),
    ("antiwindup", "magic", "back_calculation"),
    ("velocity_window", 0, "[1, 1000]"),
    ("output_limit", -2.0, "(0, 1e+09] N"),
    ("output_limit", math.nan, "(0, 1e+09] N"),
])
def test_config_problems_name_field_and_range(field, value, range_text):
    problems = ControllerConfig(**{field: value}).problems()
    assert problems and field in problems[0] and range_text in problems[0]
    with pytest.raises(ValueError, match=field):
        make_controller(ControllerConfig(**{field: value}), TS)


def test_eta2_not_below_the_friction_level_warns():
    config = ControllerConfig(strategy="reset_pid", eta2=1.0, friction_level=1.0)
    assert any("eta2" in w for w in config.warnings())
    assert config.with_changes(eta2=0.1).warnings() == []
    assert ControllerConfig(strategy="pid", eta2=1.0, friction_level=1.0).warnings() == []


def test_assumption_1_is_checked_against_kp_kd_over_m():
    ok = ControllerConfig(strategy="pid", kp=18.0, kd=2.5, ki=40.0, plant_mass=1.0)
    assert ok.problems() == []
    bad = ok.with_changes(ki=50.0)
    assert any("Assumption 1" in p and "45" in p for p in bad.problems())
    assert ControllerConfig(strategy="pd", kp=18.0, kd=2.5, ki=50.0, plant_mass=1.0).problems() == []


def test_switched_needs_its_fields():
    problems = ControllerConfig(strategy="switched", pd_kp=0.0).problems()
    assert any("pd_kp" in p for p in problems)
    assert any("friction_level" in p for p in problems)


def test_sample_time_must_be_positive():
    with pytest.raises(ValueError, match="sample_time"):
        PidController(ControllerConfig(), 0.0)
