"""Realtime with real processes: loop statistics on /diagnostics, the plant's command watchdog,
faults in the composed stage.

Nothing here asserts a rate or a wall time: counts, the watchdog time in sample
periods, and that the numbers on /diagnostics agree with each other.
"""
from __future__ import annotations

import math
import time
import signal

import pytest

from ros_helpers import RosProbe, bin_path, fresh_domain, start, stop
from test_realtime_scheduling import fifo_allowed
from stage_control import interface
from stage_control.bags.cdr import header_stamp_ns

NS = "/stage"
LOOP_KEYS = ("period_p50_ms", "period_p99_ms", "run_period_p99_ms", "loop_samples", "periods",
             "missed", "missed_fraction", "stale", "stale_fraction")


def _collect_diagnostics(probe) -> dict[str, list]:
    """name of the node -> list of its statuses as {key: value} (plus level and message)."""
    from diagnostic_msgs.msg import DiagnosticArray
    seen: dict[str, list] = {}

    def on_diagnostics(message):
        for status in message.status:
            values = {v.key: v.value for v in status.values}
            values.update(level=status.level, message=status.message)
            seen.setdefault(status.name, []).append(values)

    probe.node.create_subscription(DiagnosticArray, interface.DIAGNOSTICS, on_diagnostics, 50)
    return seen


def _heard(sent: dict[str, set]) -> dict[str, tuple]:
    """Per stream of stamps (ns): how many, the first and the last (s)."""
    return {name: (len(stamps), min(stamps) * 1e-9, max(stamps) * 1e-9) if stamps else (0,)
            for name, stamps in sent.items()}


def _check_loop_values(values: dict) -> None:
    for key in LOOP_KEYS:
        assert key in values, (key, values)
    samples, periods, missed, stale = (int(values[k]) for k in ("loop_samples", "periods", "missed",
                                                                "stale"))
    assert 0 < samples <= periods
    assert 0 <= missed <= periods and 0 <= stale <= samples
    assert float(values["missed_fraction"]) == pytest.approx(missed / periods, abs=1e-6)
    assert float(values["stale_fraction"]) == pytest.approx(stale / periods, abs=1e-6)
    p50, p99 = float(values["period_p50_ms"]), float(values["period_p99_ms"])
    assert 0.0 < p50 <= p99 and math.isfinite(p99)


def test_composed_realtime_stage_reports_loop_statistics_and_faults_safely():
    from geometry_msgs.msg import WrenchStamped
    from sensor_msgs.msg import JointState
    from stage_control.nodes.client import StageClient
    domain = fresh_domain()
    stage = start([bin_path("stage-bringup"), "nano_stage_realtime", "--no-record"], domain)
    probe = RosProbe(domain, "realtime_probe")
    diagnostics = _collect_diagnostics(probe)
    fake_carriage = probe.node.create_publisher(JointState, f"{NS}/{interface.CARRIAGE_ENCODER}",
                                                interface.stream_qos())
    client = StageClient(probe.node, executor=probe.executor)
    plant, controller = f"{NS}/{interface.PLANT_NODE}", f"{NS}/{interface.CONTROLLER_NODE}"
    # header stamps (ns) heard; raw readers (no deserialising) deep enough to hold the whole
    # experiment while this busy probe lags behind: 1,000 deep, they lost the window on CI
    sent = {"command": set(), "excitation": set()}
    newest = dict.fromkeys(sent, 0)

    def hear(raw, topic):
        stamp = header_stamp_ns(raw)
        sent[topic].add(stamp)
        newest[topic] = max(newest[topic], stamp)
    deep = interface.stream_qos()
    deep.depth = 5000
    readers = [probe.node.create_subscription(WrenchStamped, f"{NS}/{topic}",
                                              lambda raw, topic=topic: hear(raw, topic), deep,
                                              raw=True) for topic in sent]
    try:
        assert client.wait_for_server(40.0), "the composed realtime stage did not come up"
        answer = client.request_move(1.0e-6, strategy="reset_pid", alpha=1.0, dwell=100.0,
                                     goal_timeout=100.0)
        assert answer.accepted, answer.reason
        # two reports of each after the move started: the loop has run for a while
        count = {name: len(diagnostics.get(name, [])) for name in (plant, controller)}
        assert probe.spin_until(lambda: all(len(diagnostics.get(n, [])) >= count[n] + 2
                                            for n in (plant, controller)), 30.0), diagnostics.keys()
        for name in (plant, controller):
            _check_loop_values(diagnostics[name][-1])
        assert int(diagnostics[plant][-1]["watchdog_trips"]) >= 0  # a stalled machine may trip it
        assert int(diagnostics[plant][-1]["skipped_periods"]) >= 0
        assert 0 <= int(diagnostics[plant][-1]["late_ticks"]) <= int(diagnostics[plant][-1]["loop_samples"])
        assert diagnostics[plant][-1]["command_timeout_samples"] == "50"
        assert diagnostics[controller][-1]["stale_samples"] == "100"
        # the config asks for SCHED_FIFO 40: granted where the machine allows it, else a warning
        expected = "SCHED_FIFO 40" if fifo_allowed(40) else "SCHED_OTHER"
        for name in (plant, controller):
            status = diagnostics[name][-1]
            assert (status["realtime_priority"], status["scheduling"]) == ("40", expected), status
            assert status["cpu_wakeup_latency_us"] == "0", status
            if expected == "SCHED_OTHER":
                assert "refused" in status["message"], status
        # an identification experiment in realtime: its excitation carries the stamp of the
        # command it is part of (the carriage reading's), not a rounded k·Ts
        ok, message = client.cancel()
        assert ok, message
        assert client.wait_result(answer.goal_id, 10.0) is not None
        # the readers are matched before the experiment starts (they were made with the probe):
        # made just before it, on loaded machines they heard 81 and 38 of its 1,000 stamps
        assert probe.spin_until(lambda: all(r.get_publisher_count() >= 1 for r in readers), 10.0)
        for topic in sent:
            sent[topic].clear()
            newest[topic] = 0
        experiment = client.request_move(1.0e-6 + 5.0e-4, strategy="pd", experiment="noise",
                                         excitation_rms=1.0, experiment_velocity=5.0e-4)
        assert experiment.accepted, experiment.reason
        result = client.wait_result(experiment.goal_id, 30.0)
        assert result is not None and result["code"] == interface.SUCCEEDED, result
        # the probe reads on until it has heard a command newer than the newest excitation; its
        # readers hold 5 s of each stream, so by then it has every command up to that excitation
        assert probe.spin_until(lambda: newest["command"] > newest["excitation"] > 0, 30.0), \
            _heard(sent)
        # of 1,000 (fewer where the loop missed periods); 50 are plenty to tell stamps on whole
        # milliseconds (all of them would be) from the plant's ticks
        assert len(sent["excitation"]) >= 50, _heard(sent)
        # the stamps are the plant's tick times, not whole milliseconds, and the commands' stamps
        on_grid = [s for s in sent["excitation"] if min(s % 1_000_000, -s % 1_000_000) < 1_000]
        assert len(on_grid) < 0.1 * len(sent["excitation"]), sorted(on_grid)[:5]
        assert sent["excitation"] & sent["command"], _heard(sent)
        # the composed loop takes its readings from its own encoder only (nodes/in_process.py):
        # a NaN carriage reading from another process is not heard, the move goes on
        answer = client.request_move(1.0e-6, strategy="reset_pid", alpha=1.0, dwell=100.0,
                                     goal_timeout=100.0)
        assert answer.accepted, answer.reason
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            reading = JointState(name=["carriage"], position=[math.nan])
            reading.header.stamp = probe.node.get_clock().now().to_msg()
            fake_carriage.publish(reading)
            probe.spin_until(lambda: False, 0.01)
        assert fake_carriage.get_subscription_count() == 0
        assert client.wait_result(answer.goal_id, 0.5) is None, "a forged reading ended the move"
        ok, message = client.cancel()
        assert ok and "canceled" in message, message
        assert stage.poll() is None
    finally:
        probe.close()
        code, out, err = stop(stage, signal.SIGINT, timeout=30.0)
    assert code == 0, err


def test_a_realtime_stage_with_one_process_per_node_is_refused_with_the_reason():
    """Issue 22: idle realtime bring-ups with --no-compose faulted stale on the busy test
    machine (see bringup.separate_realtime_problem); the bring-up says so and starts nothing."""
    import subprocess
    from ros_helpers import ros_env
    run = subprocess.run([bin_path("stage-bringup"), "nano_stage_realtime", "--no-record",
                          "--no-compose"], env=ros_env(fresh_domain()), capture_output=True,
                         text=True, timeout=60)
    assert run.returncode == 2, run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("stage-bringup: --no-compose with "
                                                   "nano_stage_realtime.yaml: "), run.stderr
    assert "faulted" in lines[0] and "--allow-separate-realtime" in lines[0], lines
    assert "up in" not in run.stdout


def test_plant_watchdog_applies_zero_force_after_its_timeout_in_samples_and_resumes():
    """The test probe is the controller: it answers every state, falls silent, then answers again.

    At Ts = 10 ms, so that a Python probe on a busy machine answers every sample; the
    watchdog counts sample periods, whatever Ts is.
    """
    from geometry_msgs.msg import WrenchStamped
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    timeout_samples = 10
    domain = fresh_domain()
    plant = start([bin_path("plant_node"), "--ros-args", "-r", f"__ns:={NS}", "-p", "mode:=realtime",
                   "-p", "sample_time:=0.01", "-p", f"command_timeout_samples:={timeout_samples}"],
                  domain)
    probe = RosProbe(domain, interface.CONTROLLER_NODE, NS)   # the plant takes only its commands
    diagnostics = _collect_diagnostics(probe)
    commands = probe.node.create_publisher(WrenchStamped, f"{NS}/{interface.COMMAND}",
                                           interface.stream_qos())
    applied: list[float] = []  # effort[0] of every state: the force the plant applied
    answer = {"force": None, "sent": 0}

    def on_state(state):
        applied.append(state.effort[0])
        if answer["force"] is not None:
            command = WrenchStamped()
            command.header.frame_id = "motor"  # the plant drops commands in any other frame
            command.header.stamp = probe.node.get_clock().now().to_msg()
            answer["sent"] += 1
            command.wrench.force.x = answer["force"] + 1e-6 * answer["sent"]  # every one distinct
            commands.publish(command)

    deep = QoSProfile(depth=5000, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE)
    probe.node.create_subscription(JointState, f"{NS}/{interface.TRUE_STATE}", on_state, deep)
    name = f"{NS}/{interface.PLANT_NODE}"
    try:
        assert probe.spin_until(lambda: commands.get_subscription_count() >= 1 and applied
                                and diagnostics.get(name)
                                and diagnostics[name][-1]["source_command"] == "controller", 30.0)
        answer["force"] = 1.0
        assert probe.spin_until(lambda: answer["sent"] >= 100, 30.0)
        answer["force"] = None  # silence
        last_sent = 1.0 + 1e-6 * answer["sent"]

        def zero_after_last_command() -> bool:
            applied_last = [i for i, f in enumerate(applied) if f == pytest.approx(last_sent, abs=1e-12)]
            return bool(applied_last) and 0.0 in applied[applied_last[-1] + 1:]

        assert probe.spin_until(zero_after_last_command, 10.0), applied[-5:]
        assert probe.spin_until(lambda: diagnostics.get(name) and
                                diagnostics[name][-1]["watchdog_active"] == "True", 10.0)
        status = diagnostics[name][-1]
        trips = int(status["watchdog_trips"])
        assert trips >= 1 and "0 N" in status["message"], status
        # the last command was applied at the tick after it came and held for timeout - 1 more
        held = [i for i, force in enumerate(applied) if force == pytest.approx(last_sent, abs=1e-12)]
        assert len(held) == timeout_samples, (len(held), applied[-40:])
        assert held == list(range(held[0], held[0] + timeout_samples))
        assert all(force == 0.0 for force in applied[held[-1] + 1:])
        # commands come back: they are applied again, the watchdog is no longer active
        answer["force"] = 2.0
        assert probe.spin_until(lambda: applied[-1] > 1.5, 10.0), applied[-5:]
        count = len(diagnostics[name])
        assert probe.spin_until(lambda: len(diagnostics[name]) > count and
                                diagnostics[name][-1]["watchdog_active"] == "False", 10.0)
        status = diagnostics[name][-1]
        assert int(status["watchdog_trips"]) >= trips, status
        _check_loop_values(status)
    finally:
        probe.close()
        code, out, err = stop(plant)
    assert code == 0, err


def test_stale_fault_names_age_periods_and_limit():
    from stage_control.nodes.loop_stats import silence_fault
    text = silence_fault("carriage encoder", 0.0573, 1e-3, 100)
    assert text == ("carriage encoder silent for 57.3 ms = 57.3 sample periods "
                    "(limit stale_samples=100, 100.0 ms at Ts=1 ms)")


def test_loop_statistics_percentiles_against_numpy():
    import numpy as np
    from stage_control.nodes.loop_stats import BIN_S, LoopStatistics
    periods = np.random.default_rng(3).uniform(0.8e-3, 3e-3, 5000)
    stats = LoopStatistics()
    now = 10.0
    stats.tick(now)
    for period in periods:
        now += period
        stats.tick(now)
    values = dict(stats.values(missed=7, stale=2))
    for key, q in (("period_p50_ms", 50), ("period_p99_ms", 99)):
        assert float(values[key]) == pytest.approx(np.percentile(periods, q) * 1e3, abs=BIN_S * 1e3 * 1.01)
    assert float(values["period_max_ms"]) == pytest.approx(periods.max() * 1e3, abs=BIN_S * 1e3 * 1.01)
    assert values["loop_samples"] == "5001" and values["missed"] == "7"
    assert float(values["missed_fraction"]) == pytest.approx(7 / 5001, abs=1e-6)
    # the window restarts after a report; the run-wide p99 does not
    after = dict(stats.values(missed=7, stale=2))
    assert after["period_p50_ms"] == "nan" and after["run_period_p99_ms"] == values["run_period_p99_ms"]


def test_tick_schedule_keeps_its_grid_and_restarts_it_from_a_late_tick():
    """On time or a little late (up to a quarter period), the grid stays k·Ts; a tick later than
    that is the new origin, so the tick after it comes a whole period later, not early."""
    from stage_control.nodes.loop_stats import TickSchedule
    schedule = TickSchedule(1.0e-3, 0.25)
    assert not schedule.on_tick(10.0)                  # the first tick sets the grid
    assert not schedule.on_tick(10.0012)               # 0.2 ms late: the grid holds
    assert schedule.due == pytest.approx(10.002)
    assert schedule.on_tick(10.0027)                   # 0.7 ms late: restart from it
    assert schedule.due == pytest.approx(10.0037)
    assert not schedule.on_tick(10.0037) and schedule.due == pytest.approx(10.0047)
    assert schedule.on_tick(10.0147)                   # ten periods late (a stall)
    assert schedule.due == pytest.approx(10.0157)
    schedule.forget()                                  # a pause: the next tick is not late
    assert not schedule.on_tick(20.0) and schedule.due == pytest.approx(20.001)


def test_a_realtime_sample_is_controlled_once_whichever_encoder_reading_comes_last():
    """The probe plays both encoders: per sample both readings of the same stamp, the carriage
    reading first in one sample and the motor reading first in the next.  The samples come 0.8 ms
    apart at Ts = 1 ms, so pairs of them round to one sample index.  The controller answers each
    sample once, with the sample's stamp: the second reading must not run the control law again
    (that would integrate the error twice), and a motor reading must not be controlled with the
    carriage reading of the sample before (an answer to the old stamp, stale)."""
    from geometry_msgs.msg import WrenchStamped
    from sensor_msgs.msg import JointState
    domain = fresh_domain()
    controller = start([bin_path("controller_node"), "--ros-args", "-r", f"__ns:={NS}",
                        "-p", "mode:=realtime", "-p", "stale_samples:=100000"], domain)
    probe = RosProbe(domain, "realtime_once_probe")
    qos = interface.stream_qos()
    readers = {joint: probe.node.create_publisher(JointState, f"{NS}/{topic}", qos)
               for joint, topic in (("carriage", interface.CARRIAGE_ENCODER),
                                    ("motor", interface.MOTOR_ENCODER))}
    commands = []
    probe.node.create_subscription(WrenchStamped, f"{NS}/{interface.COMMAND}", lambda m: commands.append(
        (m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, m.wrench.force.x)), qos)
    try:
        assert probe.spin_until(lambda: all(p.get_subscription_count() >= 1 for p in readers.values())
                                and probe.node.count_publishers(f"{NS}/{interface.COMMAND}") >= 1, 30.0)

        def send(stamp_ns: int, order=("carriage", "motor")) -> None:
            for joint in order:
                reading = JointState(name=[joint], position=[1.0e-6 if joint == "carriage" else 0.0])
                reading.header.stamp.sec, reading.header.stamp.nanosec = divmod(stamp_ns, 10**9)
                readers[joint].publish(reading)
        # until a command comes back, the controller's command writer may not be matched with
        # the probe yet: warm up, then count the answers to the samples from start_ns on
        assert probe.spin_until(lambda: send(probe.node.get_clock().now().nanoseconds) or commands,
                                20.0)
        start_ns = (probe.node.get_clock().now().nanoseconds // 1_000_000 + 1) * 1_000_000
        stamps = [start_ns + 600_000 + k * 800_000 for k in range(20)]
        for k, stamp_ns in enumerate(stamps):
            send(stamp_ns, ("carriage", "motor") if k % 2 == 0 else ("motor", "carriage"))
            probe.spin_until(lambda: False, 0.005)

        def answers() -> list[int]:
            return [stamp for stamp, _ in commands if stamp >= start_ns]
        assert probe.spin_until(lambda: len(answers()) >= len(stamps), 10.0), commands
        probe.spin_until(lambda: False, 0.5)              # a second command per sample would be here
        assert answers() == stamps, commands
    finally:
        probe.close()
        stop(controller)
