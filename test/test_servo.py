"""The servo mode's pieces without ROS: the compiled law per sample against the controller classes,
the ring of records, the reference program, and the loop against the emulated target sample by
sample (a lockstep of real datagrams on loopback) against the lockstep simulation."""
import math
import socket
import time

import numpy as np
import pytest

from stage_control.bridge import protocol
from stage_control.bridge.amplifier import AmplifierGains
from stage_control.bridge.link import SampleGate
from stage_control.bridge.servo_loop import ServoLoop
from stage_control.bridge.servo_process import ServoProcess, ServoSettings
from stage_control.bridge.target import EmulatedTarget
from stage_control.controllers import Measurement, ReferenceSample, make_controller
from stage_control.metrics import compute_metrics
from stage_control.reference import FourthOrderReference, MotionLimits, StepReference
from stage_control.servo import (
    R_CARRIAGE, R_EVENT, R_FAULT, R_FORCE, R_INTEGRAL, R_MOTOR, R_REFERENCE, R_REFERENCE_VELOCITY,
    R_SEQUENCE, R_TIME, RECORD_FIELDS, RecordRing, ReferenceProgram,
    ServoLaw)
from stage_control.simulation import build_scenario, simulate
from bridge_helpers import Emulator, realtime_core, realtime_cpu
from stage_sim.presets import PRESETS, at_rate

NANO = PRESETS["nano_stage"]
NANO_10K = at_rate(NANO, 10_000.0)


@pytest.mark.parametrize("strategy", ["pd", "pid", "reset_pid", "damped_reset", "switched"])
def test_the_compiled_step_equals_the_controller_class_sample_by_sample(strategy):
    # readings of a simulated move (resets, stick, switching included), fed to both
    # long enough for the jumps where there are any (the first reset comes after 0.3 s)
    scenario = build_scenario(NANO_10K, strategy, duration=1.5 if strategy in ("reset_pid", "switched")
                              else 0.5)
    trace = simulate(scenario)
    law = ServoLaw(scenario.controller, scenario.sample_time)
    controller = make_controller(scenario.controller, scenario.sample_time)
    out = np.zeros(len(RECORD_FIELDS))
    events = 0
    for k, t in enumerate(trace.time):
        measurement = Measurement(float(t), float(trace.measured_load[k]), float(trace.measured_motor[k]))
        reference = ReferenceSample(float(trace.reference[k]), float(trace.reference_velocity[k]))
        expected = controller.update(measurement, reference)
        law.step(measurement.load_position, measurement.motor_position, reference.position,
                 reference.velocity, out)
        assert out[R_FORCE] == pytest.approx(expected.force, rel=1e-12, abs=1e-12), k
        assert out[R_INTEGRAL] == pytest.approx(expected.integral, rel=1e-12, abs=1e-12), k
        assert (out[R_EVENT] != 0) == (expected.event is not None), k
        events += expected.event is not None
    assert law.integral == pytest.approx(controller.integral, rel=1e-12, abs=1e-12)
    if strategy in ("reset_pid", "switched"):
        assert events > 0   # the comparison saw the jumps


def test_a_non_finite_reading_gives_zero_force_and_a_fault_with_the_state_kept():
    law = ServoLaw(build_scenario(NANO_10K, "pid").controller, NANO_10K.sample_time, integral=2.0)
    out = np.zeros(len(RECORD_FIELDS))
    law.step(math.nan, 0.0, 1e-6, 0.0, out)
    assert out[R_FORCE] == 0.0 and out[R_FAULT] == 1.0 and law.integral == 2.0


def test_a_preset_at_another_rate_keeps_its_integration_step():
    assert (NANO_10K.sample_time, NANO_10K.substeps, NANO_10K.plant) == (1e-4, 1, NANO.plant)
    assert at_rate(NANO, 1000.0) is NANO
    assert EmulatedTarget("nano_stage", rate=2000.0).substeps == 5
    with pytest.raises(ValueError, match=r"rate=3000: .* 10000 Hz divided by a whole number"):
        at_rate(NANO, 3000.0)
    with pytest.raises(ValueError, match="rate=20000"):
        at_rate(NANO, 20000.0)


def test_bad_settings_are_refused_by_name():
    config = build_scenario(NANO_10K, "pid").controller
    with pytest.raises(ValueError, match="sample_time"):
        ServoLaw(config, 0.0)
    with pytest.raises(ValueError, match="integral"):
        ServoLaw(config, 1e-4, integral=math.inf)
    with pytest.raises(ValueError, match="capacity"):
        RecordRing(1)


def test_the_ring_keeps_order_across_the_wrap_and_counts_what_it_cannot_keep():
    ring = RecordRing(4)
    taken = []
    for k in range(10):
        row = ring.slot()
        row[R_SEQUENCE] = k
        ring.commit()
        if k % 3 == 2:
            taken += list(ring.drain()[:, R_SEQUENCE])
    taken += list(ring.drain()[:, R_SEQUENCE])
    assert taken == list(range(10)) and ring.dropped == 0
    for k in range(6):   # nobody drains: the last two do not fit, and nothing is overwritten
        row = ring.slot()
        if row is not None:
            row[R_SEQUENCE] = 100 + k
            ring.commit()
    assert ring.dropped == 2 and ring.high_water == 4
    # a bounded drain takes the oldest and leaves the rest, across the wrap
    assert list(ring.drain(3)[:, R_SEQUENCE]) == [100, 101, 102]
    assert list(ring.drain(3)[:, R_SEQUENCE]) == [103] and len(ring.drain(3)) == 0


def test_the_reference_program_is_the_reference_at_the_sample_times_then_holds():
    reference = FourthOrderReference(0.0, 1e-3, MotionLimits(), start_time=0.01)
    sample_time = 1e-4
    program = ReferenceProgram.sampled(reference, 100, sample_time)
    for k in (100, 150, 1000, int(reference.end_time / sample_time)):
        expected = reference.sample(k * sample_time)
        assert program.at(k) == pytest.approx((expected.position, expected.velocity), abs=1e-15)
    assert program.at(10**7) == (1e-3, 0.0)
    assert ReferenceProgram.hold_at(2e-6).at(5) == (2e-6, 0.0)
    # a program reaches the loop before its first sample: until then the old position holds
    # (a step's target came early by the program's lead, 0.1 s, once)
    step = ReferenceProgram.sampled(StepReference(0.0, 1e-6, start_time=100 * sample_time), 100,
                                    sample_time)
    assert step.at(99) == (0.0, 0.0) and step.at(100) == (1e-6, 0.0)
    assert ReferenceProgram.hold_at(2e-6).standing and not step.standing


def test_a_program_that_reaches_the_loop_after_its_first_sample_starts_at_the_next_one():
    # a move's reference must not jump into its middle when the owner's program came late
    scenario = build_scenario(NANO_10K, "reset_pid")
    target = EmulatedTarget("nano_stage", rate=10_000.0, session=9)
    move = ReferenceProgram.sampled(FourthOrderReference(0.0, 1e-4, MotionLimits(), start_time=3e-4),
                                    3, scenario.sample_time)

    def prepare(k, loop):
        if k == 8:   # five samples after the program's first
            loop.take_program(move)
        if k == 9:
            loop.take_program(ReferenceProgram.hold_at(0.0))   # a standing program is never late
            loop.take_program(move.delayed_to(20))
    records, loop = _lockstep_servo(target, ReferenceProgram.hold_at(0.0),
                                    ServoLaw(scenario.controller, scenario.sample_time), 30,
                                    prepare=prepare)
    references = records[:, R_REFERENCE]
    assert np.all(references[:8] == 0.0)
    assert references[8] == move.positions[0] and references[9] == move.before  # from its start
    assert references[20] == move.positions[0] and references[21] == move.positions[1] > 0.0
    assert loop.counts["programs_late"] == 1 and loop.counts["program_delay_samples"] == 5
    with pytest.raises(ValueError, match="finite"):
        ReferenceProgram(0, np.array([math.nan]), np.zeros(1))


def _lockstep_servo(target: EmulatedTarget, program: ReferenceProgram, law: ServoLaw, samples: int,
                    stale_samples: int = 100, prepare=None):
    """Drive the target tick by tick; each SAMPLE goes over loopback to the servo loop, its COMMAND
    back to the target before the next tick.  Returns the records and the loop."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as host, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as device:
        host.bind(("127.0.0.1", 0))
        device.bind(("127.0.0.1", 0))
        host.settimeout(5.0)
        device.settimeout(5.0)
        ring = RecordRing(samples + 1)
        loop = ServoLoop(host, SampleGate(2 * target.sample_time), target.gains,
                         (target.preset.motor_encoder.resolution, target.preset.load_encoder.resolution),
                         target.sample_time, ring, law, program, stale_samples)
        for k in range(samples):
            if prepare is not None:
                prepare(k, loop)
            packet = target.tick(float(k))
            device.sendto(packet, host.getsockname())
            data, source = host.recvfrom(2048)
            # on schedule: the arrival as the sample's own time, so the loop is never late
            loop.on_datagram(data, source, packet_time(data))
            target.receive(device.recv(2048), float(k))
        return ring.drain(), loop


def packet_time(data: bytes) -> float:
    return protocol.decode(data).target_time_ns * 1e-9


def test_the_servo_loop_through_the_emulated_target_equals_the_lockstep_simulation():
    # a 1 um reset-PID move at 10 kHz: same settling, resets and overshoot within 1 sample and 1 nm
    scenario = build_scenario(NANO_10K, "reset_pid", duration=2.5)
    expected = simulate(scenario)
    gains = AmplifierGains(force_limit=NANO.force_limit)
    target = EmulatedTarget("nano_stage", gains, rate=10_000.0, session=7)
    program = ReferenceProgram.sampled(StepReference(scenario.start, scenario.target), 0,
                                       scenario.sample_time)
    records, loop = _lockstep_servo(target, program, ServoLaw(scenario.controller, scenario.sample_time),
                                    scenario.samples)
    assert target.counters["commands_applied"] == scenario.samples and loop.fault == ""
    np.testing.assert_allclose(records[:, R_FORCE], expected.force, rtol=1e-9, atol=1e-9)
    time = records[:, R_SEQUENCE] * scenario.sample_time
    got = compute_metrics(time, records[:, R_CARRIAGE], scenario.target, scenario.start, 0.0,
                          scenario.band, scenario.dwell, resets=int(np.count_nonzero(records[:, R_EVENT])))
    want = compute_metrics(expected.time, expected.measured_load, scenario.target, scenario.start, 0.0,
                           scenario.band, scenario.dwell,
                           resets=sum(e.kind == "reset" for e in expected.events))
    assert want.settled and want.resets > 0
    assert got.settled and abs(got.settling_time_s - want.settling_time_s) <= scenario.sample_time
    assert got.resets == want.resets
    assert abs(got.overshoot_m - want.overshoot_m) <= 1e-9


def test_faults_hold_zero_newtons_until_cleared():
    scenario = build_scenario(NANO_10K, "pid")
    target = EmulatedTarget("nano_stage", AmplifierGains(force_limit=NANO.force_limit),
                            rate=10_000.0, session=3)
    program = ReferenceProgram.hold_at(1e-6)     # a standing error: the law pushes
    fresh = ServoLaw(scenario.controller, scenario.sample_time)

    def prepare(k, loop):
        if k == 5:
            loop.trip("divergence found by the owner")
        if k == 10:
            loop.clear(ServoLaw(scenario.controller, scenario.sample_time))
    records, loop = _lockstep_servo(target, program, fresh, 15, prepare=prepare)
    forces = records[:, R_FORCE]
    assert np.all(forces[:5] != 0.0) and np.all(forces[5:10] == 0.0) and np.all(forces[10:] != 0.0)
    assert np.all(records[5:10, R_FAULT] == 1.0) and loop.counts["faults"] == 1


def test_an_encoder_fault_and_a_silent_target_fault_the_loop():
    scenario = build_scenario(NANO_10K, "pid")
    target = EmulatedTarget("nano_stage", rate=10_000.0, session=3)
    records, loop = _lockstep_servo(target, ReferenceProgram.hold_at(0.0),
                                    ServoLaw(scenario.controller, scenario.sample_time), 3)
    data = protocol.encode_sample(protocol.Sample(3, 3, 300_000, 0, 0,
                                                  status=protocol.STATUS_ENCODER_FAULT))
    loop.on_datagram(data, ("127.0.0.1", 9), 3e-4)
    assert "non-finite" in loop.fault
    loop.clear(ServoLaw(scenario.controller, scenario.sample_time))
    loop.on_silence(3e-4 + 0.5)
    assert "silent" in loop.fault and "stale_samples=100" in loop.fault


def test_a_loop_that_finds_its_samples_waiting_for_more_than_stale_samples_faults():
    scenario = build_scenario(NANO_10K, "pid")
    target = EmulatedTarget("nano_stage", rate=10_000.0, session=3)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as host:
        host.bind(("127.0.0.1", 0))
        loop = ServoLoop(host, SampleGate(2e-4), target.gains, (1e-7, 1e-9), 1e-4, RecordRing(64),
                         ServoLaw(scenario.controller, 1e-4), ReferenceProgram.hold_at(0.0), 20)
        for k in range(40):   # from sample 10 on every sample was queued when the loop came
            data = target.tick(0.0)
            loop.on_datagram(data, ("127.0.0.1", 9), packet_time(data) + 5e-3 * (k >= 5),
                             queued=k >= 10)
            if k < 30:
                assert loop.fault == "", k
        assert "behind" in loop.fault and loop.behind == 30
        assert loop.gate.counts["late"] == 35   # the target's lateness is counted, not a fault


def test_the_loop_in_its_own_process_answers_as_in_process_and_takes_its_owners_settings():
    scenario = build_scenario(NANO_10K, "reset_pid")
    gains = AmplifierGains(force_limit=NANO.force_limit)
    samples = 90

    def fresh():
        return ServoLaw(scenario.controller, scenario.sample_time)

    def in_process_settings(k, loop):   # what the owner below does, on the loop in process
        if k == 40:
            loop.program = ReferenceProgram.hold_at(2e-6)
        if k == 60:
            loop.trip("owner's fault")
        if k == 70:
            loop.clear(fresh())
    in_process, _ = _lockstep_servo(EmulatedTarget("nano_stage", gains, rate=10_000.0, session=5),
                                    ReferenceProgram.hold_at(1e-6), fresh(), samples,
                                    prepare=in_process_settings)
    settings = ServoSettings("127.0.0.1", 0, gains, NANO.motor_encoder.resolution,
                             NANO.load_encoder.resolution, scenario.sample_time, 1.0, 10**6, 16)
    servo = ServoProcess(settings, fresh(), ReferenceProgram.hold_at(1e-6))
    servo.start()
    target = EmulatedTarget("nano_stage", gains, rate=10_000.0, session=5)
    records = []
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as device:
            device.bind(("127.0.0.1", 0))
            device.settimeout(10.0)
            for k in range(samples):
                if k == 40:
                    servo.set_program(ReferenceProgram.hold_at(2e-6))
                if k == 60:
                    servo.trip("owner's fault")
                if k == 70:
                    servo.clear(fresh())
                device.sendto(target.tick(float(k)), servo.address)
                target.receive(device.recv(2048), float(k))
                records.extend(servo.drain())   # a 16-record ring: drained as it goes
        # the loop commits a record after it sent the command: the last one may come after it
        deadline = time.monotonic() + 10.0
        while servo.ring.written < samples and time.monotonic() < deadline:
            time.sleep(0.001)
        records.extend(servo.drain())
        records = np.array(records)
        np.testing.assert_array_equal(records[:, R_FORCE], in_process[:, R_FORCE])
        np.testing.assert_array_equal(records[:, R_REFERENCE], in_process[:, R_REFERENCE])
        assert np.all(records[60:70, R_FORCE] == 0.0) and np.all(records[70:, R_FAULT] == 0.0)
        assert servo.ring.dropped == 0
    finally:
        servo.stop()
    assert not servo.alive


def test_a_servo_process_that_cannot_bind_says_why():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        settings = ServoSettings("127.0.0.1", taken.getsockname()[1], AmplifierGains(), 1e-7, 1e-9,
                                 1e-4, 2e-4, 100, 16)
        servo = ServoProcess(settings, ServoLaw(build_scenario(NANO_10K, "pid").controller, 1e-4),
                             ReferenceProgram.hold_at(0.0))
        with pytest.raises(ValueError, match="bind_port=.*cannot bind"):
            servo.start()


def test_a_move_through_the_emulator_process_at_10_khz_records_the_laws_answer_to_every_sample():
    # stage-target-emulator --rate 10000 --lockstep and the loop's process, both at SCHED_FIFO on
    # one core, the loop above the emulator (below it, the emulator's next sample would come
    # while the loop still records the last, every time: "behind"): each record is the controller's answer to that sample's readings, and with every command
    # in before the next sample the move is the lockstep simulation's
    scenario = build_scenario(NANO_10K, "reset_pid", duration=2.5)
    gains = AmplifierGains(force_limit=NANO.force_limit)
    settings = ServoSettings("127.0.0.1", 0, gains, NANO.motor_encoder.resolution,
                             NANO.load_encoder.resolution, scenario.sample_time,
                             2 * scenario.sample_time, 1000, 2 * scenario.samples,
                             realtime_priority=50, cpu=realtime_cpu())
    servo = ServoProcess(settings, ServoLaw(scenario.controller, scenario.sample_time),
                         ReferenceProgram.sampled(StepReference(scenario.start, scenario.target), 0,
                                                  scenario.sample_time))
    with realtime_core():   # the emulator and the loop on the realtime core, no other setup there
        servo.start()
        emulator, chunks = None, []
        try:
            emulator = Emulator(0, servo.address[1], "--rate", "10000", "--lockstep",
                                "--realtime-priority", "45", "--watchdog-periods", "2000", "--session", "11")
            deadline = time.monotonic() + 60.0
            while time.monotonic() < deadline and not (
                    chunks and chunks[-1].size and chunks[-1][-1, R_SEQUENCE] >= scenario.samples - 1):
                time.sleep(0.01)   # the ring is drained as a node's timer would
                chunks.append(servo.drain())
            status = servo.status()
            while time.monotonic() < deadline and status.get("received", -1) < len(np.concatenate(chunks)):
                time.sleep(0.01)
                status = servo.status()   # the answer to a request comes with the loop's next sample
            dropped = servo.ring.dropped
            report = emulator.stop()
        finally:
            if emulator is not None and emulator.process.poll() is None:
                emulator.stop()
            servo.stop()
    records = np.concatenate(chunks)
    records = records[records[:, R_SEQUENCE] < scenario.samples]
    sequences = records[:, R_SEQUENCE]
    assert sequences[-1] == scenario.samples - 1, "the run did not reach its end"
    # every sample recorded, or lost on the way and counted by the gate; none dropped by the ring
    assert np.all(np.diff(sequences) > 0) and dropped == 0
    assert len(records) + status["lost"] >= scenario.samples
    # a loop that could not keep the rate faulted (named in its status): 0 N from there on
    faulted = np.flatnonzero(records[:, R_FAULT])
    first_fault = int(faulted[0]) if faulted.size else len(records)
    assert status["fault"] != "" or not faulted.size
    assert np.all(records[first_fault:, R_FORCE] == 0.0)
    assert np.all(records[first_fault:, R_FAULT] == 1.0)
    controller = make_controller(scenario.controller, scenario.sample_time)
    for row in records[:first_fault]:   # the controller class on the recorded readings
        expected = controller.update(Measurement(row[R_TIME], row[R_CARRIAGE], row[R_MOTOR]),
                                     ReferenceSample(row[R_REFERENCE], row[R_REFERENCE_VELOCITY]))
        assert row[R_FORCE] == pytest.approx(expected.force, rel=1e-12, abs=1e-12), row[R_SEQUENCE]
    time_s = sequences * scenario.sample_time
    got = compute_metrics(time_s, records[:, R_CARRIAGE], scenario.target, scenario.start, 0.0,
                          scenario.band, scenario.dwell, resets=int(np.count_nonzero(records[:, R_EVENT])))
    late = report["commands_late"]
    if late or status["lost"] or faulted.size:
        pytest.skip(f"{late} commands late, {status['lost']} samples lost, fault "
                    f"{status['fault'] or 'none'} [{servo.scheduling_problem}] (load average "
                    f"{' '.join(open('/proc/loadavg').read().split()[:3])}): not a lockstep run, "
                    "so it is not compared with the lockstep simulation")
    expected = simulate(scenario)
    want = compute_metrics(expected.time, expected.measured_load, scenario.target, scenario.start, 0.0,
                           scenario.band, scenario.dwell,
                           resets=sum(e.kind == "reset" for e in expected.events))
    assert got.settled and abs(got.settling_time_s - want.settling_time_s) <= scenario.sample_time
    assert got.resets == want.resets and abs(got.overshoot_m - want.overshoot_m) <= 1e-9
