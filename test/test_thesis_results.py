"""The thesis' qualitative results (Ch. 3 and 4), reproduced in simulation through the public API.

Durations are as short as still convincing; each check compares the run with
an independent quantity (the stick band Fs/kp of (3.6), the friction-free
linear loop, another controller's run) rather than with a stored number.
"""
from dataclasses import replace

import numpy as np
import pytest

from stage_control.simulation import build_scenario, simulate
from stage_sim.friction import FrictionLaw, friction_bounds
from stage_sim.plant import PlantModel
from stage_sim.presets import get_preset


def run(preset, strategy, **overrides):
    trace = simulate(build_scenario(preset, strategy, **overrides))
    return trace, trace.metrics()


def without_friction(scenario):
    plant = scenario.preset.plant
    free = PlantModel(masses=plant.masses, stiffness=plant.stiffness, damping=plant.damping,
                      ground_damping=plant.ground_damping, name=plant.name + "_frictionless")
    return replace(scenario, preset=replace(scenario.preset, plant=free))


def hunts(metrics, band):
    """A persistent stick-slip cycle well outside the band."""
    return (not metrics.settled and metrics.limit_cycle
            and metrics.limit_cycle_amplitude_m > 2.0 * band)


# -- Ch. 3: the 1-DOF mass ----------------------------------------------------------------

def test_pd_on_the_1dof_mass_sticks_inside_the_stick_band_3_6():
    trace, m = run("single_mass", "pd", duration=10.0)
    fs, kp = 1.0, trace.scenario.controller.kp
    error = trace.positions[-1, 0] - trace.scenario.target
    assert error != 0.0 and abs(error) <= fs / kp
    assert trace.velocities[-1, 0] == 0.0
    # stuck for good: the last second does not move
    last = trace.time >= trace.time[-1] - 1.0
    assert np.all(trace.positions[last, 0] == trace.positions[-1, 0])
    assert not m.settled


def test_pid_with_stribeck_hunts_fig_3_4():
    _, m = run("single_mass_stribeck", "pid", duration=60.0)
    assert hunts(m, 1e-4)


def test_pid_without_stribeck_converges_slowly_fig_3_5():
    trace, m = run("single_mass", "pid", duration=60.0)
    error = trace.error
    # it keeps crossing the target, each stick phase longer than the one before
    sides = np.sign(error[np.abs(error) > 1e-4])
    crossings = trace.time[np.abs(error) > 1e-4][1:][np.diff(sides) != 0]
    assert len(crossings) >= 4
    gaps = np.diff(crossings)
    assert np.all(gaps[1:] > gaps[:-1])
    # and the peaks between crossings shrink: it converges, it does not hunt
    assert not m.limit_cycle
    assert abs(error[-1]) < 0.05 * trace.scenario.target


def test_reset_pid_settles_several_times_faster_and_faster_with_alpha_fig_3_6_3_8():
    _, pid = run("single_mass", "pid", duration=60.0)
    times = {}
    for alpha in (0.5, 0.8, 1.0):
        _, m = run("single_mass", "reset_pid", duration=60.0, alpha=alpha)
        assert m.resets >= 1, alpha
        times[alpha] = m.settling_time_s if m.settled else np.inf
    assert times[0.5] > times[0.8] > times[1.0]
    # PID has not settled in the whole window, which is several times the reset's time
    assert not pid.settled and 60.0 > 4.0 * times[1.0]


# -- Ch. 4: the flexible benchmark --------------------------------------------------------

FLEX = "flexible_benchmark"
FLEX_BAND = 1e-6


def test_pd_8000_converges_without_friction_and_hunts_with_it_fig_4_4():
    scenario = build_scenario(FLEX, "pd", kc=8000.0, duration=10.0)
    free = simulate(without_friction(scenario))
    # the friction-free linear loop converges to the target (PD, no load force)
    assert abs(free.positions[-1, 1] - scenario.target) < 1e-3 * scenario.target
    assert np.max(np.abs(free.velocities[-1000:])) < 1e-6
    m = simulate(scenario).metrics()
    assert hunts(m, FLEX_BAND)


def test_pd_4000_sticks_with_an_error_and_no_cycle():
    trace, m = run(FLEX, "pd", kc=4000.0, duration=5.0)
    assert not m.settled and not m.limit_cycle
    assert abs(m.final_error_m) > FLEX_BAND
    assert trace.velocities[-1, 1] == 0.0


def test_pid_4000_hunts_and_a_low_gain_converges():
    _, high = run(FLEX, "pid", kc=4000.0, duration=20.0)
    assert hunts(high, FLEX_BAND)
    _, low = run(FLEX, "pid", kc=2000.0, duration=10.0)
    assert low.settled and not low.limit_cycle


def test_reset_pid_alpha_0_converges_and_alpha_0_3_hunts_figs_4_13_4_14():
    _, calm = run(FLEX, "reset_pid", alpha=0.0, target=5e-5, duration=10.0)
    assert calm.settled and calm.resets >= 1
    _, wild = run(FLEX, "reset_pid", alpha=0.3, target=5e-5, duration=20.0)
    assert not wild.settled and wild.resets > 3 * calm.resets


def test_damped_reset_allows_alpha_0_8_and_settles_faster_fig_4_15():
    _, reset = run(FLEX, "reset_pid", alpha=0.0, target=5e-5, duration=10.0)
    _, damped = run(FLEX, "damped_reset", alpha=0.8, target=5e-5, duration=10.0)
    assert damped.settled and not damped.limit_cycle
    assert damped.settling_time_s < reset.settling_time_s


@pytest.fixture(scope="module")
def switched_runs():
    switched = simulate(build_scenario(FLEX, "switched", target=0.01, duration=10.0))
    pid = simulate(build_scenario(FLEX, "pid", target=0.01, duration=10.0))
    return switched, pid


def test_switched_pd_to_pid_overshoots_less_than_pid_and_converges_fig_4_12(switched_runs):
    switched, pid = switched_runs
    ms, mp = switched.metrics(), pid.metrics()
    assert ms.settled and mp.settled
    assert ms.overshoot_m < 0.5 * mp.overshoot_m


def test_switched_switches_once_after_motion_and_bumplessly(switched_runs):
    switched, _ = switched_runs
    switches = [e for e in switched.events if e.kind == "switch"]
    assert len(switches) == 1
    k = int(round(switches[0].time / switched.scenario.sample_time))
    moving = np.flatnonzero(switched.velocities[:, 1] != 0.0)
    assert moving.size and moving[0] < k
    assert switched.modes[k - 1] == "pd" and switched.modes[k] == "pid"
    assert all(mode == "pid" for mode in switched.modes[k:])
    # the carriage is stuck at the switch and the command is what PD would give there
    assert switched.velocities[k, 1] == 0.0
    config = switched.scenario.controller
    error = switched.measured_load[k] - switched.scenario.target
    velocity = (switched.measured_load[k] - switched.measured_load[k - 1]) / switched.scenario.sample_time
    pd_force = -config.pd_kp * error - config.pd_kd * velocity
    assert switched.force[k] == pytest.approx(pd_force, abs=1e-9)
    # and PID takes over from there: the next command differs by one integral step only
    assert abs(switched.force[k + 1] - switched.force[k]) < 1e-2 * abs(pd_force)


# -- Sec. 3.5: the nano stage -------------------------------------------------------------

def test_nano_stage_pid_misses_10_nm_in_120_s_while_reset_alpha_1_settles_in_about_10_s():
    _, pid = run("nano_stage", "pid", duration=120.0)
    assert not pid.settled
    _, fast = run("nano_stage", "reset_pid", alpha=1.0, duration=15.0)
    assert fast.settled and fast.settling_time_s <= 10.0 and fast.resets >= 1
    _, milder = run("nano_stage", "reset_pid", alpha=0.8, duration=15.0)
    assert milder.settled and milder.settling_time_s > fast.settling_time_s


def test_reset_count_converges_as_the_sample_time_shrinks():
    """single_mass, alpha = 1: the stick test means the same at 1-10 kHz (issue 13: 16 -> 257 with a
    one-sample difference; 17 at every step in two continuous-time references)."""
    counts = {ts: run("single_mass", "reset_pid", sample_time=ts, alpha=1.0)[1].resets
              for ts in (1.0e-3, 5.0e-4, 2.0e-4, 1.0e-4)}
    finest = counts[1.0e-4]
    assert all(abs(count - finest) <= 2 for count in counts.values()), counts
    assert abs(finest - 17) <= 2, counts


def test_switched_beats_pid_2500_and_switches_inside_a_stick_fig_4_12(switched_runs):
    """The switch of (4.20) waits for the maximum of |F_int| within the stick, not the kink as the
    carriage first sticks (issue 13: switching at that kink, 0.168 s, made it slip again and lose)."""
    switched, pid = switched_runs
    assert switched.metrics().settling_time_s < pid.metrics().settling_time_s
    switch = next(e for e in switched.events if e.kind == "switch")
    k = int(round(switch.time / switched.scenario.sample_time))
    still = int(round(switched.scenario.controller.stick_time / switched.scenario.sample_time))
    before = switched.measured_load[k - still - 2:k + 1]
    assert np.all(before == before[-1])                      # the carriage encoder stood still
    after = switched.measured_load[k:k + still]
    assert np.all(after == after[0])                         # and still does right after the switch


# the nano stage's contact as rigid Coulomb friction with a seeded roughness of its level (App. D)
ROUGH_NANO_LAW = FrictionLaw(static_pos=100.0, coulomb_pos=99.8, stribeck_shape=1.0e6,
                             roughness_amplitude=0.005, roughness_wavelength_min=5.0e-9,
                             roughness_wavelength_max=1.0e-7)


def test_rigid_rough_contact_gives_fig_3_8s_mechanism_the_same_stick_for_every_alpha():
    """docs/nano_experiments.md section 3: with a rigid contact every controller visits the same sticks,
    and the stick after the overshoot lasts (F_s(x) - alpha phi) / (ki |e|), PID being alpha = -1. So the
    times are linear in alpha, with the level F_s(x) of the law at the stuck position as the intercept."""
    base = get_preset("nano_stage")
    preset = replace(base, plant=replace(base.plant, friction=(ROUGH_NANO_LAW, None)))
    step = 0.98e-6                  # a start of the set of Sec. 3.5.4 whose first overshoot sticks outside the band
    sticks = {}
    for name, strategy, alpha in (("pid", "pid", None), ("0", "reset_pid", 0.0), ("0.8", "reset_pid", 0.8)):
        trace = simulate(build_scenario(preset, strategy, alpha=alpha, target=step, duration=80.0))
        error = trace.measured_load - step
        outside = (np.abs(error) > trace.scenario.band) & (trace.velocities[:, 0] == 0.0) & (error > 0.0)
        k = np.flatnonzero(outside)[0]                         # the first overshoot stick
        stop = k + np.flatnonzero(trace.velocities[k:, 0] != 0.0)[0]
        # the carriage reading it holds in the stick (the first sample may still be settling by a count)
        sticks[name] = (float(np.median(error[k:stop])), (stop - k) * trace.scenario.sample_time,
                        trace.positions[stop - 1, 0])
    errors = {e for e, _, _ in sticks.values()}
    assert len(errors) == 1 and 1.0e-8 < errors.pop() < 5.0e-8     # the same stick, outside the band
    e, _, motor_position = sticks["0"]
    level = friction_bounds(ROUGH_NANO_LAW, motor_position, 0.0)[0]
    ki = preset.gains("reset_pid")["ki"]
    # alpha = 0 starts the stick's integrator from zero force: F_s(x) / (ki e)
    assert sticks["0"][1] == pytest.approx(level / (ki * e), rel=0.01)
    # and the three durations lie on one line in alpha (PID at alpha = -1)
    slope = (sticks["0"][1] - sticks["0.8"][1]) / 0.8
    assert sticks["pid"][1] == pytest.approx(sticks["0"][1] + slope, rel=0.01)
    assert slope == pytest.approx(level / (ki * e), rel=0.05)     # phi at the stick is close to F_s


def _fig_3_8_settling_over_the_start_set(preset_name):
    """Settled-for-good times (s, inf if not within 120 s) of PID and reset PID (alpha 0, 0.3, 0.8, 1) over
    the start set of Sec. 3.5.4: steps of 1 um +- 4 % (5) times spindle orientations over 2 pi / 100 (3)."""
    import math
    from stage_control.closed_loop import MEASURED_LOAD, LoopSetup, controller_rows, run_lanes
    from stage_control.metrics import settling_time
    base = get_preset(preset_name)
    controllers = (("pid", None), ("reset_pid", 0.0), ("reset_pid", 0.3), ("reset_pid", 0.8), ("reset_pid", 1.0))
    rows = [controller_rows(build_scenario(base, s, alpha=a).controller, base.sample_time) for s, a in controllers]
    gains, flags = np.array([g for g, _ in rows]), np.array([f for _, f in rows])
    samples = int(round(120.0 / base.sample_time)) + 1
    lead = 5.0e-4                                   # m per spindle turn (App. D.1)
    times = []
    for step in np.linspace(0.96e-6, 1.04e-6, 5):
        for theta in np.linspace(0.0, 2.0 * math.pi / 100.0, 3, endpoint=False):
            laws = tuple(None if law is None else replace(
                law, ripple_phase=(law.ripple_phase + theta * lead / law.ripple_period) % (2.0 * math.pi))
                for law in base.plant.friction)
            preset = replace(base, plant=replace(base.plant, friction=laws))
            setup = LoopSetup.from_preset(preset, np.full(samples, step), np.zeros(samples))
            zeros = np.zeros((len(rows), preset.plant.dof))
            result = run_lanes(setup, gains, flags, zeros, zeros, np.zeros(len(rows)), record_every=10, workers=2)
            clock = np.arange(result.signals.shape[1]) * 10 * preset.sample_time
            settled = [settling_time(clock, result.signals[lane, :, MEASURED_LOAD] - step, 0.0, preset.band,
                                     preset.dwell) for lane in range(len(rows))]
            times.append([math.inf if t is None else t for t in settled])
    return np.array(times)


def test_the_fig_3_8_ranking_holds_in_the_median_over_the_start_set_nano_stage_fig38():
    """Issue 13: PID not settled in 120 s; alpha 0 > 0.3 > 0.8 > 1; alpha = 1 within 5-20 s; alpha = 0 at
    least 4 times slower; close to linear in alpha -- on the medians over 15 starts, not one lucky run."""
    times = _fig_3_8_settling_over_the_start_set("nano_stage_fig38")
    pid, a0, a03, a08, a1 = np.median(times, axis=0)
    assert np.isinf(pid)
    assert a0 > a03 > a08 > a1
    assert 5.0 <= a1 <= 20.0 and a0 >= 4.0 * a1
    alphas, medians = np.array([0.0, 0.3, 0.8, 1.0]), np.array([a0, a03, a08, a1])
    residual = medians - np.polyval(np.polyfit(alphas, medians, 1), alphas)
    assert 1.0 - residual @ residual / np.sum((medians - medians.mean()) ** 2) >= 0.9
    # a spread, not one start repeated: the starts do not all give the same times
    assert len({tuple(row) for row in times}) >= 5
