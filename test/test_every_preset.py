"""Every strategy on every shipped preset that offers it: what its default move does, in
process, and the same loop through the nodes.

In process, each pair's default move (the preset's start, target, band and run length) ends as
the README's table "What each strategy does on each preset" says: it settles, it sticks off the
target (PD), it limit-cycles, it is in position but leaves the band again, or it has not settled
by the end of the run.  Through the nodes, each pair runs on a freshly brought-up lockstep stage
(one composed process each, all of a preset's strategies side by side) until just past its first
reset or switch; the move's result equals the in-process loop over the same stage time: code,
settling time or final error, resets, switches.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ros_helpers import RosProbe, domains_held, fresh_domain, release_domains, start_composed, stop_all
from stage_control import interface
from stage_control.simulation import build_scenario, simulate
from stage_sim.presets import PRESETS

SETTLES, STICKS, LIMIT_CYCLE, LEAVES_BAND, NOT_YET = (
    "settles", "sticks off target", "limit cycle", "in position, leaves the band", "not settled")

#: the outcome of each preset's default move per strategy (README, "What each strategy does")
OUTCOME = {
    "single_mass": {"pd": STICKS, "pid": NOT_YET, "reset_pid": SETTLES},
    "single_mass_stribeck": {"pd": STICKS, "pid": LIMIT_CYCLE, "reset_pid": LIMIT_CYCLE},
    "flexible_benchmark": {"pd": STICKS, "pid": SETTLES, "reset_pid": SETTLES, "damped_reset": SETTLES,
                           "switched": SETTLES, "ic_pid": SETTLES},
    "nano_stage": {"pd": STICKS, "pid": LIMIT_CYCLE, "reset_pid": SETTLES, "damped_reset": SETTLES,
                   "switched": SETTLES},
    "nano_stage_fig38": {"pd": STICKS, "pid": SETTLES, "reset_pid": SETTLES, "damped_reset": SETTLES,
                         "switched": SETTLES},
    "nano_stage_presliding_reference": {"pd": STICKS, "pid": SETTLES, "reset_pid": SETTLES,
                                        "damped_reset": SETTLES, "switched": LEAVES_BAND,
                                        "presliding_reset": SETTLES},
    "nano_stage_presliding": {"pd": STICKS, "pid": SETTLES, "reset_pid": SETTLES, "damped_reset": SETTLES,
                              "switched": SETTLES, "presliding_reset": SETTLES},
}
PAIRS = [(preset, strategy) for preset, strategies in OUTCOME.items() for strategy in strategies]
#: stage seconds a move through the nodes runs past its first reset or switch (or in all, without one)
PAST_FIRST_EVENT_S = 0.05
WITHOUT_EVENTS_S = 0.2


def test_the_table_names_every_strategy_of_every_preset():
    assert {(p, s) for p, s in PAIRS} == {(name, strategy) for name, preset in PRESETS.items()
                                          for strategy in preset.strategy_gains if strategy != "common"}


def outcome(trace) -> str:
    """What a default move did by the end of its run, in the table's words."""
    metrics = trace.metrics()
    if metrics.settled:
        return SETTLES
    if metrics.limit_cycle:
        return LIMIT_CYCLE
    if metrics.in_position_s is not None:
        return LEAVES_BAND
    last = trace.time >= trace.time[-1] - 0.1
    at_rest = np.ptp(trace.positions[last], axis=0).max() == 0.0
    if at_rest and trace.scenario.controller.strategy == "pd":
        return STICKS
    return NOT_YET


@pytest.mark.parametrize("preset, strategy", PAIRS, ids=[f"{p}-{s}" for p, s in PAIRS])
def test_the_default_move_ends_as_the_table_says(preset, strategy):
    trace = simulate(build_scenario(preset, strategy))
    metrics = trace.metrics()
    assert outcome(trace) == OUTCOME[preset][strategy], metrics
    if OUTCOME[preset][strategy] == STICKS:
        # PD's rest point: outside the band, the stage held by friction with the PD force on it
        assert abs(metrics.final_error_m) > metrics.band_m
    if strategy in ("reset_pid", "damped_reset", "presliding_reset") and OUTCOME[preset][strategy] == SETTLES:
        assert metrics.resets > 0 or strategy == "damped_reset" or preset == "nano_stage_fig38"


def _first_event_time(scenario) -> float | None:
    """Stage time (s) of the default move's first reset or switch, in process."""
    events = simulate(scenario).events
    return events[0].time if events else None


def _setup(preset: str, folder) -> str:
    """A parameter file of ``preset``'s lockstep stage with the preset's defaults and nothing else
    (not every preset has a shipped setup; the move asks for every controller setting)."""
    lines = []
    for node in (interface.PLANT_NODE, interface.MOTOR_ENCODER_NODE, interface.CARRIAGE_ENCODER_NODE,
                 interface.CONTROLLER_NODE):
        mode = "\n    mode: lockstep" if node in (interface.PLANT_NODE, interface.CONTROLLER_NODE) else ""
        lines.append(f"/**/{node}:\n  ros__parameters:\n    preset: {preset}{mode}\n")
    path = folder / f"{preset}.yaml"
    path.write_text("".join(lines))
    return str(path)


@pytest.mark.parametrize("preset", OUTCOME)
def test_every_strategy_runs_through_the_nodes_as_in_process(preset, tmp_path):
    setup = _setup(preset, tmp_path)
    strategies = list(OUTCOME[preset])
    scenarios = {s: build_scenario(preset, s) for s in strategies}
    first_events = {s: _first_event_time(scenarios[s]) for s in strategies}
    # stage seconds of each move through the nodes: just past its first event
    durations = {s: WITHOUT_EVENTS_S if first_events[s] is None else first_events[s] + PAST_FIRST_EVENT_S
                 for s in strategies}
    mark = domains_held()
    stages = {}
    try:
        for strategy in strategies:     # every stage starts before the first is waited for
            domain = fresh_domain()
            stages[strategy] = [domain, start_composed(domain, config=setup), None, None]
        from stage_control.nodes.client import StageClient
        for strategy, stage in stages.items():
            stage[2] = RosProbe(stage[0], f"every_preset_{strategy}")
            stage[3] = StageClient(stage[2].node, executor=stage[2].executor)
        answers = {}
        for strategy, (_, _, _, client) in stages.items():
            scenario = scenarios[strategy]
            assert client.wait_for_server(60.0), f"{preset}: the {strategy} stage did not come up"
            answers[strategy] = client.request_move(
                scenario.target, **scenario.controller.as_dict(), band=scenario.band, dwell=scenario.dwell,
                reference="step", goal_timeout=durations[strategy])
            assert answers[strategy].accepted, (strategy, answers[strategy].reason)
        results = {s: stages[s][3].wait_result(answers[s].goal_id, 120.0) for s in strategies}
    finally:
        for _, _, probe, _ in stages.values():
            if probe is not None:
                probe.close()
        stop_all({strategy: stage[1] for strategy, stage in stages.items()})
        release_domains(mark)
    for strategy in strategies:
        result = results[strategy]
        assert result is not None, (preset, strategy)
        assert result["strategy"] == strategy
        # lockstep runs the in-process loop: a fresh stage starts the goal at stage time 0
        trace = simulate(dataclasses.replace(scenarios[strategy], duration=result["end_time_s"]))
        expected = trace.metrics()
        code = interface.SUCCEEDED if expected.in_position_s is not None else interface.TIMEOUT
        assert result["code"] == code, (strategy, result)
        if code == interface.SUCCEEDED:
            assert result["settling_time_s"] == pytest.approx(expected.settling_time_s, abs=1e-9), strategy
        assert result["final_error_m"] == pytest.approx(expected.final_error_m, abs=1e-15), strategy
        assert result["resets"] == expected.resets, strategy
        assert result["switches"] == expected.switches, strategy
        if first_events[strategy] is not None and first_events[strategy] <= result["end_time_s"]:
            assert result["resets"] + result["switches"] > 0, strategy   # the run held its first jump
