"""The lockstep plant's move bookkeeping (stage_control.nodes.move_gate): which samples take commands."""
from __future__ import annotations

from hypothesis import given, settings, strategies as st

from stage_control.nodes.move_gate import EARLY_RESULTS_KEPT, GOAL_START_WINDOW, MoveGate

TS = 1e-3


def _goal(goal_id, start_sample, watch_s=0.0):
    return {"goal_id": goal_id, "start_time_s": start_sample * TS, "band_watch_s": watch_s}


def _result(goal_id, start_sample, end_sample, code="SUCCEEDED"):
    return {"goal_id": goal_id, "start_time_s": start_sample * TS, "end_time_s": end_sample * TS,
            "code": code}


def test_a_move_takes_commands_from_its_announcement_to_its_last_sample():
    gate = MoveGate(TS)
    assert not gate.takes_command(0)
    assert gate.announced(_goal(1, 0), 0) == ""
    assert gate.running and gate.takes_command(500)
    assert gate.ended(_result(1, 0, 400), current_sample=400) == ""
    assert not gate.running and gate.takes_command(400) and not gate.takes_command(401)


def test_the_band_watch_keeps_taking_commands_after_a_move_in_position_only():
    gate = MoveGate(TS)
    gate.announced(_goal(1, 0, watch_s=0.5), 0)
    gate.ended(_result(1, 0, 100), 100)
    assert gate.takes_command(600) and not gate.takes_command(601)
    gate.announced(_goal(2, 700, watch_s=0.5), 700)
    gate.ended(_result(2, 700, 800, code="TIMEOUT"), 800)
    assert gate.takes_command(800) and not gate.takes_command(801)


def test_a_result_before_its_announcement_closes_the_move_when_it_is_announced():
    gate = MoveGate(TS)
    gate.ended(_result(3, 10, 20), 20)
    assert not gate.running
    gate.announced(_goal(3, 10), 10)
    assert not gate.running and gate.last_end_sample == 20


def test_a_result_for_a_goal_id_not_yet_announced_does_not_close_the_later_goal():
    gate = MoveGate(TS)
    # forged or stale: same goal id, no start time or another start time
    assert gate.ended({"goal_id": 7, "end_time_s": 1.0, "code": "SUCCEEDED"}, 5) == ""
    assert gate.ended(_result(7, 0, 1), 5) == ""
    gate.announced(_goal(7, 5), 5)
    assert gate.running


def test_a_restarted_controller_counts_from_one_again():
    gate = MoveGate(TS)
    for goal_id, start in ((1, 0), (2, 100)):
        gate.announced(_goal(goal_id, start), start)
        gate.ended(_result(goal_id, start, start + 50), start + 50)
    gate.announced(_goal(1, 300), 300)    # the new controller's goal 1
    assert gate.running


def test_a_result_never_opens_samples_past_the_plant():
    gate = MoveGate(TS)
    gate.announced(_goal(1, 0), 0)
    gate.ended(_result(1, 0, 10_000), current_sample=50)
    assert not gate.takes_command(51)


def test_malformed_messages_are_refused_with_the_field():
    gate = MoveGate(TS)
    assert "goal_id" in gate.announced({"goal_id": True, "start_time_s": 0.0}, 0)
    assert "start_time_s" in gate.announced({"goal_id": 1, "start_time_s": float("nan")}, 0)
    assert "band_watch_s" in gate.announced({"goal_id": 1, "start_time_s": 0.0, "band_watch_s": 1e9}, 0)
    assert "end_time_s" in gate.ended({"goal_id": 1, "end_time_s": "soon"}, 0)
    assert not gate.running


def test_a_goal_must_start_within_a_few_samples_of_the_plant():
    """A forged goal that starts a million seconds away (issue 22) would hold the gate open."""
    gate = MoveGate(TS)
    assert "start_time_s" in gate.announced(_goal(900, 10**9), current_sample=0)
    assert "start_time_s" in gate.announced(_goal(901, 0), current_sample=GOAL_START_WINDOW + 1)
    assert not gate.running and not gate.takes_command(0)
    assert gate.announced(_goal(902, 500), current_sample=500 + GOAL_START_WINDOW) == ""
    assert gate.running


def test_early_results_are_bounded():
    gate = MoveGate(TS)
    for goal_id in range(1, EARLY_RESULTS_KEPT + 10):
        gate.ended(_result(goal_id, goal_id, goal_id), goal_id)
    gate.announced(_goal(1, 1), 1)   # its early result was forgotten: it runs until a result comes
    assert gate.running
    gate.announced(_goal(EARLY_RESULTS_KEPT + 9, EARLY_RESULTS_KEPT + 9), EARLY_RESULTS_KEPT + 9)
    assert gate.running   # goal 1 still open, the newest early result was kept
    gate.ended(_result(1, 1, 2), 10_000)
    assert not gate.running


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(1, 5), min_size=1, max_size=8), st.randoms(use_true_random=False),
       st.lists(st.tuples(st.integers(1, 5), st.integers(0, 2000)), max_size=5))
def test_any_delivery_order_ends_with_every_finished_move_closed(ids, random, junk):
    """Moves one after another (ids may repeat, as after restarts); each one's announcement
    and result in any order relative to each other, with junk results about: once every
    message of a move is in, the move no longer runs, and one that is announced but not
    ended keeps running."""
    gate = MoveGate(TS)
    messages = []
    for index, goal_id in enumerate(ids):
        start = 10_000 + 100 * index
        pair = [("goal", _goal(goal_id, start)), ("result", _result(goal_id, start, start + 50))]
        random.shuffle(pair)
        messages += pair
    for goal_id, start in junk:   # start times that no real move has
        messages.insert(random.randrange(len(messages) + 1),
                        ("result", _result(goal_id, start, start + 1)))
    for kind, payload in messages:
        if kind == "goal":
            gate.announced(payload, round(payload["start_time_s"] / TS))
        else:
            gate.ended(payload, 10**9)
    assert not gate.running
    gate.announced(_goal(ids[0], 10**6), 10**6)
    for goal_id, start in junk:
        gate.ended(_result(goal_id, start, start + 1), 10**9)
    assert gate.running
