"""Damped reset (4.21) with Td1 chosen by a sweep, against plain reset PID (Sec. 4.6.2, Figs 4.13-4.15).

The sweep (lanes of the batch kernel) is checked against single runs of
:func:`simulate` at the points it picks, and the claims are asserted on those
single runs: plain reset PID is safe up to alpha = 0.2 and hunts above, damped
reset at the chosen Td1 is safe over a larger alpha range and settles faster; on
the thesis' step alone that gain is the damping's, over two step sizes the
chosen Td1 is one at which the resets do the work.
"""
from __future__ import annotations

import json

import pytest

from stage_control.cli.sweep import main as sweep_main
from stage_control.design.reset_sweep import NO_RESET_ETA1, ResetSweepSpec, sweep_reset_alpha
from stage_control.simulation import build_scenario, simulate

FLEX = "flexible_benchmark"
STEP = 5.0e-5
ALPHAS = (0.0, 0.2, 0.3, 0.8, 1.0)
TD1 = (0.005, 0.02)


@pytest.fixture(scope="module")
def sweep():
    return sweep_reset_alpha(ResetSweepSpec(FLEX, TD1, ALPHAS, STEP))


def single(strategy: str, alpha: float, td1: float | None = None, **extra):
    overrides = {"td_motor": td1} if td1 is not None else {}
    return simulate(build_scenario(FLEX, strategy, target=STEP, alpha=alpha, **overrides, **extra)).metrics()


def test_sweep_points_are_single_runs(sweep):
    """Every lane's settling time equals that of simulate() of the same controller, to the sample."""
    for curve in (sweep.plain, sweep.damped[1]):
        td1 = None if curve.strategy == "reset_pid" else curve.td1
        for point in curve.points[:3]:
            m = single(curve.strategy, point.alpha, td1)
            assert (m.settling_time_s, m.resets) == (point.settling_time_s, point.metrics[0].resets)


def test_plain_reset_is_safe_to_alpha_0_2_as_fig_4_14(sweep):
    assert sweep.plain.largest_safe_alpha == 0.2
    assert sweep.plain.best.alpha == 0.2
    above = single("reset_pid", 0.3)
    assert not above.settled and above.resets > 5


def test_chosen_td1_allows_a_larger_alpha_and_gains_over_plain_reset(sweep):
    chosen = sweep.chosen()
    assert chosen is not None and chosen.td1 == 0.005
    assert chosen.largest_safe_alpha == 1.0 > sweep.plain.largest_safe_alpha
    # independent single runs of the two best points
    plain = single("reset_pid", sweep.plain.best.alpha)
    damped = single("damped_reset", chosen.best.alpha, chosen.td1)
    assert plain.settled and damped.settled
    assert damped.settling_time_s == chosen.best.settling_time_s
    gain = plain.settling_time_s / damped.settling_time_s
    assert gain == pytest.approx(sweep.gain(chosen), rel=1e-12)
    assert gain > 5.0
    # every alpha settles at the chosen Td1, including the thesis' 0.8 and 1
    for alpha in (0.8, 1.0):
        assert single("damped_reset", alpha, chosen.td1).settled


def test_the_gain_at_the_chosen_td1_is_the_damping_not_the_reset(sweep):
    """The same loop with the jump set out of reach settles in the same time: no reset fires."""
    chosen = sweep.chosen()
    no_reset = single("damped_reset", 0.0, chosen.td1, eta1=NO_RESET_ETA1)
    assert no_reset.resets == 0
    assert no_reset.settling_time_s == chosen.without_reset.settling_time_s == chosen.best.settling_time_s


def test_preset_td1_shows_the_thesis_mechanism_shorter_sticks_with_larger_alpha(sweep):
    """At Td1 = 0.02 s resets do fire, settling shrinks with alpha, and 0.8 is safe (Fig. 4.15)."""
    curve = sweep.damped[1]
    times = {p.alpha: p.settling_time_s for p in curve.points}
    assert times[0.2] > times[0.3] > times[0.8]
    assert all(p.metrics[0].resets >= 2 for p in curve.points if p.alpha <= 0.8)
    assert curve.largest_safe_alpha == 0.8
    assert sweep.gain(curve) > 1.0


def test_cli_td1_mode_json_and_refusals(capsys):
    assert sweep_main(["--damped-reset-td1", "0.005", "--alpha-sweep", "0,0.2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["chosen_td1_s"] == 0.005 and out["plain_reset"]["largest_safe_alpha"] == 0.2
    for bad, field in ((["--damped-reset-td1", "0"], "--damped-reset-td1"),
                       (["--damped-reset-td1", "0.01", "--strategy", "pid"], "--strategy"),
                       (["--damped-reset-td1", "0.01", "--kc-min", "2000", "--kc-max", "3000"], "--kc-min")):
        with pytest.raises(SystemExit) as stop:
            sweep_main(bad)
        assert stop.value.code == 2
        assert field in capsys.readouterr().err


def test_spec_refuses_bad_fields():
    with pytest.raises(ValueError, match="alphas"):
        sweep_reset_alpha(ResetSweepSpec(FLEX, (0.01,), (0.5, 0.2)))
    with pytest.raises(ValueError, match="td1_values"):
        sweep_reset_alpha(ResetSweepSpec(FLEX, (-1.0,)))


def test_over_several_step_sizes_the_choice_needs_the_reset():
    """With the 3x step as well, Td1 = 0.005 s loses alpha = 1 and the sweep picks 0.015 s, safe to 1."""
    sweep = sweep_reset_alpha(ResetSweepSpec(FLEX, (0.005, 0.015), (0.0, 0.2, 0.3, 0.9, 1.0), STEP,
                                             step_scales=(1.0, 3.0)))
    assert sweep.targets == pytest.approx((STEP, 3.0 * STEP))
    light, chosen = sweep.damped
    assert light.largest_safe_alpha == 0.9
    assert sweep.chosen() is chosen and chosen.largest_safe_alpha == 1.0
    assert chosen.best.alpha == 0.9
    # independently: single runs at both step sizes
    big = 3.0 * STEP
    assert not simulate(build_scenario(FLEX, "damped_reset", target=big, alpha=1.0, td_motor=0.005)).metrics().settled
    times = [simulate(build_scenario(FLEX, "damped_reset", target=t, alpha=0.9, td_motor=0.015)).metrics()
             for t in (STEP, big)]
    assert all(m.settled and m.resets >= 1 for m in times)
    assert chosen.best.settling_time_s == max(m.settling_time_s for m in times)
    plain = [simulate(build_scenario(FLEX, "reset_pid", target=t, alpha=sweep.plain.best.alpha)).metrics()
             for t in (STEP, big)]
    gain = max(m.settling_time_s for m in plain) / chosen.best.settling_time_s
    assert gain == pytest.approx(sweep.gain(chosen), rel=1e-12) and gain > 3.0
