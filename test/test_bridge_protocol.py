"""Bridge protocol, sequence accounting, amplifier conversion and the target's logic, in process.

Expected values come from the byte tables of msg_docs/bridge_protocol.md written out by
hand (struct offsets), from Sec. 2.2.1 with the numbers put in, or from counting.
"""
from __future__ import annotations

import math
import struct
import zlib

import pytest
from hypothesis import given, settings, strategies as st

from stage_control.bridge import protocol
from stage_control.bridge.amplifier import AmplifierGains
from stage_control.bridge.link import (
    ACCEPTED, DUPLICATE, OUT_OF_ORDER, RESYNC_AFTER, SEQUENCE_WINDOW, LatenessDetector,
    RollingStats, SequenceTracker, percentile)
from stage_control.bridge.target import EmulatedTarget
from stage_sim.encoder import Encoder
from stage_sim.integrator import MoreauStepper
from stage_sim.presets import get_preset

SAMPLE = protocol.Sample(session=0xDEADBEEF, sequence=2**40 + 7, target_time_ns=123_456_789_012,
                         motor_counts=-12, carriage_counts=2**62, status=0b101, rtt_ns=654_321)
COMMAND = protocol.Command(session=0xDEADBEEF, sequence=99, mode=protocol.MODE_VOLTAGE, value=-1.25)


def _with_crc(body: bytes) -> bytes:
    return body + struct.pack("<I", zlib.crc32(body))


# -- layout and round trip ----------------------------------------------------------------
def test_sample_layout_matches_the_documented_byte_table():
    data = protocol.encode_sample(SAMPLE)
    assert len(data) == 56
    assert data[0:4] == b"STGB" and data[4] == 1 and data[5] == 1 and data[6:8] == b"\0\0"
    assert int.from_bytes(data[8:12], "little") == 0xDEADBEEF
    assert int.from_bytes(data[12:16], "little") == 0b101
    assert int.from_bytes(data[16:24], "little") == 2**40 + 7
    assert int.from_bytes(data[24:32], "little") == 123_456_789_012
    assert int.from_bytes(data[32:40], "little", signed=True) == -12
    assert int.from_bytes(data[40:48], "little", signed=True) == 2**62
    assert int.from_bytes(data[48:52], "little") == 654_321
    assert int.from_bytes(data[52:56], "little") == zlib.crc32(data[:52])
    assert protocol.decode(data) == SAMPLE


def test_command_layout_matches_the_documented_byte_table():
    data = protocol.encode_command(COMMAND)
    assert len(data) == 36
    assert data[0:4] == b"STGB" and data[4] == 1 and data[5] == 2 and data[6] == 1 and data[7] == 0
    assert int.from_bytes(data[8:12], "little") == 0xDEADBEEF
    assert data[12:16] == b"\0\0\0\0"
    assert int.from_bytes(data[16:24], "little") == 99
    assert struct.unpack("<d", data[24:32])[0] == -1.25
    assert int.from_bytes(data[32:36], "little") == zlib.crc32(data[:32])
    assert protocol.decode(data) == COMMAND


@given(st.integers(0, 2**32 - 1), st.integers(0, 2**64 - 1), st.integers(0, 2**64 - 1),
       st.integers(-2**63, 2**63 - 1), st.integers(-2**63, 2**63 - 1), st.integers(0, 2**32 - 1),
       st.integers(0, 2**32 - 1))
@settings(max_examples=200, deadline=None)
def test_every_sample_round_trips(session, sequence, time_ns, motor, carriage, status, rtt):
    sample = protocol.Sample(session, sequence, time_ns, motor, carriage, status, rtt)
    assert protocol.decode(protocol.encode_sample(sample)) == sample


@given(st.integers(0, 2**32 - 1), st.integers(0, 2**64 - 1), st.sampled_from(sorted(protocol.MODES)),
       st.floats(allow_nan=False, allow_infinity=False))
@settings(max_examples=200, deadline=None)
def test_every_command_round_trips(session, sequence, mode, value):
    command = protocol.Command(session, sequence, mode, value)
    assert protocol.decode(protocol.encode_command(command)) == command


# -- every malformed class ----------------------------------------------------------------
def _malformed_cases():
    good = protocol.encode_sample(SAMPLE)
    command = protocol.encode_command(COMMAND)
    body = bytearray(command[:-4])
    body[24:32] = struct.pack("<d", math.nan)
    non_finite = _with_crc(bytes(body))
    body = bytearray(command[:-4]); body[6] = 7
    bad_mode = _with_crc(bytes(body))
    body = bytearray(good[:-4]); body[6] = 1
    reserved = _with_crc(bytes(body))
    flipped = bytearray(good); flipped[30] ^= 0x01
    return {
        "empty": (b"", "length"),
        "truncated header": (good[:5], "length"),
        "truncated sample": (good[:-1], "length"),
        "padded sample": (good + b"\0", "length"),
        "bad magic": (b"XTGB" + good[4:], "magic"),
        "bad version": (good[:4] + b"\x02" + good[5:], "version"),
        "unknown type": (good[:5] + b"\x09" + good[6:], "type"),
        "flipped bit": (bytes(flipped), "checksum"),
        "reserved set": (reserved, "reserved"),
        "unknown mode": (bad_mode, "mode"),
        "NaN value": (non_finite, "non_finite"),
    }


@pytest.mark.parametrize("case", sorted(_malformed_cases()))
def test_each_malformed_class_is_named(case):
    data, kind = _malformed_cases()[case]
    result = protocol.decode(data)
    assert isinstance(result, protocol.DecodeError) and not result
    assert result.kind == kind, result
    assert result.detail


@given(st.binary(max_size=80))
@settings(max_examples=500, deadline=None)
def test_decode_of_random_bytes_never_raises(data):
    result = protocol.decode(data)
    assert isinstance(result, (protocol.Sample, protocol.Command, protocol.DecodeError))


@given(st.sampled_from([protocol.encode_sample(SAMPLE), protocol.encode_command(COMMAND)]),
       st.integers(0, 55), st.integers(0, 255))
@settings(max_examples=300, deadline=None)
def test_a_changed_byte_is_always_caught(data, position, value):
    position %= len(data)
    changed = bytearray(data)
    if changed[position] == value:
        return
    changed[position] = value
    assert isinstance(protocol.decode(bytes(changed)), protocol.DecodeError)


def test_decode_of_a_non_bytes_object_is_an_error_not_an_exception():
    assert protocol.decode(None).kind == "length"
    assert protocol.decode(object()).kind == "length"


@pytest.mark.parametrize("field, value", [("sequence", -1), ("session", 2**32), ("motor_counts", 2**63),
                                          ("rtt_ns", 1.5)])
def test_encode_refuses_out_of_range_fields_by_name(field, value):
    fields = {**SAMPLE.__dict__, field: value}
    with pytest.raises(ValueError, match=field):
        protocol.encode_sample(protocol.Sample(**fields))


def test_encode_refuses_a_non_finite_command_and_an_unknown_mode():
    with pytest.raises(ValueError, match="value"):
        protocol.encode_command(protocol.Command(1, 1, protocol.MODE_VOLTAGE, math.inf))
    with pytest.raises(ValueError, match="mode"):
        protocol.encode_command(protocol.Command(1, 1, 3, 0.0))


# -- sequence rules -----------------------------------------------------------------------
def test_sequence_tracker_counts_lost_duplicated_and_reordered_samples():
    tracker = SequenceTracker()
    verdicts = [tracker.classify(5, s) for s in (10, 11, 14, 12, 12, 11, 15)]
    assert verdicts == [ACCEPTED, ACCEPTED, ACCEPTED, OUT_OF_ORDER, DUPLICATE, DUPLICATE, ACCEPTED]
    # 12 and 13 were missing when 14 came; 12 arrived later, 13 never did
    assert (tracker.accepted, tracker.lost, tracker.out_of_order, tracker.duplicated) == (4, 1, 1, 2)


def test_a_new_session_is_a_restart_and_a_stream_far_behind_is_taken_up_again():
    tracker = SequenceTracker()
    for s in range(100):
        tracker.classify(1, s)
    assert tracker.classify(2, 0) == ACCEPTED and tracker.restarts == 1 and tracker.lost == 0
    assert tracker.classify(2, 10**9) == ACCEPTED  # a forged jump far ahead
    assert tracker.lost == 10**9 - 1
    verdicts = [tracker.classify(2, s) for s in range(1, RESYNC_AFTER + 2)]
    assert verdicts[:RESYNC_AFTER - 1] == [OUT_OF_ORDER] * (RESYNC_AFTER - 1)
    assert verdicts[RESYNC_AFTER - 1:] == [ACCEPTED, ACCEPTED] and tracker.resyncs == 1
    assert tracker.classify(2, 1 + SEQUENCE_WINDOW) == ACCEPTED


def test_lateness_is_measured_against_the_best_recent_delay():
    detector = LatenessDetector(threshold_s=0.002, window=10)
    offset = 1000.0  # host clock minus target clock, unknown to the detector
    delays = [0.0003, 0.0002, 0.0004, 0.0030, 0.0002, 0.0021, 0.0023]
    late = [detector.is_late(offset + k * 1e-3 + d, k * 1e-3) for k, d in enumerate(delays)]
    assert late == [False, False, False, True, False, False, True]


def test_rolling_stats_use_nearest_rank_percentiles():
    stats = RollingStats(window=100)
    for value in range(1, 201):
        stats.add(float(value))
    assert stats.summary() == {"median": 150.0, "p99": 199.0, "max": 200.0}  # the last 100: 101..200
    assert percentile([1.0], 99.0) == 1.0
    assert all(math.isnan(v) for v in RollingStats().summary().values())


# -- amplifier (Sec. 2.2.1) ---------------------------------------------------------------
def test_force_to_voltage_is_the_thesis_conversion_with_the_documented_defaults():
    gains = AmplifierGains()
    i = 0.5e-3 / (2 * math.pi)           # m/rad: 0.5 mm per spindle turn
    volts, clamped = gains.voltage(10.0)
    assert volts == pytest.approx(10.0 * i / (1.0 * 0.0235), rel=1e-15) and not clamped
    assert gains.force(volts)[0] == pytest.approx(10.0, rel=1e-14)
    assert gains.voltage(1e6) == (10.0, True) and gains.voltage(-1e6) == (-10.0, True)
    assert gains.voltage(math.nan) == (0.0, True)
    assert gains.force(11.0) == (pytest.approx(10.0 * 0.0235 / i), True)


def test_amplifier_gains_refuse_bad_values_by_name():
    with pytest.raises(ValueError, match="torque_constant"):
        AmplifierGains(torque_constant=0.0)
    with pytest.raises(ValueError, match="spindle_ratio"):
        AmplifierGains(spindle_ratio=math.inf)


# -- the target's logic, sample by sample -------------------------------------------------
def _command(target, sequence, volts, session=None, mode=protocol.MODE_VOLTAGE):
    return protocol.encode_command(protocol.Command(
        target.session if session is None else session, sequence, mode, volts))


def test_target_runs_the_preset_physics_and_quantises_to_counts():
    target = EmulatedTarget("nano_stage", watchdog_periods=1000, session=7)
    preset = get_preset("nano_stage")
    stepper = MoreauStepper(preset.plant, preset.sample_time / preset.substeps)
    carriage = Encoder(preset.load_encoder)
    motor = Encoder(preset.motor_encoder)
    gains = AmplifierGains()
    volts = gains.voltage(40.0)[0]
    force = gains.force(volts)[0]  # 40 N back through the amplifier
    for k in range(200):
        sample = protocol.decode(target.tick(k * 1e-3))
        assert sample.sequence == k and sample.target_time_ns == k * 1_000_000
        if k > 0:
            stepper.advance(force, preset.substeps)  # the answer to sample k-1, held
        assert sample.carriage_counts == carriage.counts(stepper.state.positions[1])
        assert sample.motor_counts == motor.counts(stepper.state.positions[0])
        assert target.receive(_command(target, k, volts), k * 1e-3 + 2e-4)
    assert sample.carriage_counts > 10  # 40 N breaks the 10 N friction away: it moved
    assert target.rtt_ns == 200_000


def test_target_watchdog_holds_a_command_for_n_periods_then_forces_zero():
    target = EmulatedTarget("nano_stage", watchdog_periods=5, session=1)
    target.tick(0.0)
    assert target.status() & protocol.STATUS_WATCHDOG  # no command yet
    assert target.receive(_command(target, 0, 0.05), 0.0)
    forces = []
    for k in range(1, 9):
        sample = protocol.decode(target.tick(k * 1e-3))
        forces.append((target.force, bool(sample.status & protocol.STATUS_WATCHDOG)))
    held = AmplifierGains().force(0.05)[0]
    assert forces == [(held, False)] * 5 + [(0.0, True)] * 3
    assert target.watchdog_trips == 1 and target.watchdog_trip_sequence == 6
    assert target.watchdog_trip_sequence - target.last_command_period == 5 + 1
    assert target.receive(_command(target, 8, 0.05), 0.0) and not target.watchdog_active


def test_target_refuses_bad_commands_and_counts_each_reason():
    target = EmulatedTarget("nano_stage", watchdog_periods=3, session=1)
    for k in range(10):
        target.tick(0.0)
    assert target.receive(_command(target, 8, 0.1), 0.0)
    refused = {
        "commands_stale": [_command(target, 7, 0.1)],                # older than the applied one
        "commands_future": [_command(target, 10, 0.1)],              # a sample not sent yet
        "commands_other_session": [_command(target, 9, 0.1, session=2)],
        "commands_mode_unsupported": [_command(target, 9, 0.1, mode=protocol.MODE_SETPOINT)],
        "commands_malformed": [b"junk", _command(target, 9, 0.1)[:-1],
                               protocol.encode_sample(SAMPLE)],
    }
    for counter, packets in refused.items():
        for packet in packets:
            assert not target.receive(packet, 0.0)
            assert target.status() & protocol.STATUS_COMMAND_REJECTED
        assert target.counters[counter] == len(packets), counter
    assert target.malformed == {"length": 2, "type": 1}
    for k in range(3):
        target.tick(0.0)
    assert not target.receive(_command(target, 9, 0.1), 0.0)  # answers a sample 3 periods old
    assert target.counters["commands_stale"] == 2
    assert target.counters["commands_applied"] == 1


def test_target_injected_loss_is_seeded_and_counted():
    first = EmulatedTarget("nano_stage", loss_rate=0.2, seed=3, session=1)
    second = EmulatedTarget("nano_stage", loss_rate=0.2, seed=3, session=1)
    sent = [first.tick(0.0) is not None for _ in range(500)]
    assert sent == [second.tick(0.0) is not None for _ in range(500)]
    assert first.dropped_sequences == [k for k, ok in enumerate(sent) if not ok]
    assert first.counters["samples_dropped"] == sent.count(False)
    assert 60 <= sent.count(False) <= 140  # binomial(500, 0.2): mean 100, sd 9


def test_a_command_answers_the_sample_its_stamp_names():
    from stage_control.bridge.link import SampleDirectory
    samples = SampleDirectory(window=3)
    assert samples.newest() is None
    for k in range(100, 105):
        samples.add_sample(k * 1_000_000, f"ref{k}")
    assert samples.answered(103_000_000) == "ref103"
    assert samples.answered(104_000_000) == "ref104"
    assert samples.answered(101_000_000) == "ref104"      # left the window: the newest
    assert samples.answered(103_500_000) == "ref104"      # names no sample: the newest
    assert (samples.matched, samples.unknown_sample) == (2, 2)
    samples.add_sample(103_000_000, "ref103 again")        # a replayed stamp is the newest now
    assert samples.newest() == "ref103 again"


@given(st.binary(max_size=80))
@settings(max_examples=300, deadline=None)
def test_the_target_never_raises_on_a_datagram(data):
    target = EmulatedTarget("nano_stage", session=1)
    target.tick(0.0)
    assert target.receive(data, 0.0) is False  # random bytes are never a valid command


# -- the emulator's loop over loopback: a host slower than the sample period ----------------
def _slow_host_run(answer_timeout_s, samples: int = 60, delay_s: float = 3.0e-3,
                   answers: int = 10**9) -> dict:
    """``run_realtime`` at 1 kHz against a host thread that answers each of the first
    ``answers`` samples ``delay_s`` after it came (three periods), until ``samples`` samples
    were taken."""
    import socket
    import threading

    from stage_control.bridge.target import run_realtime
    target = EmulatedTarget("nano_stage", watchdog_periods=1000)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as target_socket, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as host_socket:
        target_socket.bind(("127.0.0.1", 0))
        target_socket.setblocking(False)
        host_socket.bind(("127.0.0.1", 0))
        host_socket.settimeout(0.2)
        stop = threading.Event()

        def host():
            sent = 0
            while sent < answers and not stop.is_set():
                try:
                    sample = protocol.decode(host_socket.recv(2048))
                except OSError:
                    continue
                if stop.wait(delay_s):
                    return
                host_socket.sendto(protocol.encode_command(protocol.Command(
                    session=sample.session, sequence=sample.sequence, mode=protocol.MODE_VOLTAGE,
                    value=0.0)), target_socket.getsockname())
                sent += 1

        answering = threading.Thread(target=host, daemon=True)
        answering.start()
        loop = run_realtime(target, target_socket, host_socket.getsockname(),
                            lambda: target.sequence >= samples, answer_timeout_s=answer_timeout_s)
        stop.set()
        answering.join(1.0)
    return {**target.counters, **loop}


def test_a_lockstep_emulator_waits_for_a_slow_host_so_that_no_command_acts_late():
    realtime, lockstep = _slow_host_run(None), _slow_host_run(1.0)
    # the host answers three periods late: its commands act late (all but those that met a late
    # tick of the emulator itself, on a busy machine)
    assert realtime["commands_late"] > 0, realtime
    assert lockstep["commands_late"] == 0 and lockstep["answer_timeouts"] == 0, lockstep
    # nearly every sample waits for its answer; one that the machine itself delays past the
    # answer does not (10 of 60 in a full run beside three busy loops, load 6.7)
    assert lockstep["commands_applied"] >= 59 and lockstep["answer_waits"] > 30, lockstep


def test_a_lockstep_emulator_gives_a_silent_host_one_timeout_then_stops_waiting():
    # five answers, then silence: one wait runs out, then the samples follow the schedule alone
    silent = _slow_host_run(0.2, samples=100, delay_s=0.0, answers=5)
    assert silent["commands_applied"] == 5 and silent["answer_timeouts"] == 1, silent
    # the timeout's wait, and one more for each of the five answers a loaded machine delays past
    # the next deadline (2 in one slow full run); after the timeout no sample waits
    assert 1 <= silent["answer_waits"] <= 6 and silent["samples_taken"] == 101, silent
