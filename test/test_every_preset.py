"""Every strategy on every shipped preset that offers it: what its default move does, in
process, and the same loop through the nodes.

In process, each pair's default move (the preset's start, target, band and run length) ends as
the kind of outcome README's table "What each strategy does on each preset" gives it: it settles,
it sticks off the target (PD), it limit-cycles, it is in position but leaves the band again, or it
has not settled by the end of the run.  Through the nodes, one lockstep stage per preset runs its
strategies in turn, each from the preset's start as on a fresh stage: to its SUCCEEDED result
where the default move is in position within SETTLE_WITHIN samples, else just past its first reset
or switch where that comes within FIRST_EVENT_WITHIN samples, else for WITHOUT_EVENT samples.
Each move's result equals the in-process loop over the same stage time: code, final error,
resets, switches, and the settling time of a SUCCEEDED move.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import numpy as np
import pytest

from ros_helpers import RosProbe, domains_held, fresh_domain, release_domains, start_composed, stop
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
#: samples a move through the nodes runs (see the module docstring): the benchmark's first jumps at
#: 0.7 s of 10 kHz would hold a core for half a minute in a full run, beside the 10 kHz servo tests
SETTLE_WITHIN, FIRST_EVENT_WITHIN, PAST_FIRST_EVENT, WITHOUT_EVENT = 2000, 5000, 50, 200
#: the move before each pair's: the shortest goal the controller takes (s), PD (no integral term) with
#: a stick time no pair uses, so that the pair's move builds a new controller that carries PD's zero
CLEARING = {"strategy": "pd", "goal_timeout": 1.0e-3, "stick_time": 0.5}
#: a stage is at rest when it has not moved over this last part of the run (s)
AT_REST_WINDOW_S = 0.1


def test_the_table_names_every_strategy_of_every_preset():
    assert {(p, s) for p, s in PAIRS} == {(name, strategy) for name, preset in PRESETS.items()
                                          for strategy in preset.strategy_gains if strategy != "common"}


class DefaultMove(NamedTuple):
    """What the tests need of a pair's default move in process (its trace is not kept)."""

    outcome: str
    metrics: object
    first_event_s: float | None


@functools.lru_cache(maxsize=None)
def default_move(preset: str, strategy: str) -> DefaultMove:
    """The pair's default move, in process (both tests use it)."""
    trace = simulate(build_scenario(preset, strategy))
    return DefaultMove(outcome(trace), trace.metrics(), trace.events[0].time if trace.events else None)


def outcome(trace) -> str:
    """What a default move did by the end of its run, in the table's words."""
    metrics = trace.metrics()
    if metrics.settled:
        return SETTLES
    if metrics.limit_cycle:
        return LIMIT_CYCLE
    if metrics.in_position_s is not None:
        return LEAVES_BAND
    last = trace.time >= trace.time[-1] - AT_REST_WINDOW_S
    at_rest = np.ptp(trace.positions[last], axis=0).max() == 0.0
    if at_rest and trace.scenario.controller.strategy == "pd":
        return STICKS
    return NOT_YET


@pytest.mark.parametrize("preset, strategy", PAIRS, ids=[f"{p}-{s}" for p, s in PAIRS])
def test_the_default_move_ends_as_the_table_says(preset, strategy):
    move = default_move(preset, strategy)
    metrics = move.metrics
    assert move.outcome == OUTCOME[preset][strategy], metrics
    if OUTCOME[preset][strategy] == STICKS:
        # PD's rest point: outside the band, the stage held by friction with the PD force on it
        assert abs(metrics.final_error_m) > metrics.band_m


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


def _plan(preset: str, strategy: str) -> tuple:
    """``(scenario, goal_timeout s, expected code or None, first jump s or None)`` of a pair's
    move through the nodes (see the module docstring)."""
    scenario = build_scenario(preset, strategy)
    move = default_move(preset, strategy)
    sample = scenario.sample_time
    if move.metrics.in_position_s is not None and \
            move.metrics.in_position_s + scenario.dwell < SETTLE_WITHIN * sample:
        first = move.first_event_s if move.first_event_s is not None and \
            move.first_event_s < move.metrics.in_position_s else None
        return scenario, move.metrics.in_position_s + scenario.dwell + PAST_FIRST_EVENT * sample, \
            interface.SUCCEEDED, first
    if move.first_event_s is not None and move.first_event_s < FIRST_EVENT_WITHIN * sample:
        return scenario, move.first_event_s + PAST_FIRST_EVENT * sample, None, move.first_event_s
    return scenario, WITHOUT_EVENT * sample, None, None


@pytest.mark.parametrize("preset", OUTCOME)
def test_every_strategy_runs_through_the_nodes_as_in_process(preset, tmp_path):
    """One stage per preset, each strategy from the start of a fresh one: before each move the
    CLEARING PD move and ``plant/reset`` (the plant at the preset's start, at rest, relaxed)."""
    from std_srvs.srv import Trigger
    from stage_control.nodes.client import StageClient
    plans = {strategy: _plan(preset, strategy) for strategy in OUTCOME[preset]}
    mark = domains_held()
    domain = fresh_domain()
    process = start_composed(domain, config=_setup(preset, tmp_path))
    probe = RosProbe(domain, "every_preset_probe")
    results = {}
    try:
        client = StageClient(probe.node, executor=probe.executor)
        plant_reset = probe.node.create_client(Trigger, f"/stage/{interface.PLANT_RESET}")
        assert client.wait_for_server(60.0), f"the {preset} stage did not come up"
        for strategy, (scenario, timeout, _, _) in plans.items():
            assert scenario.controller.stick_time != CLEARING["stick_time"]
            clearing = client.request_move(scenario.target, **CLEARING)
            assert clearing.accepted and client.wait_result(clearing.goal_id, 30.0) is not None, clearing.reason
            answer = probe.call(plant_reset, Trigger.Request(), 10.0)
            assert answer is not None and answer.success, answer
            move = client.request_move(scenario.target, **scenario.controller.as_dict(), band=scenario.band,
                                       dwell=scenario.dwell, reference="step", goal_timeout=timeout)
            assert move.accepted, (strategy, move.reason)
            results[strategy] = client.wait_result(move.goal_id, 120.0)
    finally:
        probe.close()
        stop(process)
        release_domains(mark)
    for strategy, result in results.items():
        scenario, _, code, first_event = plans[strategy]
        assert result is not None, (preset, strategy)
        assert result["strategy"] == strategy
        # lockstep runs the in-process loop, whatever the stage time the move starts at
        elapsed = result["end_time_s"] - result["start_time_s"]
        expected = simulate(dataclasses.replace(scenario, duration=elapsed)).metrics()
        assert result["final_error_m"] == pytest.approx(expected.final_error_m, abs=1e-15), strategy
        assert result["resets"] == expected.resets, strategy
        assert result["switches"] == expected.switches, strategy
        # in position for the dwell ends a move SUCCEEDED (the dwell's last sample is the end's)
        held = simulate(dataclasses.replace(scenario, duration=elapsed + scenario.sample_time)).metrics()
        if held.in_position_s is not None:
            assert result["code"] == interface.SUCCEEDED, (strategy, result)
            assert result["settling_time_s"] == pytest.approx(held.in_position_s, abs=1e-9), strategy
        else:
            assert result["code"] == interface.TIMEOUT, (strategy, result)
        if code is not None:
            assert result["code"] == code, (strategy, result)        # the move it was planned as
        if first_event is not None:
            assert result["resets"] + result["switches"] > 0, strategy   # the run held its first jump
