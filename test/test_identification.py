"""Identification core (stage_control.identification) against independent computations.

The experiments run in process on the simulated plants (the Moreau stepper
with friction and the encoders of a preset, a PD loop written here), so the
truth is known; the linear checks use a ZOH-discretised loop and scipy's own
frequency responses.  Record lengths: 40 s at 1 kHz for nano_stage (Table 2.2's
measurement time), 20 s at 10 kHz for flexible_benchmark.
"""
from __future__ import annotations

import json
import math
import warnings
from dataclasses import replace

import numpy as np
import pytest
from scipy import signal

from stage_control.identification import excitation, fit, frf, friction as friction_id
from stage_sim.encoder import Encoder
from stage_sim.friction import FrictionLaw
from stage_sim.integrator import MoreauStepper
from stage_sim.presets import get_preset, load_preset_file


def closed_loop(preset, injected, kp, kd, velocity, plant=None):
    """PD tracking ``velocity`` (m/s) on the simulated stage with ``injected`` (N) added to its output.

    Returns the plant input ``u`` (N) and the load encoder reading ``y`` (m) per sample.
    """
    plant = plant or preset.plant
    ts = preset.sample_time
    stepper = MoreauStepper(plant, ts / preset.substeps)
    encoder = Encoder(preset.load_encoder)
    force = np.zeros(len(injected))
    measured = np.zeros(len(injected))
    previous = 0.0
    for k, d in enumerate(injected):
        measured[k] = encoder.measure(stepper.state.positions[plant.load_index])
        error = velocity * k * ts - measured[k]
        force[k] = kp * error + kd * (error - previous) / ts + d
        previous = error
        stepper.advance(force[k], preset.substeps)
    return force, measured


def linear_loop(plant, ts, injected, kp, kd, noise, seed):
    """The friction-free plant, ZOH-discretised, under PD at rest, with white sensor noise (m)."""
    a, b = plant.state_space()
    c = np.zeros((1, a.shape[0]))
    c[0, plant.load_index] = 1.0
    ad, bd, _, _, _ = signal.cont2discrete((a, b, c, np.zeros((1, 1))), ts, method="zoh")
    rng = np.random.default_rng(seed)
    state = np.zeros(a.shape[0])
    force = np.zeros(len(injected))
    measured = np.zeros(len(injected))
    previous = 0.0
    for k, d in enumerate(injected):
        measured[k] = c[0] @ state + noise * rng.standard_normal()
        error = -measured[k]
        force[k] = kp * error + kd * (error - previous) / ts + d
        previous = error
        state = ad @ state + bd[:, 0] * force[k]
    return force, measured


def discrete_truth(plant, ts, frequency):
    """The sampled plant's FRF by scipy's dfreqresp (independent of fit.model_frf)."""
    a, b = plant.state_space()
    c = np.zeros((1, a.shape[0]))
    c[0, plant.load_index] = 1.0
    with warnings.catch_warnings():     # scipy warns about the tiny numerator coefficients
        warnings.simplefilter("ignore", signal.BadCoefficients)
        system = signal.StateSpace(a, b, c, np.zeros((1, 1))).to_discrete(ts, method="zoh")
        _, response = signal.dfreqresp(system, w=2.0 * np.pi * frequency * ts)
    return response


NANO = get_preset("nano_stage")
NANO_LINEAR = fit.linear_plant(fit.parameter_values(NANO.plant))


# ---- excitation --------------------------------------------------------------------------

def test_noise_has_its_rms_and_no_power_outside_the_band():
    values = excitation.band_limited_noise(20000, 1e-3, 3.0, (10.0, 200.0), seed=4)
    assert math.isclose(np.sqrt(np.mean(values ** 2)), 3.0, rel_tol=1e-9)
    power = np.abs(np.fft.rfft(values)) ** 2
    frequency = np.fft.rfftfreq(20000, 1e-3)
    outside = (frequency < 10.0) | (frequency > 200.0)
    assert power[outside].sum() < 1e-20 * power.sum()
    assert not np.allclose(values, excitation.band_limited_noise(20000, 1e-3, 3.0, (10.0, 200.0), seed=5))


def test_multisine_excites_exactly_its_bins_and_reports_the_crest_factor():
    design = excitation.multisine(1e-3, 1000, (5.0, 300.0), 2.0, grid="quasi_log", phases="schroeder")
    one = design.period()
    assert math.isclose(np.sqrt(np.mean(one ** 2)), 2.0, rel_tol=1e-9)
    spectrum = np.abs(np.fft.rfft(one))
    excited = np.flatnonzero(spectrum > 1e-9 * spectrum.max())
    assert np.array_equal(excited, design.bins.astype(int))
    assert np.all(np.diff(design.bins) >= 1) and design.bins[1] / design.bins[0] >= 1.05
    single = excitation.Multisine(1e-3, 1000, np.array([7.0]), np.array([1.0]), np.array([0.3]))
    assert math.isclose(single.crest_factor(), math.sqrt(2.0), rel_tol=1e-5)   # sampled peak
    linear_random = excitation.multisine(1e-3, 1000, (1.0, 450.0), 2.0, seed=1)
    linear_schroeder = excitation.multisine(1e-3, 1000, (1.0, 450.0), 2.0, phases="schroeder")
    assert linear_schroeder.crest_factor() < linear_random.crest_factor()
    assert len(linear_random.signal(3)) == 3000


@pytest.mark.parametrize("call, field", [
    (lambda: excitation.band_limited_noise(1000, 1e-3, 1.0, (1.0, 600.0)), "Nyquist"),
    (lambda: excitation.band_limited_noise(1000, 1e-3, -1.0, (1.0, 60.0)), "rms"),
    (lambda: excitation.multisine(1e-3, 1000, (50.0, 10.0), 1.0), "band"),
    (lambda: excitation.multisine(1e-3, 1000, (1.0, 10.0), 1.0, grid="octave"), "grid"),
    (lambda: excitation.multisine(1e-3, 1000, (1.0, 10.0), 1.0, phases="zero"), "phases"),
])
def test_bad_excitation_settings_are_refused_naming_the_field(call, field):
    with pytest.raises(ValueError, match=field):
        call()


# ---- FRF estimators on a known linear loop ------------------------------------------------

def test_model_frf_matches_scipy_continuous_and_discrete():
    frequency = np.linspace(1.0, 450.0, 300)
    a, b = NANO_LINEAR.state_space()
    c = np.array([[0.0, 1.0, 0.0, 0.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", signal.BadCoefficients)
        _, continuous = signal.freqresp(signal.StateSpace(a, b, c, np.zeros((1, 1))), w=2 * np.pi * frequency)
    assert np.allclose(fit.model_frf(NANO_LINEAR, frequency), continuous, rtol=1e-8)
    assert np.allclose(fit.model_frf(NANO_LINEAR, frequency, 1e-3),
                       discrete_truth(NANO_LINEAR, 1e-3, frequency), rtol=1e-8)
    # the 2-mass resonance in closed form: w^2 = k (m1 + m2) / (m1 m2) when the dampers vanish
    undamped = fit.linear_plant({**fit.parameter_values(NANO.plant), "damping": 0.0,
                                 "motor_ground_damping": 0.0, "load_ground_damping": 0.0})
    expected = math.sqrt(1.7e6 * 172.6 / (171.0 * 1.6)) / (2 * math.pi)
    assert math.isclose(fit.resonance_hz(undamped), expected, rel_tol=1e-9)


def test_three_point_and_lpm_recover_a_known_linear_plant_and_lpm_is_less_noisy():
    ts, samples = 1e-3, 40000
    noise = excitation.band_limited_noise(samples, ts, 5.0, (1.0, 450.0), seed=1)
    design = excitation.multisine(ts, 1000, (1.0, 450.0), 5.0, seed=2)
    welch_errors, lpm_errors = [], []
    for seed in range(3):
        u, y = linear_loop(NANO_LINEAR, ts, noise, 1e7, 2e3, noise=1e-9, seed=10 + seed)
        welch = frf.three_point(noise, u, y, ts)
        u, y = linear_loop(NANO_LINEAR, ts, design.signal(40), 1e7, 2e3, noise=1e-9, seed=20 + seed)
        lpm = frf.local_polynomial(design.signal(40), u, y, ts, design)
        for estimate, errors in ((welch, welch_errors), (lpm, lpm_errors)):
            band = estimate.band(100.0, 250.0)
            truth = discrete_truth(NANO_LINEAR, ts, estimate.frequency[band])
            errors.append(np.mean(np.abs(estimate.plant[band] / truth - 1.0) ** 2))
            assert np.max(np.abs(estimate.plant[band] / truth - 1.0)) < 0.15
            # the reported variance is of the size of the actual error
            reported = np.mean(estimate.variance[band] / np.abs(estimate.plant[band]) ** 2)
            assert 0.3 < reported / errors[-1] < 3.0
    assert welch.settings["frame_length"] == 4000 and welch.settings["overlap"] == 2000
    ratio = np.mean(lpm_errors) / np.mean(welch_errors)
    print(f"LPM / Welch mean squared relative error, 100-250 Hz, 40 s each: {ratio:.2f}")
    assert ratio < 1.0


def test_lpm_removes_a_transient_that_welch_cannot_see_past():
    """A decaying transient (start from a non-zero state) is what the transient term absorbs."""
    ts = 1e-3
    design = excitation.multisine(ts, 500, (2.0, 400.0), 5.0, seed=3)
    injected = design.signal(8)
    u, y = linear_loop(NANO_LINEAR, ts, injected, 1e7, 2e3, noise=0.0, seed=0)
    y = y + 2e-7 * np.exp(-np.arange(len(y)) * ts / 0.3)      # slow drift, not periodic
    with_transient = frf.local_polynomial(injected, u, y, ts, design, order=2)
    without = frf.local_polynomial(injected, u, y, ts, design, order=0, half_width=1)
    truth = discrete_truth(NANO_LINEAR, ts, with_transient.frequency)
    low = with_transient.band(2.0, 50.0)
    error_2 = np.median(np.abs(with_transient.plant[low] / truth[low] - 1.0))
    error_0 = np.median(np.abs(without.plant[low] / truth[low] - 1.0))
    assert error_2 < 0.2 * error_0


@pytest.mark.parametrize("args, message", [
    (dict(excitation=np.zeros(1000)), "excitation: constant"),
    (dict(position=np.zeros(999)), "same number of samples"),
    (dict(excitation=np.ones(10), force=np.ones(10), position=np.ones(10)), "too short"),
    (dict(frame_length=5), "frame_length"),
])
def test_bad_records_are_refused_naming_what_is_wrong(args, message):
    rng = np.random.default_rng(0)
    record = dict(excitation=rng.standard_normal(1000), force=rng.standard_normal(1000),
                  position=rng.standard_normal(1000))
    record.update(args)
    with pytest.raises(ValueError, match=message):
        frf.three_point(sample_time=1e-3, **record)


# ---- the simulated stages with friction, end to end through the core -----------------------

def _identify(preset, rms, band, seconds, kp, kd, velocity, fit_band, seed=1):
    ts = preset.sample_time
    noise = excitation.band_limited_noise(int(seconds / ts), ts, rms, band, seed=seed)
    u, y = closed_loop(preset, noise, kp, kd, velocity)
    estimate = frf.three_point(noise, u, y, ts)
    truth = fit.linear_plant(fit.parameter_values(preset.plant))
    values = fit.parameter_values(preset.plant)
    guess = fit.linear_plant({**values, "stiffness": 1.5 * values["stiffness"],
                              "damping": 0.5 * values["damping"]})
    result = fit.fit_two_mass(estimate, guess, band=fit_band, sample_time=ts)
    return estimate, result, truth


def _viscous_total(plant):
    """What a friction-curve fit sees as viscous: the world dampers of both masses plus gamma."""
    return sum(plant.ground_damping) + sum(law.viscous for law in plant.friction if law)


def test_nano_stage_resonance_stiffness_and_damping_from_a_constant_velocity_experiment():
    estimate, result, truth = _identify(NANO, 2.0, (1.0, 450.0), 40.0, 1e7, 2e3, 1e-4, (2.0, 450.0))
    true_resonance = fit.resonance_hz(truth)
    assert abs(result.resonance_hz / true_resonance - 1.0) < 0.03
    assert abs(result.values["stiffness"] / truth.stiffness - 1.0) < 0.10
    assert abs(result.values["damping"] / truth.damping - 1.0) < 0.30
    near = estimate.band(0.8 * true_resonance, 1.2 * true_resonance)
    assert min(estimate.coherence_s[near].min(), estimate.coherence_ps[near].min()) > 0.9
    low, high = result.intervals["stiffness"]
    assert low < result.values["stiffness"] < high


def test_flexible_benchmark_is_identified_with_its_own_numbers():
    preset = get_preset("flexible_benchmark")
    # Kc = 2500 N/m, Td = 0.02 s (Table 4.2) as the stabilising PD; 1 mm/s and 0.05 N rms keep
    # the light load sliding forwards all the time (at 0.1 mm/s or 0.2 N it reverses and the
    # coherence drops)
    estimate, result, truth = _identify(preset, 0.05, (0.5, 200.0), 20.0, 2500.0, 50.0, 1e-3,
                                        (1.0, 200.0))
    assert abs(result.resonance_hz / fit.resonance_hz(truth) - 1.0) < 0.03
    assert abs(result.values["stiffness"] / truth.stiffness - 1.0) < 0.10
    assert abs(result.values["damping"] / truth.damping - 1.0) < 0.30


ASYMMETRIC = FrictionLaw(static_pos=10.0, static_neg=7.0, coulomb_pos=9.7, coulomb_neg=6.8,
                         viscous=300.0, stribeck_shape=1.0e6, asperity_stiffness=1.0e9)


def _ramp(plant, rate, seconds):
    ts = NANO.sample_time
    stepper = MoreauStepper(plant, ts / NANO.substeps)
    encoder = Encoder(NANO.load_encoder)
    force = rate * np.arange(int(seconds / ts)) * ts
    position = np.zeros(len(force))
    for k, f in enumerate(force):
        position[k] = encoder.measure(stepper.state.positions[1])
        stepper.advance(f, NANO.substeps)
    return force, position


def test_breakaway_and_friction_curve_recover_an_asymmetric_law_in_both_directions():
    plant = replace(NANO.plant, friction=(ASYMMETRIC, None))
    ts = NANO.sample_time
    statics = {}
    for rate in (5.0, -5.0):
        force, position = _ramp(plant, rate, 2.5)
        result = friction_id.breakaway(force, position, ts, NANO.load_encoder.resolution, 1e-6)
        statics[result.direction] = result.global_slip_n
        assert result.micro_motion_n < result.local_slip_n <= result.global_slip_n
    assert abs(statics[1] / 10.0 - 1.0) < 0.05 and abs(statics[-1] / 7.0 - 1.0) < 0.05
    velocities, forces = [], []
    for speed in (2e-5, 5e-5, 1e-4, 3e-4, 1e-3):
        for sign in (1, -1):
            u, y = closed_loop(NANO, np.zeros(2000), 1e7, 2e3, sign * speed, plant=plant)
            v, f = friction_id.steady_point(u, y, ts)
            velocities.append(v)
            forces.append(f)
            assert abs(v / (sign * speed) - 1.0) < 1e-3
    curves = {c.direction: c for c in friction_id.fit_friction_curve(
        velocities, forces, static=(statics[1], statics[-1]))}
    viscous = _viscous_total(plant)
    assert abs(curves[1].coulomb_n / 9.7 - 1.0) < 0.05 and abs(curves[-1].coulomb_n / 6.8 - 1.0) < 0.05
    for curve in curves.values():
        assert abs(curve.viscous_ns_per_m / viscous - 1.0) < 0.10
    assert curves[1].coulomb_n > 1.2 * curves[-1].coulomb_n      # the asymmetry shows


def test_friction_curve_fits_a_synthetic_characteristic_with_its_static_level():
    speed = np.geomspace(1e-6, 1e-2, 12)
    velocity = np.concatenate([speed, -speed])
    force = np.concatenate([friction_id.stribeck_level(speed, 2.0, 1.5, 40.0, 2e5),
                            -friction_id.stribeck_level(speed, 1.6, 1.2, 40.0, 2e5)])
    curves = {c.direction: c for c in friction_id.fit_friction_curve(velocity, force)}
    for direction, (static, coulomb) in ((1, (2.0, 1.5)), (-1, (1.6, 1.2))):
        curve = curves[direction]
        assert math.isclose(curve.static_n, static, rel_tol=1e-3)
        assert math.isclose(curve.coulomb_n, coulomb, rel_tol=1e-3)
        assert math.isclose(curve.viscous_ns_per_m, 40.0, rel_tol=1e-3)
        assert math.isclose(curve.stribeck_velocity_m_per_s, 5e-6, rel_tol=1e-2)


# ---- the fitted preset round-trips ----------------------------------------------------------

def test_a_fitted_preset_file_loads_and_reproduces_the_identified_frf(tmp_path):
    ts = 1e-3
    changed = fit.linear_plant({**fit.parameter_values(NANO.plant), "stiffness": 1.2e6, "damping": 700.0})
    noise = excitation.band_limited_noise(20000, ts, 5.0, (1.0, 450.0), seed=7)
    u, y = linear_loop(changed, ts, noise, 1e7, 2e3, noise=1e-9, seed=1)
    measured = frf.three_point(noise, u, y, ts)
    result = fit.fit_two_mass(measured, NANO_LINEAR, band=(2.0, 450.0), sample_time=ts)
    path = tmp_path / "fitted.json"
    path.write_text(json.dumps({"base": "nano_stage", "name": "nano_fitted",
                                "plant": {"stiffness": result.values["stiffness"],
                                          "damping": result.values["damping"]}}))
    loaded = load_preset_file(path)
    assert loaded.name == "nano_fitted" and loaded.plant.friction == NANO.plant.friction
    assert loaded.gains("pid")["coupling_stiffness"] == loaded.plant.stiffness
    u, y = linear_loop(fit.linear_plant(fit.parameter_values(loaded.plant)), ts, noise, 1e7, 2e3,
                       noise=1e-9, seed=2)
    again = frf.three_point(noise, u, y, ts)
    band = measured.band(50.0, 300.0)
    assert np.median(np.abs(again.plant[band] / measured.plant[band] - 1.0)) < 0.05


@pytest.mark.parametrize("content, message", [
    ("not json", "preset file"),
    ('{"plant": {}}', "base"),
    ('{"base": "nano_stage", "plant": {"stiffness": -1}}', "stiffness"),
    ('{"base": "nano_stage", "plant": {"spring": 1}}', "spring"),
    ('{"base": "nano_stage", "friction": {"static_pos": 1, "coulomb_pos": 2}}', "coulomb"),
    ('{"base": "moon_stage"}', "moon_stage"),
])
def test_bad_preset_files_are_refused_naming_the_field(tmp_path, content, message):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(ValueError, match=message):
        load_preset_file(path)


# ---- experiment plans (what the controller node samples) -----------------------------------

def _settings(**changes):
    from stage_control.identification import experiment
    settings = experiment.default_settings(1e-3, 188.5)
    settings.update(changes)
    return settings


def test_a_noise_plan_runs_at_its_velocity_to_the_setpoint_with_its_excitation():
    from stage_control.identification import experiment
    plan = experiment.plan(_settings(experiment="noise", excitation_rms=2.0, experiment_velocity=1e-4),
                           start=1e-3, setpoint=1.5e-3, sample_time=1e-3, force_limit=188.5, start_time=2.0)
    assert plan.samples == 5001 and math.isclose(plan.reference.end_time, 7.0)
    assert math.isclose(plan.reference.sample(4.5).position, 1e-3 + 2.5e-4)
    assert plan.reference.sample(4.5).velocity == 1e-4 and plan.reference.sample(9.0).position == 1.5e-3
    assert math.isclose(np.sqrt(np.mean(plan.injected ** 2)), 2.0, rel_tol=1e-9)
    assert plan.excitation(-1) == 0.0 and plan.excitation(plan.samples) == 0.0
    assert not plan.done(plan.samples - 2, 0.0) and plan.done(plan.samples - 1, 0.0)


def test_a_multisine_plan_repeats_and_is_found_again_in_the_record():
    from stage_control.identification import experiment
    plan = experiment.plan(_settings(experiment="multisine", multisine_period=0.5, excitation_band_high=200.0),
                           start=0.0, setpoint=3e-4, sample_time=1e-3, force_limit=188.5)
    found = excitation.detect_multisine(plan.injected, 1e-3)
    assert found.period_samples == 500 and found.bins[0] == 1 and found.bins[-1] == 100
    assert np.allclose(found.period(), plan.injected[:500], atol=1e-9)
    assert plan.summary["crest_factor"] > 1.0
    assert excitation.detect_multisine(excitation.band_limited_noise(3000, 1e-3, 1.0, (1.0, 100.0)), 1e-3) is None


def test_a_force_ramp_plan_rises_and_ends_by_distance_or_force():
    from stage_control.identification import experiment
    plan = experiment.plan(_settings(experiment="force_ramp", ramp_rate=20.0, ramp_force_max=15.0),
                           start=1e-3, setpoint=1e-3 - 2e-6, sample_time=1e-3, force_limit=188.5)
    assert plan.open_loop_force(100) == pytest.approx(-2.0) and plan.open_loop_force(10000) == -15.0
    assert not plan.done(10, 1e-3 - 1e-6) and plan.done(10, 1e-3 - 2e-6) and plan.done(750, 1e-3)


def test_a_force_reset_plan_slides_then_holds_then_resets_and_ends_after_two_dwells():
    from stage_control.identification import experiment
    plan = experiment.plan(_settings(experiment="force_reset", ramp_rate=50.0, reset_held_fraction=0.8,
                                     reset_alpha=0.5, reset_dwell=0.01),
                           start=0.0, setpoint=3e-7, sample_time=1e-3, force_limit=188.5)
    assert plan.dwell_samples == 10 and plan.outcome() == {"slid": 0}
    # the ramp until the carriage has covered the distance at sample 1000 (50 N)
    assert plan.open_loop_force(1000) == pytest.approx(50.0) and not plan.done(1000, 3e-7)
    assert plan.slid_at == 1000 and plan.held_force == pytest.approx(40.0)
    assert [plan.open_loop_force(k) for k in (1001, 1010)] == pytest.approx([40.0, 40.0])
    assert [plan.open_loop_force(k) for k in (1011, 1020)] == pytest.approx([-20.0, -20.0])
    assert not plan.done(1019, 2.9e-7) and plan.done(1020, 2.9e-7)
    assert plan.outcome() == pytest.approx({"slid": 1, "slip_force_n": 50.0, "held_force_n": 40.0,
                                            "reset_force_n": -20.0, "broke_loose": 0})
    assert plan.description() == {"kind": "force_reset", "ramp_rate_n_per_s": 50.0, "reset_held_fraction": 0.8,
                                  "reset_alpha": 0.5, "reset_dwell_s": 0.01}
    # towards -x the forces change sign; a ramp that never slides ends at ramp_force_max
    down = experiment.plan(_settings(experiment="force_reset", ramp_rate=50.0, ramp_force_max=20.0),
                           start=0.0, setpoint=-3e-7, sample_time=1e-3, force_limit=188.5)
    assert down.open_loop_force(200) == pytest.approx(-10.0)
    # a reset that breaks the contact loose ends the experiment once the carriage has moved the distance again
    loose = experiment.plan(_settings(experiment="force_reset", ramp_rate=50.0), start=0.0, setpoint=3e-7,
                            sample_time=1e-3, force_limit=188.5)
    assert not loose.done(1000, 3.1e-7) and not loose.done(1250, 2e-8) and loose.done(1251, 1e-9)
    assert loose.outcome()["broke_loose"] == 1
    assert not down.done(399, 0.0) and down.done(400, 0.0) and down.outcome() == {"slid": 0}


@pytest.mark.parametrize("changes, setpoint, words", [
    (dict(experiment="chirp"), 1e-3, "experiment="),
    (dict(experiment="force_reset", reset_dwell=1e-3), 1e-3, "reset_dwell=0.001: shorter than 2"),
    (dict(experiment="force_reset", reset_held_fraction=1.0), 1e-3, r"reset_held_fraction=1.0 is outside"),
    (dict(experiment="force_reset", reset_alpha=-1.5), 1e-3,
     r"reset_alpha=-1.5 is outside the allowed range: \[-1, 2\]"),
    (dict(experiment="force_reset", ramp_force_max=500.0), 1e-3, "ramp_force_max"),
    (dict(experiment="force_reset", reset_dwell=1.5e-3), 1e-3, "reset_dwell=0.0015: shorter than 2"),
    (dict(experiment="force_reset", reset_alpha=2.0, reset_held_fraction=0.9), 1e-3,
     "reset_alpha=2.0: the reset force may reach .* = 339.3 N, above the force limit output_limit=188.5"),
    (dict(experiment="force_reset", ramp_rate=0.053, reset_dwell=60.0), 1e-3, "and 2 reset_dwell"),
    (dict(experiment="noise", excitation_rms=100.0), 1e-3, "output_limit"),
    (dict(experiment="noise", excitation_band_high=600.0), 1e-3, "Nyquist"),
    (dict(experiment="noise", excitation_rms=-1.0), 1e-3, "excitation_rms"),
    (dict(experiment="multisine", multisine_period=8.0), 1e-3, "fewer than 2 periods"),
    (dict(experiment="force_ramp", ramp_force_max=500.0), 1e-3, "ramp_force_max"),
    (dict(experiment="constant_velocity", experiment_velocity=1e-7), 1e-3, "longer than 3600"),
    (dict(experiment="constant_velocity"), 0.0, "must differ"),
    (dict(experiment="noise", multisine_grid="octave"), 1e-3, "multisine_grid"),
])
def test_bad_experiment_settings_are_refused_naming_the_field(changes, setpoint, words):
    from stage_control.identification import experiment
    with pytest.raises(ValueError, match=words):
        experiment.plan(_settings(**changes), start=0.0, setpoint=setpoint, sample_time=1e-3,
                        force_limit=188.5)


def test_stage_stability_takes_a_fitted_preset_file(tmp_path):
    """The design loop: a preset file with a stiffer coupling gives that plant's PID range."""
    import subprocess
    from ros_helpers import bin_path
    from stage_control.design.stability import preset_gain_range
    path = tmp_path / "stiffer.json"
    path.write_text(json.dumps({"base": "flexible_benchmark", "name": "flexible_stiffer",
                                "plant": {"stiffness": 2000.0}}))
    run = subprocess.run([bin_path("stage-stability"), "--preset-file", str(path), "--strategy",
                          "pid", "--json"], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    answer = json.loads(run.stdout)
    expected = preset_gain_range(load_preset_file(path), "pid")
    shipped = preset_gain_range(get_preset("flexible_benchmark"), "pid")
    assert answer["preset"] == "flexible_stiffer"
    assert answer["kc_max"] == pytest.approx(expected.kc_max) and expected.kc_max != pytest.approx(
        shipped.kc_max)
    bad = subprocess.run([bin_path("stage-stability"), "--preset-file", str(tmp_path / "none.json")],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--preset-file" in bad.stderr
