"""The controller node in servo mode, fed records by hand (no target, no timing): what it sends the
loop on a move, and its goal bookkeeping from the records (announcement, result, faults both ways).

The loop is a stand-in that keeps what the node sends it; the records are rows of
``interface.SERVO_RECORD_FIELDS`` as the servo loop writes them.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import example, given, settings, strategies as st

from stage_control import interface
from stage_control.servo import (
    R_CARRIAGE, R_DERIVATIVE, R_EVENT, R_EVENT_VALUES, R_FAULT, R_FORCE, R_INTEGRAL, R_MODE,
    R_MOTOR, R_PROPORTIONAL, R_REFERENCE, R_REFERENCE_VELOCITY, R_SATURATED, R_SEQUENCE, R_TIME,
    RECORD_FIELDS, ReferenceProgram)

TS = 1.0e-4
START_S = 3.0   # target time of the first record (s)


class Loop:
    """What the node sends the servo loop, and the status it reports."""

    def __init__(self) -> None:
        self.laws, self.programs, self.trips, self.clears = [], [], [], []
        self.report = {"faults": 0, "fault": ""}
        self.alive = True
        self.behind = 0     # records written that no drain has taken

    def waiting(self):
        return self.behind

    def set_law(self, law):
        self.laws.append(law)

    def set_program(self, program):
        self.programs.append(program)

    def trip(self, reason):
        self.trips.append(reason)

    def clear(self, law):
        self.clears.append(law)

    def status(self):
        return dict(self.report)


class Published(list):
    def publish(self, message):
        self.append(json.loads(message.data))


@pytest.fixture()
def node(request):
    """The controller node in servo mode on a fake loop; ``request.param``: more ``-p`` arguments."""
    import rclpy
    from stage_control.nodes import in_process
    rclpy.init(args=["test", "--ros-args", "-p", "mode:=realtime", "-p", f"sample_time:={TS}",
                     "-p", "use_sim_time:=false", "-p", "strategy:=reset_pid",
                     *getattr(request, "param", ())])
    loop = Loop()
    started = []
    port = in_process.ServoPort(lambda law, program: started.append((law, program)) or loop, 10)
    in_process.offer_servo(port)
    from stage_control.nodes.controller_node import ControllerNode
    node = ControllerNode()
    node.goal_publisher, node.result_publisher = Published(), Published()
    try:
        yield node, loop, port.readers[0], started
    finally:
        in_process.withdraw_servo(port)
        node.destroy_node()
        rclpy.shutdown()


def test_a_destroyed_node_does_not_take_a_servo_loop_offered_later():
    """A realtime controller waits for a servo loop; destroyed before one is offered, it must not
    be handed the loop (the process's next controller is)."""
    import rclpy
    from stage_control.nodes import in_process
    from stage_control.nodes.controller_node import ControllerNode
    rclpy.init(args=["test", "--ros-args", "-p", "mode:=realtime", "-p", f"sample_time:={TS}",
                     "-p", "use_sim_time:=false"])
    started = []
    port = in_process.ServoPort(lambda law, program: started.append(law) or Loop(), 10)
    try:
        ControllerNode().destroy_node()
        in_process.offer_servo(port)
        assert started == []
    finally:
        in_process.withdraw_servo(port)
        rclpy.shutdown()


def _rows(first: int, count: int, carriage, reference=None) -> np.ndarray:
    rows = np.zeros((count, len(RECORD_FIELDS)))
    k = np.arange(first, first + count)
    rows[:, R_SEQUENCE] = k
    rows[:, R_TIME] = k * TS
    rows[:, R_CARRIAGE] = rows[:, R_MOTOR] = carriage(k) if callable(carriage) else carriage
    rows[:, R_REFERENCE] = rows[:, R_CARRIAGE] if reference is None else reference
    return rows


def _move(node, setpoint: float, **settings):
    from rclpy.parameter import Parameter
    return node.set_parameters_atomically(
        [Parameter("setpoint", value=setpoint)] + [Parameter(n, value=v) for n, v in settings.items()])


def _moved(node, loop, reader, setpoint: float, carriage: float = 0.0, **settings) -> int:
    """Ten records at rest, then a move to ``setpoint``, then records at ``carriage`` (m) up to
    five samples into the move's program; the program's first sample."""
    first = round(START_S / TS)
    reader(_rows(first, 10, 0.0))
    assert _move(node, setpoint, **settings).successful
    k0 = loop.programs[-1].first
    reader(_rows(first + 10, k0 - first - 10 + 5, carriage))
    return k0


def test_a_move_sends_law_and_program_and_its_records_end_it_in_position(node):
    node, loop, reader, started = node
    assert len(started) == 1, "the controller starts the loop with its law"
    assert not _move(node, 1.0e-6).successful, "no move before the loop's first sample"
    first = round(START_S / TS)
    reader(_rows(first, 100, 0.0))
    answer = _move(node, 1.0e-6, dwell=0.01)
    assert answer.successful, answer.reason
    program = loop.programs[-1]
    lead = round(0.1 / TS)   # SERVO_START_LEAD_S
    assert program.first == first + 99 + lead and len(loop.laws) == 1
    assert node.goal_publisher == [], "announced with the program's first sample, not before"
    k0 = program.first
    reader(_rows(first + 100, k0 - first - 100, 0.0))
    reference = lambda k: np.array([program.at(int(i))[0] for i in k])   # noqa: E731
    end = k0 + len(program.positions) + round(0.05 / TS)
    reader(_rows(k0, end - k0, reference))
    assert [g["goal_id"] for g in node.goal_publisher] == [1]
    assert node.goal_publisher[0]["start_time_s"] == pytest.approx(k0 * TS)
    assert [r["code"] for r in node.result_publisher] == [interface.SUCCEEDED], node.result_publisher


def test_a_move_asked_while_the_drain_is_behind_starts_its_lead_after_the_loops_newest_sample(node):
    """The drain 1500 samples (0.15 s) behind the loop, more than the lead: counted from the
    newest drained record, the program would reach the loop after its first sample."""
    node, loop, reader, _ = node
    first = round(START_S / TS)
    reader(_rows(first, 100, 0.0))
    loop.behind = 1500
    assert _move(node, 1.0e-6, dwell=0.01).successful
    assert loop.programs[-1].first == first + 99 + 1500 + round(0.1 / TS)


@pytest.mark.parametrize("node", [("-p", "excursion_limit:=1.0e-4")], indirect=True)
def test_records_far_beyond_the_move_trip_the_loop_with_the_excursion_fault(node):
    node, loop, reader, _ = node
    k0 = _moved(node, loop, reader, 1.0e-6)
    reader(_rows(k0 + 5, 3, 1.0e-6 + 9.0e-5))   # 90 um past the 0-1 um span: inside the limit
    assert loop.trips == [] and node.result_publisher == []
    reader(_rows(k0 + 8, 1, 6.0e-4))              # 0.6 mm: well inside the travel, beyond the move
    assert len(loop.trips) == 1 and loop.trips[0].startswith(
        "carriage reading 0.0006 m more than excursion_limit 0.0001 m outside [0, 1e-06] m"), loop.trips
    assert [r["code"] for r in node.result_publisher] == [interface.FAULT]
    # cleared, the hold covers where the carriage stopped, and so does the next move's span
    from std_srvs.srv import Trigger
    assert node._on_cancel(Trigger.Request(), Trigger.Response()).success and node.faulted == ""
    assert _move(node, 2.0e-6).successful
    k1 = loop.programs[-1].first
    reader(_rows(k0 + 9, k1 - k0 - 9 + 10, 6.0e-4))
    assert len(loop.trips) == 1 and [g["goal_id"] for g in node.goal_publisher][-1] == 2


@pytest.mark.parametrize("node", [("-p", "excursion_limit:=1.0e-4")], indirect=True)
def test_a_step_preempted_on_the_way_keeps_the_carriage_inside_the_new_span(node):
    """The new move's reference starts at the old step's setpoint (2 mm) and ends at 1.5 mm;
    the carriage, 1 mm on its way, is covered by the new span (it holds the old one too)."""
    node, loop, reader, _ = node
    k0 = _moved(node, loop, reader, 2.0e-3, 1.0e-3, reference="step", goal_timeout=100.0)
    assert _move(node, 1.5e-3, reference="step", goal_timeout=100.0).successful
    k1 = loop.programs[-1].first
    reader(_rows(k0 + 5, k1 - k0 - 5 + 10, 1.0e-3))
    assert loop.trips == [] and [g["goal_id"] for g in node.goal_publisher] == [1, 2]
    assert node.guarded.monitor.move_span == (0.0, 2.0e-3)


def test_a_divergence_in_the_records_trips_the_loop_and_a_loop_fault_ends_the_goal(node):
    node, loop, reader, _ = node
    k0 = _moved(node, loop, reader, 1.0e-6)
    reader(_rows(k0 + 5, 1, 0.5))   # far outside the travel: the monitor's fault
    assert loop.trips and "outside the travel" in loop.trips[0]
    assert [r["code"] for r in node.result_publisher] == [interface.FAULT]
    assert not _move(node, 1.0e-6).successful, "refused while faulted"
    # move/cancel clears both sides; the loop's fault rows of before are its tail, not a new fault
    from std_srvs.srv import Trigger
    response = node._on_cancel(Trigger.Request(), Trigger.Response())
    assert response.success and len(loop.clears) == 1
    tail = _rows(k0 + 6, 5, 0.0)
    tail[:, R_FAULT] = 1.0
    loop.report = {"faults": 1, "fault": loop.trips[0]}
    reader(tail)
    assert node.faulted == ""
    # a fault the loop reports after that one is new: the node faults and the goal ends FAULT
    assert _move(node, 2.0e-6).successful
    k1 = loop.programs[-1].first
    reader(_rows(k0 + 11, k1 - k0 - 11 + 1, 0.0))
    silent = _rows(k1 + 1, 3, 0.0)
    silent[:, R_FAULT] = 1.0
    loop.report = {"faults": 2, "fault": "carriage encoder silent"}
    reader(silent)
    assert node.faulted == "carriage encoder silent"
    assert [r["code"] for r in node.result_publisher][-1] == interface.FAULT


# -- the block path of the records against the per-record path ---------------------------------
BLOCK_TS = 1.0e-3   # 100 samples of SERVO_START_LEAD_S, so a script's moves start soon
BAND = 2.0e-6
#: a segment's carriage reading, relative to the target (m)
LEVELS = {"in": 0.0, "edge": 0.9 * BAND, "low": -0.5 * BAND, "out": 1.5 * BAND, "under": -3 * BAND,
          "far": 5.0e-5}
#: what may go wrong at one record of a segment: a reading or the command the monitor faults,
#: a fault record of a fault the loop reports (new) or of one already cleared (tail)
TROUBLES = ("nan", "inf", "outside", "motor_outside", "command", "new", "tail")
segments = st.tuples(
    st.integers(1, 100), st.sampled_from(["in"] * 4 + ["edge", "low", "out", "under"] * 2 + ["far"]),
    st.sampled_from(["same"] * 4 + ["none"]),   # the motor reading: the carriage's, or none
    st.sampled_from([0] * 6 + [2, 4, 100]),    # its first records saturated
    st.sampled_from([0] * 6 + [1, 2]),   # an event (reset, switch) ...
    st.sampled_from([""] * 42 + list(TROUBLES)),   # ... or trouble ...
    st.integers(0, 99),   # ... at this record of the segment (if it has as many)
    st.sampled_from([0.0, 1.0, -40.0]))   # command (N)
rows_steps = st.tuples(st.lists(segments, min_size=1, max_size=10),
                       st.lists(st.integers(1, 150), min_size=1, max_size=5))   # block sizes
moves = st.tuples(st.just("move"), st.sampled_from([1.0e-6, -2.0e-6, 2.0e-5]),
                  st.sampled_from(["step", "fourth_order"]), st.sampled_from([0.0, 0.002, 0.01]),
                  st.sampled_from([0.005, 0.03, 1.0]))
actions = st.one_of(st.none(), st.just(("cancel",)), moves, moves, moves)
scripts = st.fixed_dictionaries({
    "decimation": st.sampled_from([1, 3, 10]), "feedback_period": st.sampled_from([0.001, 0.004, 0.05]),
    "saturation_timeout": st.sampled_from([0.003, 0.05]),
    "steps": st.lists(st.tuples(actions, rows_steps), min_size=1, max_size=6)})


def _segment(length, level="in", saturated=0, event=0, trouble="", at=0, motor="same"):
    """A segment as ``segments`` draws them, with a command of 1 N."""
    return (length, level, motor, saturated, event, trouble, at, 1.0)


class Recorded(list):
    """A publisher that keeps what it is given (CDR bytes, or a std_msgs/String's text)."""

    def publish(self, message):
        self.append(getattr(message, "data", message))


class TrippedLoop(Loop):
    """A loop whose status reports the faults the node trips it with, as the servo loop does."""

    def trip(self, reason):
        super().trip(reason)
        self.report = {"faults": self.report["faults"] + 1, "fault": reason}


def _segment_rows(k: int, segment, target: float, program) -> np.ndarray:
    length, level, motor, saturated, event, trouble, at, force = segment
    rows = np.zeros((length, len(RECORD_FIELDS)))
    samples = np.arange(k, k + length)
    rows[:, R_SEQUENCE] = samples
    rows[:, R_TIME] = samples * BLOCK_TS
    rows[:, R_CARRIAGE] = target + LEVELS[level] + 1.0e-8 * np.sin(samples)
    rows[:, R_MOTOR] = rows[:, R_CARRIAGE] if motor == "same" else np.nan
    rows[:, R_REFERENCE] = [program.at(int(i))[0] for i in samples]
    rows[:, R_REFERENCE_VELOCITY] = [program.at(int(i))[1] for i in samples]
    rows[:, R_FORCE] = force
    rows[:, R_PROPORTIONAL] = 0.5 * np.cos(samples)
    rows[:, R_INTEGRAL] = 1.0e-3 * samples
    rows[:, R_DERIVATIVE] = 0.25 * np.sin(samples)
    rows[:, R_MODE] = 2.0
    rows[:saturated, R_SATURATED] = 1.0
    row = rows[min(at, length - 1)]
    row[R_EVENT] = event
    row[R_EVENT_VALUES:R_EVENT_VALUES + 4] = (0.1, 0.2, 0.3, 0.4)
    if trouble in ("nan", "inf", "outside"):
        row[R_CARRIAGE] = {"nan": np.nan, "inf": np.inf, "outside": 0.5}[trouble]
    elif trouble == "motor_outside":
        row[R_MOTOR] = -0.5
    elif trouble == "command":
        row[R_FORCE] = np.inf
    elif trouble:
        row[R_FAULT] = 1.0
    return rows


def _snapshot(node, loop, recorded) -> dict:
    """Everything the records' bookkeeping leaves: messages, counters, goal and monitor state."""
    goal, watch = node.goal, node._band_watch
    return {name: repr(value) for name, value in {
        **{topic: list(messages) for topic, messages in recorded.items()},
        "last_sample": node.last_sample, "integral": node._servo_integral,
        "samples_processed": node.samples_processed, "fault": node.faulted,
        "fault_count": node.guarded.fault_count, "trips": loop.trips, "clears": len(loop.clears),
        "servo_faults": node._servo_faults, "events": node._servo_events,
        "next_feedback": node._next_feedback, "hold": node.hold_position,
        "saturated_since": node.guarded.monitor._saturated_since,
        "pending": node._pending_goal is not None,
        "goal": None if goal is None else (
            goal.goal_id, goal.times.tobytes(), goal.measured.tobytes(), goal.forces.tobytes(),
            goal.phase, goal._in_band_since, goal.resets, goal.switches),
        "band_watch": None if watch is None else (watch.goal_id, watch.inside, watch.exits)}.items()}


def _run_script(script, one_by_one: bool) -> list[dict]:
    """The script's records and requests through a fresh node; its snapshot after each step."""
    import rclpy
    from std_srvs.srv import Trigger
    from stage_control.nodes import in_process
    from stage_control.nodes.controller_node import ControllerNode
    rclpy.init(args=["test", "--ros-args", "-p", "mode:=realtime", "-p", f"sample_time:={BLOCK_TS}",
                     "-p", "use_sim_time:=false", "-p", "strategy:=reset_pid",
                     "-p", f"feedback_period:={script['feedback_period']}",
                     "-p", f"saturation_timeout:={script['saturation_timeout']}"])
    loop = TrippedLoop()
    port = in_process.ServoPort(lambda law, program: loop, script["decimation"])
    in_process.offer_servo(port)
    node = ControllerNode()
    recorded = {}
    for name in ("state", "command", "event", "feedback", "result", "goal"):
        recorded[name] = Recorded()
        setattr(node, f"{name}_publisher", recorded[name])
    snapshots, k, target = [], round(START_S / BLOCK_TS), 0.0
    try:
        for action, (segments_, sizes) in [(None, ([_segment(5)], [5]))] \
                + script["steps"]:
            if action == ("cancel",):
                response = node._on_cancel(Trigger.Request(), Trigger.Response())
                snapshots.append({"cancel": repr((response.success, response.message))})
            elif action is not None:
                _, offset, reference, dwell, timeout = action
                if node.faulted:   # cleared first, so that the move runs
                    node._on_cancel(Trigger.Request(), Trigger.Response())
                target = node.hold_position + offset
                answer = _move(node, target, band=BAND, dwell=dwell, goal_timeout=timeout,
                               reference=reference, velocity_limit=0.01, acceleration_limit=1.0,
                               jerk_limit=1.0e3, snap_limit=1.0e6)
                snapshots.append({"move": repr((answer.successful, answer.reason))})
            blocks = []
            for segment in segments_:
                if segment[5] == "new":   # the loop's fault, in its status before its records
                    loop.report = {"faults": loop.report["faults"] + 1, "fault": f"loop fault {k}"}
                program = (loop.programs[-1] if loop.programs
                           else ReferenceProgram.hold_at(node.hold_position))
                blocks.append(_segment_rows(k, segment, target, program))
                k += segment[0]
            rows = np.concatenate(blocks)
            cuts = np.cumsum(sizes * (len(rows) // sum(sizes) + 1))
            for block in np.split(rows, cuts[cuts < len(rows)]):
                node._on_servo_records(block, one_by_one)
            snapshots.append(_snapshot(node, loop, recorded))
    finally:
        in_process.withdraw_servo(port)
        node.destroy_node()
        rclpy.shutdown()
    return snapshots


@settings(max_examples=40, deadline=None)
@given(scripts)
@example({"decimation": 3, "feedback_period": 0.05, "saturation_timeout": 0.003, "steps": [
    (("move", 1.0e-6, "fourth_order", 0.01, 1.0),   # in, out, in again: in position after the dwell
     ([_segment(150, "out"), _segment(8, "edge"), _segment(7, "under"), _segment(40, "low"),
       _segment(5, "out")], [37, 100, 1])),   # ... and out of the band: the band watch
    (("move", -2.0e-6, "step", 0.002, 0.03),   # saturated, an event, never in: TIMEOUT
     ([_segment(103, "out", saturated=2), _segment(20, "far", event=1, at=5, motor="none"),
       _segment(30, "far")], [64])),
    (None, ([_segment(50, "edge"), _segment(10, "out")], [13, 2]))]})   # no goal, no band watch
@example({"decimation": 10, "feedback_period": 0.001, "saturation_timeout": 0.003, "steps": [
    (("move", 2.0e-5, "step", 0.0, 1.0),   # the loop's fault during the move
     ([_segment(105, "out"), _segment(20, "out", trouble="new", at=7)], [50])),
    (("cancel",), ([_segment(5, "in", trouble="tail"), _segment(20, "in", saturated=100)],
                   [3, 40])),   # its tail, then saturated too long: the monitor's fault
    (("move", 1.0e-6, "step", 0.002, 1.0),   # in position, then a reading outside the travel
     ([_segment(130, "in"), _segment(20, "in", trouble="outside", at=9)], [9, 11]))]})
def test_the_records_taken_as_blocks_leave_what_they_leave_one_by_one(script):
    """Band entries and exits, dwell, timeouts, feedback, events, the monitor's faults (travel,
    non-finite, saturated too long), the loop's fault records, a pending goal, decimated states,
    block boundaries anywhere: the block path publishes and keeps what the per-record path does."""
    expected = _run_script(script, one_by_one=True)
    found = _run_script(script, one_by_one=False)
    for step, (want, got) in enumerate(zip(expected, found)):
        for name in want:
            assert got[name] == want[name], f"step {step}: {name}"
