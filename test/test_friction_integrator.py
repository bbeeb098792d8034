"""Friction laws, the Moreau stepper and the encoders, against closed forms and finer steps."""
import math

import numpy as np
import pytest

from stage_sim.encoder import Encoder, EncoderSpec
from stage_sim.friction import FrictionLaw, friction_bounds, friction_force_set, sliding_level
from reference_stepper import ReferenceStepper
from stage_sim.integrator import MoreauStepper
from stage_sim.plant import PlantModel
from stage_sim.presets import PRESETS


def one_mass(law, mass=1.0):
    return PlantModel(masses=(mass,), friction=(law,))


def two_mass(load_law=None, motor_law=None, **kw):
    params = dict(masses=(1.0, 0.1), stiffness=1000.0, damping=10.0)
    params.update(kw)
    return PlantModel(friction=(motor_law, load_law), **params)


# -- friction law -----------------------------------------------------------------------

def test_asymmetric_levels_bound_the_stick_band_and_the_sliding_force():
    law = FrictionLaw(static_pos=2.0, static_neg=1.5, coulomb_pos=1.0, coulomb_neg=0.5)
    assert friction_force_set(law, 0.0, 0.0) == (-1.5, 2.0)
    fast = 1.0e9
    law = FrictionLaw(static_pos=2.0, static_neg=1.5, coulomb_pos=1.0, coulomb_neg=0.5,
                      stribeck_shape=100.0)
    assert friction_force_set(law, 0.0, fast)[0] == pytest.approx(1.0, rel=1e-6)
    assert friction_force_set(law, 0.0, -fast)[0] == pytest.approx(-0.5, rel=1e-6)


def test_stribeck_limits_static_at_zero_speed_coulomb_at_high_speed():
    fs, fc, delta = 1.0, 0.5, 20.0
    assert sliding_level(fs, fc, delta, 0.0) == fs
    assert sliding_level(fs, fc, delta, 1.0e-9) == pytest.approx(fs, abs=1e-7)
    assert sliding_level(fs, fc, delta, 1.0e6) == pytest.approx(fc, abs=1e-6)
    # (3.3) at 1/delta: half of the drop
    assert sliding_level(fs, fc, delta, 1.0 / delta) == pytest.approx(fs - 0.5 * (fs - fc))
    speeds = np.linspace(0.0, 1.0, 50)
    levels = [sliding_level(fs, fc, delta, s) for s in speeds]
    assert all(b <= a for a, b in zip(levels, levels[1:]))


def test_symmetric_stribeck_law_drops_in_both_directions():
    law = FrictionLaw(static_pos=1.0, coulomb_pos=0.5, viscous=0.5, stribeck_shape=20.0)
    v = 10.0
    high_pos = friction_force_set(law, 0.0, v)[0]
    high_neg = friction_force_set(law, 0.0, -v)[0]
    assert high_pos == pytest.approx(-high_neg)
    expected = 1.0 - 0.5 * 20.0 * v / (1.0 + 20.0 * v) + 0.5 * v
    assert high_pos == pytest.approx(expected)


def test_ripple_scales_the_levels_with_position():
    law = FrictionLaw(static_pos=1.0, ripple_amplitude=0.2, ripple_period=4.0e-4)
    assert friction_bounds(law, 1.0e-4, 0.0) == pytest.approx((1.2, 1.2))   # quarter period
    assert friction_bounds(law, 3.0e-4, 0.0) == pytest.approx((0.8, 0.8))
    assert friction_bounds(law, 4.0e-4, 0.0) == pytest.approx((1.0, 1.0))
    shifted = FrictionLaw(static_pos=1.0, ripple_amplitude=0.2, ripple_period=4.0e-4,
                          ripple_phase=math.pi / 2)
    assert friction_bounds(shifted, 0.0, 0.0) == pytest.approx((1.2, 1.2))


def test_friction_law_rejects_bad_fields_by_name():
    with pytest.raises(ValueError, match="static_pos"):
        FrictionLaw(static_pos=-1.0)
    with pytest.raises(ValueError, match="coulomb"):
        FrictionLaw(static_pos=1.0, coulomb_pos=2.0)
    with pytest.raises(ValueError, match="ripple_amplitude"):
        FrictionLaw(static_pos=1.0, ripple_amplitude=1.5)


# -- stick and slip -------------------------------------------------------------------

def test_stick_is_exact_zero_velocity_and_no_motion_below_static_friction():
    stepper = MoreauStepper(one_mass(FrictionLaw(static_pos=1.0, viscous=0.5)), 1.0e-4)
    for force in (0.3, -0.99, 0.999999):
        for _ in range(500):
            stepper.advance(force)
            assert stepper.state.velocities == [0.0]
            assert stepper.state.positions == [0.0]
            assert stepper.stuck == [True]
            assert stepper.friction_forces[0] == pytest.approx(force)


def test_sliding_deceleration_matches_the_coulomb_viscous_closed_form():
    m, fc, c, v0 = 2.0, 1.0, 0.5, 1.5
    h = 1.0e-4
    stepper = MoreauStepper(one_mass(FrictionLaw(static_pos=fc, viscous=c), mass=m), h)
    stepper.reset([0.0], [v0])
    # m v' = -Fc - c v: v(t) = (v0 + Fc/c) exp(-c t/m) - Fc/c until it stops
    t_stop = m / c * math.log(1.0 + c * v0 / fc)
    x_stop = m / c * (v0 + fc / c) * (1.0 - math.exp(-c * t_stop / m)) - fc / c * t_stop
    half = int(round(0.5 * t_stop / h))
    stepper.advance(0.0, half)
    t = half * h
    v_exact = (v0 + fc / c) * math.exp(-c * t / m) - fc / c
    assert stepper.state.velocities[0] == pytest.approx(v_exact, abs=2e-4)
    stepped = half
    while stepper.state.velocities[0] != 0.0:
        stepper.advance(0.0)
        stepped += 1
    assert stepped * h == pytest.approx(t_stop, abs=3 * h)
    assert stepper.state.positions[0] == pytest.approx(x_stop, abs=1e-4)
    stopped_at = stepper.state.positions[0]
    stepper.advance(0.0, 1000)
    assert stepper.state.velocities == [0.0] and stepper.state.positions[0] == stopped_at


def _drive(t):
    """A drive that makes the load stick and slip several times in 0.4 s."""
    return 1.5 * math.sin(2.0 * math.pi * 4.0 * t)


def _final_state(plant, h, duration=0.4):
    stepper = MoreauStepper(plant, h)
    steps = int(round(duration / h))
    for k in range(steps):
        stepper.advance(_drive((k + 0.5) * h))
    return np.array(stepper.state.positions)


def test_convergence_first_order_or_better_against_a_fine_reference():
    plant = two_mass(FrictionLaw(static_pos=0.5))
    reference = _final_state(plant, 2.0e-6)
    steps = [4.0e-4, 2.0e-4, 1.0e-4, 5.0e-5]
    errors = [float(np.max(np.abs(_final_state(plant, h) - reference))) for h in steps]
    assert errors[-1] < errors[0]
    orders = np.diff(np.log(errors)) / np.diff(np.log(steps))
    assert np.mean(orders) >= 0.9, (errors, orders)
    assert all(e2 < e1 for e1, e2 in zip(errors, errors[1:])), errors


@pytest.mark.parametrize("plant", [
    two_mass(FrictionLaw(static_pos=0.5)),
    two_mass(motor_law=FrictionLaw(static_pos=0.4, coulomb_pos=0.3, stribeck_shape=50.0, viscous=0.2)),
    two_mass(FrictionLaw(static_pos=0.5, static_neg=0.3, coulomb_pos=0.4, stribeck_shape=30.0,
                         ripple_amplitude=0.3, ripple_period=1.0e-3)),
    two_mass(FrictionLaw(static_pos=0.5, asperity_stiffness=2.0e5, asperity_damping=20.0)),
    one_mass(FrictionLaw(static_pos=1.0, coulomb_pos=0.6, stribeck_shape=20.0, viscous=0.5)),
    one_mass(FrictionLaw(static_pos=1.0, asperity_stiffness=1.0e5, asperity_damping=10.0)),
    two_mass(FrictionLaw(static_pos=0.5, coulomb_pos=0.4, stribeck_shape=30.0),
             motor_law=FrictionLaw(static_pos=0.4, asperity_stiffness=1.0e5, asperity_damping=5.0)),
    two_mass(FrictionLaw(static_pos=0.2), motor_law=FrictionLaw(static_pos=0.3)),
    two_mass(FrictionLaw(static_pos=0.5, coulomb_pos=0.45, stribeck_shape=30.0, roughness_amplitude=0.3,
                         roughness_wavelength_min=2.0e-4, roughness_wavelength_max=5.0e-4,
                         roughness_harmonics=4, roughness_seed=7, ripple_period=1.0e-3)),
], ids=["load", "motor-stribeck", "asym-ripple", "microslip", "1dof-stribeck", "1dof-microslip",
        "two-contacts-microslip", "two-rigid-contacts", "roughness"])
def test_compiled_step_equals_the_pure_python_stepper(plant):
    h = 1.0e-4
    compiled, reference = MoreauStepper(plant, h), ReferenceStepper(plant, h)
    for k in range(3000):
        force = _drive(k * h)
        compiled.advance(force)
        reference.advance(force)
        for a, b in zip(compiled.state.positions + compiled.state.velocities + compiled.state.deflections,
                        reference.state.positions + reference.state.velocities + reference.state.deflections):
            assert a == pytest.approx(b, rel=1e-9, abs=1e-15)
        assert compiled.stuck == reference.stuck
        for a, b in zip(compiled.friction_forces, reference.friction_forces):
            assert a == pytest.approx(b, rel=1e-9, abs=1e-12)


def test_two_contacts_keep_the_stick_invariants():
    fs1, fs2, k = 1.0, 0.5, 1000.0
    plant = two_mass(FrictionLaw(static_pos=fs2), motor_law=FrictionLaw(static_pos=fs1))
    stepper = MoreauStepper(plant, 1.0e-4)
    # below the motor's own static friction nothing moves
    for _ in range(2000):
        stepper.advance(0.9)
        assert stepper.state.velocities == [0.0, 0.0] and stepper.state.positions == [0.0, 0.0]
    # above both levels together it slides, then it comes to rest for good
    stepper.advance(3.0, 2000)
    assert stepper.state.positions[1] > 0.0
    stepper.advance(0.2, 20000)
    held = list(stepper.state.positions)
    for _ in range(2000):
        stepper.advance(0.2)
        assert stepper.state.velocities == [0.0, 0.0]
        assert stepper.state.positions == held
        assert stepper.stuck == [True, True]
        f1, f2 = stepper.friction_forces
        spring = k * (held[0] - held[1])
        assert -fs1 <= f1 <= fs1 and -fs2 <= f2 <= fs2
        assert f1 == pytest.approx(0.2 - spring, abs=1e-9)
        assert f2 == pytest.approx(spring, abs=1e-9)


def test_two_contacts_slide_together_at_the_summed_friction():
    # a very stiff coupling makes one 1.1 kg mass with friction 0.3 + 0.2 N
    plant = two_mass(FrictionLaw(static_pos=0.2), motor_law=FrictionLaw(static_pos=0.3),
                     stiffness=1.0e6, damping=100.0)
    stepper = MoreauStepper(plant, 1.0e-5)
    stepper.advance(1.6, 20000)   # 0.2 s
    accel = (1.6 - 0.5) / 1.1
    assert stepper.state.velocities[1] == pytest.approx(accel * 0.2, rel=1e-3)


def test_microslip_elastic_jump_when_the_force_steps_while_stuck():
    k_a, m = 1.0e6, 1.0
    law = FrictionLaw(static_pos=10.0, asperity_stiffness=k_a, asperity_damping=2.0 * math.sqrt(k_a * m))
    stepper = MoreauStepper(one_mass(law, m), 1.0e-5)
    stepper.advance(2.0, 20000)
    before = stepper.state.positions[0]
    assert before == pytest.approx(2.0 / k_a, rel=1e-3)
    stepper.advance(5.0, 20000)
    jump = stepper.state.positions[0] - before
    assert jump == pytest.approx(3.0 / k_a, rel=1e-3)
    # below the static level the contact is elastic: back to the start without drift
    stepper.advance(0.0, 20000)
    assert abs(stepper.state.positions[0]) < 1e-3 / k_a
    # above it, it slides and keeps a permanent offset
    stepper.advance(12.0, 2000)
    stepper.advance(0.0, 20000)
    assert stepper.state.positions[0] > 20.0 / k_a


def test_viscous_terms_of_2_9_dissipate_energy():
    preset = PRESETS["nano_stage"]
    plant = PlantModel(masses=preset.plant.masses, stiffness=preset.plant.stiffness,
                       damping=preset.plant.damping, ground_damping=preset.plant.ground_damping)
    a, _ = plant.state_space()
    assert np.all(np.linalg.eigvals(a).real < 0.0)
    stepper = MoreauStepper(plant, 1.0e-5)
    stepper.reset([0.0, 1.0e-6], [1.0e-3, -2.0e-3])
    m1, m2 = plant.masses

    def energy():
        (x1, x2), (v1, v2) = stepper.state.positions, stepper.state.velocities
        return 0.5 * m1 * v1 ** 2 + 0.5 * m2 * v2 ** 2 + 0.5 * plant.stiffness * (x1 - x2) ** 2

    initial = previous = energy()
    for _ in range(2000):
        stepper.advance(0.0)
        now = energy()
        assert now <= previous * (1.0 + 1e-12)
        previous = now
    assert previous < 0.1 * initial


def test_stepper_rejects_a_bad_step():
    with pytest.raises(ValueError, match="step"):
        MoreauStepper(one_mass(FrictionLaw(static_pos=1.0)), 0.0)


# -- encoders -------------------------------------------------------------------------

def test_encoder_quantises_to_its_resolution():
    fine, coarse = Encoder(EncoderSpec(1.0e-9)), Encoder(EncoderSpec(1.0e-7))
    assert fine.measure(1.4e-9) == pytest.approx(1.0e-9)
    assert fine.measure(-2.6e-9) == pytest.approx(-3.0e-9)
    assert coarse.measure(1.49e-7) == pytest.approx(1.0e-7)
    assert coarse.measure(1.51e-7) == pytest.approx(2.0e-7)
    xs = np.linspace(-1e-6, 1e-6, 1001)
    assert max(abs(coarse.measure(x) - x) for x in xs) <= 0.5e-7 + 1e-18
    assert Encoder(EncoderSpec(1.0e-9, offset=5.0e-9)).measure(0.0) == pytest.approx(5.0e-9)


def test_encoder_noise_statistics():
    std = 5.0e-9
    encoder = Encoder(EncoderSpec(1.0e-9, noise_std=std, seed=7))
    readings = np.array([encoder.measure(3.3e-7) for _ in range(20000)]) - 3.3e-7
    assert abs(readings.mean()) < 4 * std / math.sqrt(len(readings)) + 0.1e-9
    # white noise plus uniform quantisation error of one count
    expected = math.sqrt(std ** 2 + (1.0e-9) ** 2 / 12.0)
    assert readings.std() == pytest.approx(expected, rel=0.03)


def test_encoder_is_deterministic_by_seed():
    spec = EncoderSpec(1.0e-9, noise_std=3.0e-9, seed=11)
    a, b = Encoder(spec), Encoder(spec)
    c = Encoder(EncoderSpec(1.0e-9, noise_std=3.0e-9, seed=12))
    first = [a.counts(0.0) for _ in range(200)]
    assert first == [b.counts(0.0) for _ in range(200)]
    assert first != [c.counts(0.0) for _ in range(200)]


def test_encoder_rejects_bad_specs():
    with pytest.raises(ValueError, match="resolution"):
        EncoderSpec(0.0)
    with pytest.raises(ValueError, match="noise_std"):
        EncoderSpec(1e-9, noise_std=-1.0)
