"""Faults and supervision with real node processes: a stale or non-finite carriage reading,
a dying node under the bring-up, and the plant's pause/reset services.

Every set-up runs on its own domain with localhost discovery.  Waits poll a
condition with a bound; nothing sleeps to synchronise except where "nothing may
happen for a while" is the assertion itself.
"""
from __future__ import annotations

import math
import os
import signal
import time
from pathlib import Path

import pytest

from ros_helpers import RosProbe, bin_path, fresh_domain, start, stop, stop_all, wait_until
from stage_control import interface

NS = "/stage"
STALE_TIMEOUT = 1.0  # s; generous, so a busy shared machine neither faults by itself nor before a test's NaN arrives
COMMON = ["-p", "preset:=nano_stage", "-p", "use_sim_time:=false"]


def _node(executable: str, domain: int, *params: str):
    return start([bin_path(executable), "--ros-args", "-r", f"__ns:={NS}", *COMMON, *params], domain)


def _stamp_seconds(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


# -- realtime: stale and non-finite carriage readings ---------------------------------------
@pytest.fixture(scope="class")
def realtime():
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import WrenchStamped
    from sensor_msgs.msg import JointState
    from stage_control.nodes.client import StageClient
    domain = fresh_domain()
    processes = {
        "plant": _node("plant_node", domain, "-p", "mode:=realtime"),
        "motor_encoder": _node("motor_encoder_node", domain),
        "carriage_encoder": _node("carriage_encoder_node", domain),
        "controller": _node("controller_node", domain, "-p", "mode:=realtime",
                            "-p", f"stale_samples:={round(STALE_TIMEOUT / 1e-3)}"),
    }
    probe = RosProbe(domain, "fault_probe")
    commands: list[tuple[float, float]] = []    # (wall time received, force)
    carriage: list[float] = []                  # wall times of carriage readings
    diagnostics: list[tuple[float, object]] = []  # (wall time, controller status)
    qos = interface.stream_qos()
    probe.node.create_subscription(
        WrenchStamped, f"{NS}/{interface.COMMAND}",
        lambda m: commands.append((time.monotonic(), m.wrench.force.x)), qos)
    probe.node.create_subscription(
        JointState, f"{NS}/{interface.CARRIAGE_ENCODER}",
        lambda m: carriage.append(time.monotonic()), qos)

    def on_diagnostics(message):
        for status in message.status:
            if status.name == f"{NS}/{interface.CONTROLLER_NODE}":
                diagnostics.append((time.monotonic(), status))

    probe.node.create_subscription(DiagnosticArray, interface.DIAGNOSTICS, on_diagnostics, 10)
    fake_carriage = probe.node.create_publisher(JointState, f"{NS}/{interface.CARRIAGE_ENCODER}", qos)
    client = StageClient(probe.node, executor=probe.executor)
    stage = {"domain": domain, "processes": processes, "probe": probe, "client": client,
             "commands": commands, "carriage": carriage, "diagnostics": diagnostics,
             "fake_carriage": fake_carriage}
    try:
        assert client.wait_for_server(30.0), "controller not up"
        assert probe.spin_until(lambda: len(carriage) > 10 and len(commands) > 10, 30.0), \
            "the realtime loop does not run"
        yield stage
    finally:
        probe.close()
        stop_all(processes)


def _restart_carriage_encoder(stage) -> None:
    process = stage["processes"]["carriage_encoder"]
    if process.poll() is None:
        return
    stage["processes"]["carriage_encoder"] = _node("carriage_encoder_node", stage["domain"])
    count = len(stage["carriage"])
    assert stage["probe"].spin_until(lambda: len(stage["carriage"]) > count + 10, 30.0)
    # the killed encoder's name stays in the graph until its participant's lease runs out
    # (Fast DDS: 20 s); until then the controller refuses moves, naming two carriage encoders
    node = stage["probe"].node
    assert stage["probe"].spin_until(lambda: node.get_node_names_and_namespaces().count(
        ("carriage_encoder", NS)) == 1, 40.0), node.get_node_names_and_namespaces()


def _running_move(stage, **settings) -> int:
    """Start a move that cannot finish by itself soon, and see its feedback."""
    client = stage["client"]
    answer = client.request_move(1.0e-6, strategy="reset_pid", alpha=1.0, dwell=100.0,
                                 goal_timeout=200.0, **settings)
    assert answer.accepted and answer.goal_id is not None, answer.reason
    assert client.spin_until(
        lambda: sum(f["goal_id"] == answer.goal_id for f in client.feedback) >= 3, 20.0), \
        "no feedback: the loop does not run"
    assert answer.goal_id not in client.results, client.results.get(answer.goal_id)
    return answer.goal_id


def _controller_alive(stage) -> bool:
    return stage["processes"]["controller"].poll() is None


class TestRealtimeFaults:
    """One realtime stage (four processes) for these tests, stopped after them."""

    def test_stale_carriage_encoder_faults_to_zero_force_and_cancel_clears(self, realtime):
        stage, client, probe = realtime, realtime["client"], realtime["probe"]
        goal_id = _running_move(stage)
        # the loop is really controlling (the command topic can lag behind the feedback at load)
        assert probe.spin_until(lambda: any(abs(f) > 0.0 for _, f in stage["commands"]), 10.0)

        encoder = stage["processes"]["carriage_encoder"]
        encoder.send_signal(signal.SIGKILL)
        encoder.wait(10)
        killed_at = time.monotonic()

        # FAULT result for the running goal, naming the silent encoder
        result = client.wait_result(goal_id, 10.0)
        assert result is not None, "no result after the carriage encoder died"
        assert result["code"] == interface.FAULT, result
        assert "carriage encoder" in result["message"], result
        # the safe state: 0 N is the last command on the topic (the plant holds it)
        assert probe.spin_until(lambda: stage["commands"][-1][1] == 0.0, 5.0), stage["commands"][-5:]
        assert stage["commands"][-1][0] > killed_at
        # commands answer carriage readings, so none but the fault's 0 N can follow the kill; one
        # received late may still be an answer to a reading before it (seen at CI's load): the
        # order on the topic is what must hold, no force after the 0 N
        after = [force for t, force in stage["commands"] if t > killed_at]
        assert all(force == 0.0 for force in after[after.index(0.0):]), after
        # /diagnostics reports the controller at ERROR with the reason
        from diagnostic_msgs.msg import DiagnosticStatus
        assert probe.spin_until(lambda: any(
            t > killed_at and s.level == DiagnosticStatus.ERROR for t, s in stage["diagnostics"]), 5.0)
        status = [s for t, s in stage["diagnostics"] if s.level == DiagnosticStatus.ERROR][-1]
        assert "carriage encoder" in status.message
        # it keeps running and refuses a new move, naming the fault
        assert _controller_alive(stage)
        refused = client.request_move(2.0e-6, strategy="reset_pid", alpha=1.0)
        assert not refused.accepted
        assert "fault" in refused.reason and "move/cancel" in refused.reason, refused.reason
        # a sensor that comes back does not clear the fault by itself: still 0 N
        _restart_carriage_encoder(stage)
        count = len(stage["commands"])
        assert probe.spin_until(lambda: len(stage["commands"]) > count + 20, 10.0)
        assert all(force == 0.0 for _, force in stage["commands"][count:])
        # move/cancel clears it; then moves are accepted and controlled again
        ok, message = client.cancel()
        assert ok and "fault cleared" in message, message
        goal_id = _running_move(stage)
        assert probe.spin_until(lambda: any(
            f["goal_id"] == goal_id and f["phase"] in ("moving", "settling") for f in client.feedback), 5.0)
        assert client.cancel()[0]
        assert _controller_alive(stage)


    def test_nan_carriage_reading_faults_and_never_commands_nan(self, realtime):
        stage, client, probe = realtime, realtime["client"], realtime["probe"]
        _restart_carriage_encoder(stage)
        client.cancel()  # clears a fault left by an earlier test, if any
        goal_id = _running_move(stage)
        publisher = stage["fake_carriage"]
        topic = publisher.topic_name
        assert probe.spin_until(  # every subscriber of the topic matched, the controller's too
            lambda: publisher.get_subscription_count() >= probe.node.count_subscribers(topic), 10.0)

        # NaN readings arrive every 50 ms between the real encoder's, which keeps publishing: the
        # controller is never without readings, so only the NaN can fault it (a stopped encoder
        # made this a race against the silence limit, lost once on a loaded CI machine)
        from sensor_msgs.msg import JointState

        def nan_reading():
            reading = JointState(name=["carriage"], position=[math.nan])
            reading.header.stamp = probe.node.get_clock().now().to_msg()
            publisher.publish(reading)
        timer = probe.node.create_timer(0.05, nan_reading)
        nan_reading()
        try:
            result = client.wait_result(goal_id, 10.0)
        finally:
            probe.node.destroy_timer(timer)
        assert result is not None and result["code"] == interface.FAULT, result
        assert "non-finite" in result["message"], result
        assert probe.spin_until(lambda: stage["commands"][-1][1] == 0.0, 5.0)
        forces = [force for _, force in stage["commands"]]
        assert forces and all(math.isfinite(force) for force in forces)
        assert _controller_alive(stage)
        refused = client.request_move(2.0e-6)
        assert not refused.accepted and "non-finite" in refused.reason, refused.reason
        ok, message = client.cancel()
        assert ok and "fault cleared" in message, message


# -- bring-up supervision ---------------------------------------------------------------------
def _children(pid: int) -> dict[int, str]:
    """Child processes of ``pid`` with their command lines (scan of /proc/*/stat)."""
    children = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
            ppid = int(text[text.rindex(")") + 2:].split()[1])
            if ppid == pid:
                cmdline = (stat.parent / "cmdline").read_bytes().replace(b"\0", b" ").decode()
                children[int(stat.parent.name)] = cmdline
        except (OSError, ValueError):
            continue  # exited meanwhile
    return children


def _alive(pid: int) -> bool:
    """The process exists and is not a zombie."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return text[text.rindex(")") + 2] != "Z"


def _bringup(domain: int):
    """A lockstep bring-up without recorder, with its four node processes."""
    bringup = start([bin_path("stage-bringup"), "--no-record", "--no-compose"], domain)
    probe = RosProbe(domain, "bringup_probe")
    from stage_control.nodes.client import StageClient
    client = StageClient(probe.node, executor=probe.executor)
    ok = client.wait_for_server(40.0)
    nodes = {}
    wait_until(lambda: nodes.update(_children(bringup.pid)) or len(nodes) >= 4, 20.0)
    return bringup, probe, client, ok, nodes


def _kill_leftovers(nodes) -> list[int]:
    leftovers = [pid for pid in nodes if _alive(pid)]
    for pid in leftovers:
        os.kill(pid, signal.SIGKILL)
    return leftovers


def _shutdown(bringup, nodes) -> list[int]:
    """Stop a bring-up whatever its state; returns the node pids that had to be killed.

    The nodes inherit the bring-up's output pipes, so they are killed before its
    output is collected (else reading the pipes would wait for them).
    """
    if bringup.poll() is None:
        bringup.send_signal(signal.SIGTERM)
        try:
            bringup.wait(15.0)
        except Exception:  # noqa: BLE001 - subprocess.TimeoutExpired
            pass
    leftovers = _kill_leftovers(nodes)
    stop(bringup, signal.SIGKILL)
    return leftovers


def test_bringup_exits_non_zero_naming_a_dead_node_and_leaves_nothing_behind():
    bringup, probe, client, ok, nodes = _bringup(fresh_domain())
    try:
        assert ok, "the bring-up did not come up"
        assert len(nodes) == 4, nodes
        plant = [pid for pid, cmdline in nodes.items() if "stage_control.nodes.plant_node" in cmdline]
        assert len(plant) == 1, nodes
        os.kill(plant[0], signal.SIGKILL)
        assert wait_until(lambda: bringup.poll() is not None, 20.0), "bring-up did not notice"
        code, out, err = stop(bringup)
        assert code != 0
        assert "plant" in err, err
        assert wait_until(lambda: not any(_alive(pid) for pid in nodes), 5.0)
    finally:
        probe.close()
        assert not _shutdown(bringup, nodes), "node processes were left behind"


# -- the plant's services, in lockstep; then a clean SIGTERM of the bring-up ------------------
@pytest.fixture(scope="class")
def lockstep():
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_srvs.srv import SetBool, Trigger
    bringup, probe, client, ok, nodes = _bringup(fresh_domain())
    states: list[JointState] = []
    readings: list[JointState] = []
    clock: list[float] = []
    qos = interface.stream_qos()

    received = {"states": 0}

    def keep(store, message):
        store.append(message)
        del store[:-500]
        if store is states:
            received["states"] += 1

    probe.node.create_subscription(JointState, f"{NS}/{interface.TRUE_STATE}",
                                   lambda m: keep(states, m), qos)
    probe.node.create_subscription(JointState, f"{NS}/{interface.CARRIAGE_ENCODER}",
                                   lambda m: keep(readings, m), qos)
    probe.node.create_subscription(Clock, interface.CLOCK,
                                   lambda m: clock.append(_stamp_seconds(m.clock)), qos)
    pause = probe.node.create_client(SetBool, f"{NS}/{interface.PLANT_PAUSE}")
    reset = probe.node.create_client(Trigger, f"{NS}/{interface.PLANT_RESET}")

    def call(service, request):
        assert probe.spin_until(service.service_is_ready, 10.0)
        future = service.call_async(request)
        assert probe.spin_until(future.done, 10.0)
        return future.result()

    stage = {"bringup": bringup, "probe": probe, "client": client, "nodes": nodes,
             "states": states, "received": received, "readings": readings, "clock": clock, "call": call,
             "pause": lambda on: call(pause, SetBool.Request(data=on)),
             "reset": lambda: call(reset, Trigger.Request())}
    try:
        assert ok, "the bring-up did not come up"
        assert probe.spin_until(lambda: states, 20.0)
        yield stage
    finally:
        probe.close()
        _shutdown(bringup, nodes)


class TestPlantServicesThenSigterm:
    """One lockstep bring-up; the last test stops it with SIGTERM."""

    def test_plant_pause_stops_stage_time_and_resume_continues(self, lockstep):
        stage, client, probe = lockstep, lockstep["client"], lockstep["probe"]
        clock = stage["clock"]
        answer = client.request_move(2.0e-6, strategy="reset_pid", alpha=1.0, goal_timeout=3.0)
        assert answer.accepted, answer.reason
        assert probe.spin_until(lambda: clock and clock[-1] > 0.2, 20.0)
        response = stage["pause"](True)
        assert response.success and response.message.startswith("paused at stage time ")
        paused_at = float(response.message.split()[-2])
        heard = len(clock)
        # the plant re-sends the held sample only until its command comes, so there may be none
        probe.spin_until(lambda: False, 1.0)
        assert all(time <= paused_at + 1e-9 for time in clock[heard:]), \
            ("stage time advanced while paused", paused_at, clock[heard:][-3:])
        assert answer.goal_id not in client.results
        response = stage["pause"](False)
        assert response.success and "running" in response.message
        assert probe.spin_until(lambda: clock[-1] > paused_at + 0.1, 10.0), "no progress after resume"
        assert client.cancel()[0]
        result = client.wait_result(answer.goal_id, 10.0)
        assert result is not None and result["code"] == interface.CANCELED, result
        assert result["end_time_s"] > paused_at


    def test_plant_reset_puts_the_stage_back_at_rest(self, lockstep):
        stage, probe = lockstep, lockstep["probe"]
        states = stage["states"]
        assert probe.spin_until(lambda: states and abs(states[-1].position[1]) > 1e-7, 30.0) or \
            pytest.skip("the stage is already at its initial position")
        received = stage["received"]
        count = received["states"]
        response = stage["reset"]()
        assert response.success, response.message
        # a state published before the reset may still be on its way: the reset one follows it
        assert probe.spin_until(lambda: received["states"] > count and
                                list(states[-1].position) == [0.0, 0.0], 5.0), \
            [list(s.position) for s in states[-3:]]   # nano_stage starts at 0 m
        state = states[-1]
        assert list(state.velocity) == [0.0, 0.0]
        assert state.effort[0] == 0.0
        # the encoders measure the reset state, not the cached reading of that sample
        key = (state.header.stamp.sec, state.header.stamp.nanosec)
        readings = stage["readings"]
        assert probe.spin_until(lambda: any(
            (r.header.stamp.sec, r.header.stamp.nanosec) == key and abs(r.position[0]) < 1e-8
            for r in readings[-5:]), 5.0), [list(r.position) for r in readings[-3:]]
        # a move from the reset state starts from the reset position
        client = stage["client"]
        answer = client.request_move(1.0e-6, strategy="reset_pid", alpha=1.0, goal_timeout=3.0)
        assert answer.accepted, answer.reason
        feedback = lambda: [f for f in client.feedback if f["goal_id"] == answer.goal_id]
        assert client.spin_until(lambda: feedback(), 10.0)
        assert feedback()[0]["error_m"] == pytest.approx(-1.0e-6, abs=2e-8), feedback()[0]
        assert client.cancel()[0]


    def test_sigterm_stops_the_bringup_cleanly(self, lockstep):
        bringup, nodes = lockstep["bringup"], lockstep["nodes"]
        assert bringup.poll() is None and len(nodes) == 4
        code, out, err = stop(bringup, signal.SIGTERM, timeout=20.0)
        assert code == 0, err
        assert not any(_alive(pid) for pid in nodes), {p: c for p, c in nodes.items() if _alive(p)}


def test_a_pause_holds_a_command_that_waited_for_the_recorder_past_its_timeout():
    """A command that came while the plant waited for a recorder (here none ever reports) is
    held; when recorder_timeout ends that wait during a pause, the pause still holds it."""
    from rosgraph_msgs.msg import Clock
    from std_srvs.srv import SetBool
    from ros_helpers import start_composed
    from stage_control.nodes.client import StageClient
    domain = fresh_domain()
    process = start_composed(domain, extra=["-p", "wait_for_recorder:=true",
                                            "-p", "recorder_timeout:=2.0"])
    probe = RosProbe(domain, "paused_wait_probe")
    try:
        clock: list[float] = []
        probe.node.create_subscription(Clock, interface.CLOCK,
                                       lambda m: clock.append(_stamp_seconds(m.clock)),
                                       interface.stream_qos())
        client = StageClient(probe.node, namespace=NS, executor=probe.executor)
        assert client.wait_for_server(60.0), "the stage did not come up"
        pause = probe.node.create_client(SetBool, f"{NS}/{interface.PLANT_PAUSE}")
        assert probe.spin_until(pause.service_is_ready, 10.0)
        answer = client.request_move(1.0e-6, goal_timeout=30.0, announcement_timeout=0.5)
        assert answer.accepted, answer.reason   # its first command waits for the recorder
        paused = probe.call(pause, SetBool.Request(data=True), 10.0)
        assert paused is not None and paused.success, paused
        held_at = float(paused.message.split()[-2])
        heard = len(clock)
        probe.spin_until(lambda: False, 4.0)   # recorder_timeout passes during the pause
        assert all(t <= held_at + 1e-9 for t in clock[heard:]), (held_at, clock[heard:][-3:])
        running = probe.call(pause, SetBool.Request(data=False), 10.0)
        assert running is not None and running.success, running
        assert probe.spin_until(lambda: clock and clock[-1] > held_at + 0.05, 20.0), clock[-3:]
    finally:
        probe.close()
        stop(process)
