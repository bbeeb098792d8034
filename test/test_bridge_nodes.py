"""The hardware bridge with real processes: the test as a target, the emulator, the controller.

* bad datagrams sent by the test are counted by kind and dropped; the bridge lives on;
* loss injected by the emulator shows on /diagnostics with the emulator's own count;
* controller (realtime) -> bridge -> UDP -> emulator (lockstep) settles a move in the band;
* a controller that falls silent makes the emulator's watchdog force 0 N.

Every set-up has its own ROS domain and its own UDP ports on loopback.
"""
from __future__ import annotations

import math
import os
import random
import signal
import socket
import struct
import time
import zlib

import numpy as np
import pytest

from bridge_helpers import Emulator, free_udp_port
from ros_helpers import RosProbe, bin_path, fresh_domain, start, stop, wait_until
from stage_control import interface
from stage_sim.presets import PRESETS

# a namespace of this run only: the ROS domains of this machine's parallel test runs can
# coincide, and a move request must reach this test's controller and no other
NS = f"/bridge_test_{os.getpid()}"
BRIDGE = f"{NS}/hardware_bridge"
STALE_TIMEOUT = 3.0  # s; generous: at load averages above 10 the nodes here stall for over 1 s
COMMON = ["-p", "preset:=nano_stage", "-p", "use_sim_time:=false"]
I, G_M, K_T = 0.5e-3 / (2 * math.pi), 1.0, 0.0235  # the documented defaults (msg_docs/bridge.md)
FORCE_LIMIT = PRESETS["nano_stage"].force_limit   # N, the bridge's default ceiling


def _node(executable: str, domain: int, *params: str):
    return start([bin_path(executable), "--ros-args", "-r", f"__ns:={NS}", *COMMON, *params], domain)


def _bridge(domain: int, port: int, *params: str):
    return _node("hardware_bridge", domain, "-p", f"bind_port:={port}", *params)


class Watcher:
    """Probe node: the bridge's /diagnostics values, encoder readings and commands."""

    def __init__(self, domain: int, name: str, readings: bool = True, namespace: str = "/") -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import WrenchStamped
        from sensor_msgs.msg import JointState
        self.probe = RosProbe(domain, name, namespace)
        self.diagnostics: list[tuple[float, dict, int]] = []  # (wall time, values, level)
        self.readings = {"motor": [], "carriage": []}        # (stamp ns, position m)
        self.commands: list[float] = []
        node, qos = self.probe.node, interface.stream_qos()
        node.create_subscription(DiagnosticArray, interface.DIAGNOSTICS, self._on_diagnostics, 10)
        for joint, topic in (("motor", interface.MOTOR_ENCODER), ("carriage", interface.CARRIAGE_ENCODER)):
            if not readings:
                break
            node.create_subscription(JointState, f"{NS}/{topic}",
                                     lambda m, j=joint: self.readings[j].append(
                                         (m.header.stamp.sec * 10**9 + m.header.stamp.nanosec,
                                          m.position[0])), qos)
        node.create_subscription(WrenchStamped, f"{NS}/{interface.COMMAND}",
                                 lambda m: self.commands.append(m.wrench.force.x), qos)
        # only a watcher that stands in for the controller publishes commands: the bridge takes
        # none while another node has a publisher on the topic
        self.command_publisher = node.create_publisher(
            WrenchStamped, f"{NS}/{interface.COMMAND}", qos) if name == interface.CONTROLLER_NODE else None

    def _on_diagnostics(self, message) -> None:
        for status in message.status:
            if status.name == BRIDGE:
                values = {kv.key: kv.value for kv in status.values}
                self.diagnostics.append((time.monotonic(), values, status.level))

    def values_after(self, moment: float, predicate=lambda v: True, timeout: float = 10.0) -> dict:
        """The first bridge diagnostics published after ``moment`` that satisfy ``predicate``."""
        found = []

        def ready():
            found[:] = [v for t, v, _ in self.diagnostics if t > moment and predicate(v)]
            return bool(found)
        assert self.probe.spin_until(ready, timeout), self.diagnostics[-1:] or "no bridge diagnostics"
        return found[0]

    def close(self) -> None:
        self.probe.close()


def _sample(sequence: int, session: int = 77, carriage: int = 0, motor: int = 0, status: int = 0):
    from stage_control.bridge import protocol
    return protocol.encode_sample(protocol.Sample(session, sequence, sequence * 1_000_000, motor,
                                                  carriage, status))


def _with_crc(body: bytes) -> bytes:
    return body + struct.pack("<I", zlib.crc32(body))


def test_bad_datagrams_are_counted_by_kind_and_dropped_and_commands_answer_the_newest_sample():
    from geometry_msgs.msg import WrenchStamped
    from stage_control.bridge import protocol
    domain, port = fresh_domain(), free_udp_port()
    bridge = _bridge(domain, port)
    watcher = Watcher(domain, interface.CONTROLLER_NODE, namespace=NS)  # its commands stand in for the controller's
    target = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    target.bind(("127.0.0.1", 0))
    target.settimeout(5.0)
    try:
        watcher.values_after(0.0, timeout=30.0)  # the bridge is up
        publisher = watcher.command_publisher
        assert watcher.probe.spin_until(lambda: publisher.get_subscription_count() >= 1, 10.0)
        # the bridge takes commands once it knows the probe's writer as the controller's
        watcher.values_after(time.monotonic(), lambda v: v["source_command"] == "controller")
        send = lambda data: target.sendto(data, ("127.0.0.1", port))  # noqa: E731
        for k in range(10):
            send(_sample(k, carriage=1000 + k, motor=-k))
        good = _sample(20)
        malformed = {
            "length": [b"", good[:20], good + b"x"],
            "magic": [b"ABCD" + good[4:]],
            "version": [good[:4] + b"\x07" + good[5:]],
            "checksum": [good[:-1] + bytes([good[-1] ^ 0xFF])],
            "type": [protocol.encode_command(protocol.Command(77, 3, protocol.MODE_VOLTAGE, 1.0))],
            "reserved": [_with_crc(good[:6] + b"\x01\x00" + good[8:52])],
        }
        for packets in malformed.values():
            for packet in packets:
                send(packet)
        fuzz = random.Random(12)
        for _ in range(200):
            send(bytes(fuzz.randrange(256) for _ in range(fuzz.choice((4, 36, 56, 60)))))
        send(_sample(12, carriage=1012))   # 10 and 11 are missing: 2 lost so far
        send(_sample(10, carriage=1010))   # arrives after 12: out of order, no longer lost
        send(_sample(5, carriage=5))       # a replay: duplicated
        send(_sample(12, carriage=1012))   # a replay: duplicated
        send(_sample(13, carriage=1013, motor=-13))
        sent_at = time.monotonic()
        values = watcher.values_after(sent_at, lambda v: v["received"] == "12")
        expected = {"received": 12, "lost": 1, "out_of_order": 1, "duplicated": 2,
                    "malformed": sum(map(len, malformed.values())) + 200, "highest_sequence": 13}
        assert {k: int(values[k]) for k in expected} == expected, values
        for kind, packets in malformed.items():
            assert int(values[f"malformed_{kind}"]) >= len(packets), (kind, values)
        # exactly the accepted samples reached the topics, in metres, stamped with target time
        carriage = watcher.readings["carriage"]
        assert [stamp for stamp, _ in carriage] == [k * 1_000_000 for k in (*range(10), 12, 13)]
        assert [round(x / 1e-9) for _, x in carriage] == [1000 + k for k in (*range(10), 12, 13)]
        assert watcher.readings["motor"][-1] == (13_000_000, pytest.approx(-13 * 1e-7, rel=1e-12))
        # a force command goes back as a voltage; a stamp that names no sample (5 s) answers
        # the newest, echoing session and sequence of sample 13
        command = WrenchStamped()
        command.header.stamp.sec = 5
        for force in (12.5, math.nan, -1e9):
            command.wrench.force.x = force
            publisher.publish(command)
        answers = [protocol.decode(target.recv(64)) for _ in range(3)]
        assert all(isinstance(a, protocol.Command) for a in answers), answers
        assert [(a.session, a.sequence, a.mode) for a in answers] == [(77, 13, 1)] * 3
        assert answers[0].value == pytest.approx(12.5 * I / (G_M * K_T), rel=1e-12)
        assert answers[1].value == 0.0          # non-finite force: the safe 0 V
        # clamped to the stage's force ceiling (188.5 N = 0.64 V), inside the +-10 V range
        assert answers[2].value == pytest.approx(-FORCE_LIMIT * I / (G_M * K_T), rel=1e-12)
        values = watcher.values_after(time.monotonic(), lambda v: v["commands_sent"] == "3")
        assert int(values["commands_non_finite"]) == 1 and int(values["commands_clamped"]) == 1
        # a command stamped with a sample's stamp answers that sample; 11 never arrived
        for sample in (9, 11, 2):
            command.header.stamp.sec, command.header.stamp.nanosec = 0, sample * 1_000_000
            command.wrench.force.x = float(sample)
            publisher.publish(command)
        answers = [protocol.decode(target.recv(64)) for _ in range(3)]
        assert [(a.sequence, round(a.value * G_M * K_T / I, 9)) for a in answers] == \
            [(9, 9.0), (13, 11.0), (2, 2.0)], answers
        values = watcher.values_after(time.monotonic(), lambda v: v["commands_sent"] == "6")
        assert (int(values["commands_matched"]), int(values["commands_unknown_sample"])) == (2, 4)
        # another node's commands (issue 22): dropped and counted, nothing goes to the target
        import rclpy
        forger = rclpy.create_node("forger", context=watcher.probe.context)
        watcher.probe.executor.add_node(forger)
        forged = forger.create_publisher(WrenchStamped, f"{NS}/{interface.COMMAND}",
                                         interface.stream_qos())
        assert watcher.probe.spin_until(lambda: forged.get_subscription_count() >= 1, 10.0)
        watcher.values_after(time.monotonic(), lambda v: v["source_command"] != "controller")
        command.wrench.force.x = 5000.0
        for _ in range(5):
            forged.publish(command)
        values = watcher.values_after(time.monotonic(), lambda v: int(v["untrusted_command"]) >= 5)
        assert values["commands_sent"] == "6", values
        target.settimeout(0.5)
        with pytest.raises(TimeoutError):
            target.recv(64)
        assert bridge.poll() is None
    finally:
        target.close()
        watcher.close()
        code, _, err = stop(bridge)
    assert code == 0, err


def test_binding_a_network_address_needs_allow_non_loopback():
    domain = fresh_domain()
    bridge = _bridge(domain, free_udp_port(), "-p", "bind_address:=0.0.0.0")
    code, _, err = stop(bridge, timeout=30.0) if not wait_until(
        lambda: bridge.poll() is not None, 30.0) else (bridge.returncode, "", bridge.stderr.read())
    assert code == 2, err
    assert "bind_address='0.0.0.0'" in err and "allow_non_loopback" in err, err


def test_injected_loss_shows_in_diagnostics_with_the_emulators_count():
    domain, port = fresh_domain(), free_udp_port()
    bridge = _bridge(domain, port)
    watcher = Watcher(domain, "bridge_loss_probe")
    emulator = None
    try:
        watcher.values_after(0.0, timeout=30.0)
        emulator = Emulator(domain, port, "--loss-rate", "0.05", "--seed", "4")
        assert emulator.wait_for(lambda r: r["samples_taken"] >= 1500, 60.0), emulator.lines[-1:]
        final = emulator.stop()
        stopped_at = time.monotonic()
        dropped = final["dropped_sequences"]
        assert final["samples_dropped"] == len(dropped) > 0
        values = watcher.values_after(stopped_at, lambda v: int(v["received"]) == final["samples_sent"])
        # the bridge sees a gap only before a sample that arrived: count the drops inside its stream
        first = min(set(range(final["samples_taken"])) - set(dropped))
        highest = int(values["highest_sequence"])
        inside = [s for s in dropped if first < s < highest]
        assert int(values["lost"]) == len(inside), (values["lost"], len(inside))
        assert highest <= final["sequence"]
        assert int(values["duplicated"]) == int(values["out_of_order"]) == int(values["malformed"]) == 0
    finally:
        if emulator is not None and emulator.process.poll() is None:
            emulator.stop()
        watcher.close()
        code, _, err = stop(bridge)
    assert code == 0, err


# -- the whole chain: controller (realtime) -> bridge -> UDP -> emulator -------------------
MOVES = (1.0e-6,)   # m: one 1 um move (the shipped, composed setup: test_bridge_loop.py)
BAND = 1.0e-8                   # m, the nano_stage band
MOVE_SETTINGS = {"strategy": "reset_pid", "alpha": 1.0, "goal_timeout": 120.0}
EXCURSION_LIMIT = 1.0e-4        # m, as every shipped nano config sets it
#: The chain's emulator answers in lockstep (``--lockstep``): each sample waits for the command
#: that answers it, so the move runs as the lockstep simulation does whatever the machine's
#: delays, and bridge and controller run at normal scheduling beside the other tests.  Their
#: realtime timing is the benchmark's (bench/bridge.py) and msg_docs/bridge.md's: at normal
#: scheduling beside a busy loop the round trip was 2-60 ms and the move swung +-0.4 mm at the
#: force limit for 70 s; at SCHED_FIFO 40, as nano_stage_bridge.yaml asks, it settled in
#: 0.33-0.90 s, but the three processes then took about 1.7 of this machine's 2 cores from
#: every other test for the module's minute (bridge 70 %, controller 63 %, emulator 45 %, ps).
CHAIN_EMULATOR = ("--lockstep", "--watchdog-periods", "200")


def _moves_one(client, target, attempts: int = 3) -> list[dict]:
    """One move's result.  A machine stall long enough to fault the controller on a silent
    encoder (seen at load averages above 10 on this 2-core machine) is not the move's doing:
    the fault is cleared and the move tried again, at most ``attempts`` times."""
    failures = []
    for attempt in range(1, attempts + 1):
        answer = client.request_move(target, timeout=30.0, **MOVE_SETTINGS)
        if not answer.accepted and "encoder silent" in answer.reason:
            failures.append(answer.reason)
            assert client.cancel()[0]
            continue
        assert answer.accepted, answer.reason
        if answer.goal_id is None:  # accepted, but its announcement did not come in time
            failures.append(answer.reason)
            client.cancel()
            continue
        result = client.wait_result(answer.goal_id, 180.0)
        assert result is not None, f"no result for the move to {target} m"
        if result["code"] == interface.FAULT and "encoder silent" in result["message"]:
            failures.append(result["message"])
            assert client.cancel()[0]
            continue
        return [{**result, "attempts": attempt}]
    pytest.fail(f"the move to {target} m failed {attempts} times: {failures}")


@pytest.fixture(scope="module")
def chain():
    """Emulator (lockstep, :data:`CHAIN_EMULATOR`) + bridge + the real controller node in
    realtime mode, one set for the tests below."""
    from stage_control.nodes.client import StageClient
    domain, port = fresh_domain(), free_udp_port()
    bridge = _bridge(domain, port)
    controller = _node("controller_node", domain, "-p", "mode:=realtime",
                       "-p", f"stale_timeout:={STALE_TIMEOUT}",
                       "-p", f"excursion_limit:={EXCURSION_LIMIT}")
    watcher = Watcher(domain, "chain_probe")
    client = StageClient(watcher.probe.node, namespace=NS, executor=watcher.probe.executor)
    emulator = None
    try:
        assert client.wait_for_server(30.0)
        watcher.values_after(0.0, timeout=30.0)
        emulator = Emulator(domain, port, *CHAIN_EMULATOR)
        assert watcher.probe.spin_until(lambda: len(watcher.commands) > 10, 30.0), emulator.lines[-1:]
        assert emulator.wait_for(lambda r: r["commands_applied"] > 10, 10.0), emulator.lines[-1:]
        yield {"domain": domain, "bridge": bridge, "controller": controller, "watcher": watcher,
               "client": client, "emulator": emulator}
    finally:
        watcher.close()
        if controller.poll() is None:
            os.kill(controller.pid, signal.SIGCONT)
        stop(controller)
        if emulator is not None and emulator.process.poll() is None:
            emulator.stop()
        code, _, err = stop(bridge)
        assert code == 0, err


class TestChain:
    """Order matters: the move first, then the controller is silenced."""

    def test_a_move_through_bridge_and_emulator_settles(self, chain):
        """Bridge and controller as two processes (the shipped setup composes them; its bag is
        compared with the lockstep simulation in test_bridge_loop.py).  The controller runs in
        realtime mode; the emulator answers in lockstep (:data:`CHAIN_EMULATOR`), so the move
        does not depend on the machine's delays.  That it settles in the band is asserted."""
        client, emulator, watcher = chain["client"], chain["emulator"], chain["watcher"]
        bridged = [_moves_one(client, target)[0] for target in MOVES]
        for result in bridged:
            assert result["code"] == interface.SUCCEEDED, result
            assert abs(result["final_error_m"]) <= BAND, result
        # the readings on the topic are the emulator's true positions quantised to 1 nm: each
        # report (10 a second) that the probe has the reading of is compared; a busy probe
        # drops most of the 1 kHz readings (best effort), so it listens until five have matched
        readings: dict[int, float] = {}   # stamp ns -> position, taken in as they come
        taken, checked = [0], []

        def compare_reports() -> bool:
            arrived = watcher.readings["carriage"]
            readings.update(arrived[taken[0]:])
            taken[0] = len(arrived)
            checked[:] = [(readings[r["sequence"] * 1_000_000], r["carriage_position_m"])
                          for r in list(emulator.lines) if r.get("event") == "report"
                          and r["sequence"] * 1_000_000 in readings]
            return len(checked) >= 5

        assert watcher.probe.spin_until(compare_reports, 60.0), len(checked)
        for reading, true_position in checked:
            assert abs(reading - true_position) <= 0.5e-9 + 1e-15, (reading, true_position)
        print(f"settling times: {[r['settling_time_s'] for r in bridged]}; resets: "
              f"{[r['resets'] for r in bridged]}")
        # the 1 Hz report reaches a probe busy with the 1 kHz readings late under load (none in
        # 10 s once, in a full run, as in the watchdog test below)
        values = watcher.values_after(time.monotonic(), timeout=30.0)
        assert int(values["malformed"]) == int(values["duplicated"]) == 0, values
        # loopback, no loss injected; a starved receiver on a loaded machine may still see the
        # kernel drop a few datagrams from its full socket buffer (counted, never silent)
        assert int(values["lost"]) <= 0.01 * int(values["received"]), values
        # commands carry the sequence of their own sample: the controller stamps each with the
        # stamp of the reading it answers
        assert int(values["commands_matched"]) >= 0.95 * int(values["commands_sent"]) > 0, values
        print("bridge diagnostics:", {k: values[k] for k in (
            "received", "late", "commands_sent", "commands_matched", "commands_unknown_sample")})
        # the command voltage became the controller's force again inside the emulator: a recent
        # report's force is one the controller sent (the probe may have missed a few commands
        # while it did not spin, so not necessarily the newest report's)
        def reported_force_was_sent() -> bool:
            sent = np.asarray(watcher.commands)
            reports = [line for line in emulator.lines if line.get("event") == "report"][-20:]
            return any(np.min(np.abs(sent - r["commanded_force_N"]))
                       <= 1e-12 * max(abs(r["commanded_force_N"]), 1.0) for r in reports)
        assert watcher.probe.spin_until(reported_force_was_sent, 10.0), (
            emulator.latest().get("commanded_force_N"), watcher.commands[-5:])

    def test_a_silent_controller_makes_the_emulator_force_zero_within_its_watchdog(self, chain):
        emulator, controller, watcher = chain["emulator"], chain["controller"], chain["watcher"]
        assert emulator.wait_for(lambda r: not r["watchdog_active"], 10.0), emulator.latest()
        trips = emulator.latest()["watchdog_trips"]
        controller.send_signal(signal.SIGSTOP)  # the ROS side falls silent, the bridge runs on
        try:
            assert emulator.wait_for(lambda r: r["watchdog_trips"] > trips and r["watchdog_active"],
                                     20.0), emulator.latest()
            report = emulator.latest()
            assert report["force_N"] == 0.0
            periods = report["watchdog_periods"]
            # zero force from the period after the last command had been held for N periods
            assert report["watchdog_trip_sequence"] - report["last_command_period"] == periods + 1
            later = len(emulator.lines)
            assert wait_until(lambda: len(emulator.lines) > later + 2, 5.0)
            assert emulator.latest()["force_N"] == 0.0 and emulator.latest()["watchdog_active"]
            # the 1 Hz report can reach a probe busy with the 1 kHz readings late under load (once, in
            # a full run: none within 10 s); the emulator's own report above already showed the trip
            values = watcher.values_after(time.monotonic(), lambda v: "watchdog" in v["target_status"],
                                          timeout=30.0)
            assert int(values["target_watchdog_trips"]) >= 1
            assert chain["bridge"].poll() is None
        finally:
            os.kill(controller.pid, signal.SIGCONT)


def test_emulator_refuses_bad_options_naming_them(capsys):
    """The console script's own main, in process (its refusals come from argparse, before any
    socket or plant exists)."""
    from stage_control.cli.target_emulator import main
    refusals = {"--loss-rate": ["--loss-rate", "2"], "--watchdog-periods": ["--watchdog-periods", "0"],
                "--port": ["--port", "70000"], "--allow-non-loopback": ["--bind", "10.1.2.3"],
                "--torque-constant": ["--torque-constant", "nan"],
                "--realtime-priority": ["--realtime-priority", "100"]}
    for named, arguments in refusals.items():
        with pytest.raises(SystemExit) as exit_status:
            main(arguments)
        err = capsys.readouterr().err
        assert exit_status.value.code == 2, (named, err)
        assert named in err, (named, err)