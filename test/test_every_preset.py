"""Every strategy on every shipped preset that offers it: what its default move does, in
process, and the same loop through the nodes.

In process, each pair's default move (the preset's start, target, band and run length) ends as
the README's table "What each strategy does on each preset" says: it settles, it sticks off the
target (PD), it limit-cycles, it is in position but leaves the band again, or it has not settled
by the end of the run.  Through the nodes, one lockstep stage per preset runs its strategies in
turn, each from the preset's start as on a fresh stage, until just past the move's first reset or
switch (if that comes within 5,000 samples); each move's result equals the in-process loop over the same stage time: code, settling
time or final error, resets, switches.
"""
from __future__ import annotations

import dataclasses
import functools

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
#: samples a move through the nodes runs: past its first reset or switch when that comes within
#: FIRST_EVENT_WITHIN samples of the start (a 10 kHz preset's first jumps at 0.7 s would hold the
#: stage's one core for half a minute), or in all
PAST_FIRST_EVENT, FIRST_EVENT_WITHIN, WITHOUT_EVENT = 50, 5000, 200
#: the shortest goal the controller takes (s): the PD move that clears the integral term before each
SHORTEST_GOAL_S = 1.0e-3


def test_the_table_names_every_strategy_of_every_preset():
    assert {(p, s) for p, s in PAIRS} == {(name, strategy) for name, preset in PRESETS.items()
                                          for strategy in preset.strategy_gains if strategy != "common"}


@functools.lru_cache(maxsize=None)
def default_move(preset: str, strategy: str):
    """The in-process trace of the pair's default move (both tests use it)."""
    return simulate(build_scenario(preset, strategy))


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
    trace = default_move(preset, strategy)
    metrics = trace.metrics()
    assert outcome(trace) == OUTCOME[preset][strategy], metrics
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


@pytest.mark.parametrize("preset", OUTCOME)
def test_every_strategy_runs_through_the_nodes_as_in_process(preset, tmp_path):
    """One stage per preset, each strategy from the start of a fresh one: before each move a
    shortest PD move (the next move's new controller takes its integral term, zero, as the
    carried-over one) and ``plant/reset`` (the plant at the preset's start, at rest, relaxed)."""
    from std_srvs.srv import Trigger
    from stage_control.nodes.client import StageClient
    mark = domains_held()
    domain = fresh_domain()
    process = start_composed(domain, config=_setup(preset, tmp_path))
    probe = RosProbe(domain, "every_preset_probe")
    results, first_events = {}, {}
    try:
        client = StageClient(probe.node, executor=probe.executor)
        plant_reset = probe.node.create_client(Trigger, f"/stage/{interface.PLANT_RESET}")
        assert client.wait_for_server(60.0), f"the {preset} stage did not come up"
        for strategy in OUTCOME[preset]:
            scenario = build_scenario(preset, strategy)
            events = default_move(preset, strategy).events
            first = events[0].time if events else None
            if first is not None and first < FIRST_EVENT_WITHIN * scenario.sample_time:
                first_events[strategy] = first
                duration = first + PAST_FIRST_EVENT * scenario.sample_time
            else:
                first_events[strategy] = None
                duration = WITHOUT_EVENT * scenario.sample_time
            clearing = client.request_move(scenario.target, strategy="pd", goal_timeout=SHORTEST_GOAL_S)
            assert clearing.accepted and client.wait_result(clearing.goal_id, 30.0) is not None, clearing.reason
            assert probe.call(plant_reset, Trigger.Request(), 10.0).success
            answer = client.request_move(scenario.target, **scenario.controller.as_dict(), band=scenario.band,
                                         dwell=scenario.dwell, reference="step", goal_timeout=duration)
            assert answer.accepted, (strategy, answer.reason)
            results[strategy] = (scenario, client.wait_result(answer.goal_id, 120.0))
    finally:
        probe.close()
        stop(process)
        release_domains(mark)
    for strategy, (scenario, result) in results.items():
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
        if first_events[strategy] is not None and first_events[strategy] <= elapsed:
            assert result["resets"] + result["switches"] > 0, strategy   # the run held its first jump
