"""Bridge protocol v1: fixed little-endian UDP packets between host and real-time target.

Two packet types (byte tables, rules and status bits: ``msg_docs/bridge_protocol.md``):

* SAMPLE, target -> host, once per sample period: session, status bits, sequence,
  target time, motor and carriage encoder counts (signed 64 bit), last round trip;
* COMMAND, host -> target, one per sample answered: session and sequence of the
  sample it answers, a mode (amplifier voltage or position setpoint) and the value.

Every packet starts with the magic ``b"STGB"``, the version and the type, and ends
with the CRC-32 (zlib) of all bytes before it.  :func:`decode` never raises: it
returns the packet, or a :class:`DecodeError` naming the first thing that is wrong.
"""
from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass

MAGIC = b"STGB"
VERSION = 1
TYPE_SAMPLE = 1
TYPE_COMMAND = 2

#: command modes: the value is an amplifier command voltage (V) or a carriage setpoint (m)
MODE_VOLTAGE = 1
MODE_SETPOINT = 2
MODES = {MODE_VOLTAGE: "voltage", MODE_SETPOINT: "setpoint"}

#: status bits of a SAMPLE (bits 5-31 are reserved: sent as 0, ignored on receipt)
STATUS_WATCHDOG = 1 << 0          # no valid command for the watchdog time: output forced to 0
STATUS_CLAMPED = 1 << 1           # the applied command was clamped to the target's limit
STATUS_COMMAND_REJECTED = 1 << 2  # the last command packet was refused (bad field or mode)
STATUS_ENCODER_FAULT = 1 << 3     # the counts of this sample are not valid
STATUS_LOCAL_LOOP = 1 << 4        # the target runs its own position loop on a setpoint
STATUS_NAMES = {STATUS_WATCHDOG: "watchdog", STATUS_CLAMPED: "clamped",
                STATUS_COMMAND_REJECTED: "command_rejected", STATUS_ENCODER_FAULT: "encoder_fault",
                STATUS_LOCAL_LOOP: "local_loop"}

_HEAD = struct.Struct("<4sBB")
# magic, version, type, reserved(u16), session, status, sequence, time_ns, motor, carriage, rtt_ns
_SAMPLE_BODY = struct.Struct("<4sBBHIIQQqqI")
# magic, version, type, mode, reserved(u8), session, reserved(u32), sequence, value
_COMMAND_BODY = struct.Struct("<4sBBBBIIQd")
_CRC = struct.Struct("<I")
SAMPLE_SIZE = _SAMPLE_BODY.size + _CRC.size     # 56 bytes
COMMAND_SIZE = _COMMAND_BODY.size + _CRC.size   # 36 bytes
SIZES = {TYPE_SAMPLE: SAMPLE_SIZE, TYPE_COMMAND: COMMAND_SIZE}
U32_MAX = 2**32 - 1
U64_MAX = 2**64 - 1
I64 = (-2**63, 2**63 - 1)


@dataclass(frozen=True)
class Sample:
    """One encoder sample of the target (counts, not metres)."""

    session: int          # random u32 the target draws at start; a new value = target restarted
    sequence: int         # u64, +1 per sample period
    target_time_ns: int   # u64, target clock at the sampling instant (ns since the target started)
    motor_counts: int     # i64
    carriage_counts: int  # i64
    status: int = 0       # STATUS_* bits
    rtt_ns: int = 0       # u32, last measured round trip sample -> matching command (0 = none)


@dataclass(frozen=True)
class Command:
    """The host's answer to one sample."""

    session: int
    sequence: int   # sequence of the sample this command answers
    mode: int       # MODE_VOLTAGE or MODE_SETPOINT
    value: float    # V or m, finite


@dataclass(frozen=True)
class DecodeError:
    """Why a datagram is not a valid packet: ``kind`` for counting, ``detail`` for a log."""

    kind: str       # short, one of ERROR_KINDS
    detail: str

    def __bool__(self) -> bool:  # a DecodeError is never mistaken for a packet
        return False


#: every kind a DecodeError can have
ERROR_KINDS = ("length", "magic", "version", "type", "checksum", "reserved", "mode", "non_finite")


def _checked(body: bytes) -> bytes:
    return body + _CRC.pack(zlib.crc32(body))


def _range_problem(name: str, value, low: int, high: int) -> str:
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        return f"{name}={value!r}: must be an integer in [{low}, {high}]"
    return ""


def encode_sample(sample: Sample) -> bytes:
    """The 56-byte SAMPLE datagram; ``ValueError`` naming the field if one is out of range."""
    for name, low, high in (("session", 0, U32_MAX), ("sequence", 0, U64_MAX),
                            ("target_time_ns", 0, U64_MAX), ("motor_counts", *I64),
                            ("carriage_counts", *I64), ("status", 0, U32_MAX),
                            ("rtt_ns", 0, U32_MAX)):
        problem = _range_problem(name, getattr(sample, name), low, high)
        if problem:
            raise ValueError(problem)
    return _checked(_SAMPLE_BODY.pack(
        MAGIC, VERSION, TYPE_SAMPLE, 0, sample.session, sample.status, sample.sequence,
        sample.target_time_ns, sample.motor_counts, sample.carriage_counts, sample.rtt_ns))


def encode_command(command: Command) -> bytes:
    """The 36-byte COMMAND datagram; ``ValueError`` naming the field if one is out of range."""
    for name, low, high in (("session", 0, U32_MAX), ("sequence", 0, U64_MAX)):
        problem = _range_problem(name, getattr(command, name), low, high)
        if problem:
            raise ValueError(problem)
    if command.mode not in MODES:
        raise ValueError(f"mode={command.mode!r}: allowed values are "
                         + ", ".join(f"{k} ({v})" for k, v in MODES.items()))
    if not isinstance(command.value, (int, float)) or not math.isfinite(command.value):
        raise ValueError(f"value={command.value!r}: must be a finite number")
    return command_bytes(command.session, command.sequence, command.mode, float(command.value))


def command_bytes(session: int, sequence: int, mode: int, value: float) -> bytes:
    """The COMMAND datagram without the range checks of :func:`encode_command`: for the session
    and sequence of a decoded sample, a known mode and a finite value (the servo loop's path)."""
    return _checked(_COMMAND_BODY.pack(MAGIC, VERSION, TYPE_COMMAND, mode, 0, session, 0, sequence,
                                       value))


def decode(data) -> Sample | Command | DecodeError:
    """The packet in ``data`` (bytes-like), or a :class:`DecodeError`; never raises.

    Checks in this order: length of the header, magic, version, type, exact length
    of that type, checksum, reserved fields zero, mode known, value finite.
    """
    try:
        data = bytes(data)
    except Exception as error:  # noqa: BLE001 - not bytes-like at all
        return DecodeError("length", f"not a byte string: {type(error).__name__}")
    if len(data) < _HEAD.size:
        return DecodeError("length", f"{len(data)} bytes: shorter than the {_HEAD.size}-byte header")
    magic, version, kind = _HEAD.unpack_from(data)
    if magic != MAGIC:
        return DecodeError("magic", f"magic {magic!r}: expected {MAGIC!r}")
    if version != VERSION:
        return DecodeError("version", f"version {version}: this side speaks version {VERSION}")
    if kind not in SIZES:
        return DecodeError("type", f"packet type {kind}: expected {TYPE_SAMPLE} (sample) "
                                   f"or {TYPE_COMMAND} (command)")
    if len(data) != SIZES[kind]:
        return DecodeError("length", f"{len(data)} bytes: a type {kind} packet has {SIZES[kind]}")
    body, (crc,) = data[:-_CRC.size], _CRC.unpack_from(data, len(data) - _CRC.size)
    if zlib.crc32(body) != crc:
        return DecodeError("checksum", f"CRC-32 {crc:#010x} does not match the content "
                                       f"({zlib.crc32(body):#010x})")
    if kind == TYPE_SAMPLE:
        (_, _, _, reserved, session, status, sequence, time_ns, motor, carriage,
         rtt_ns) = _SAMPLE_BODY.unpack(body)
        if reserved:
            return DecodeError("reserved", f"reserved bytes 6-7 are {reserved:#06x}: must be 0")
        return Sample(session, sequence, time_ns, motor, carriage, status, rtt_ns)
    _, _, _, mode, reserved, session, reserved32, sequence, value = _COMMAND_BODY.unpack(body)
    if reserved or reserved32:
        return DecodeError("reserved", "reserved bytes 7 and 12-15 must be 0")
    if mode not in MODES:
        return DecodeError("mode", f"mode {mode}: allowed values are "
                                   + ", ".join(f"{k} ({v})" for k, v in MODES.items()))
    if not math.isfinite(value):
        return DecodeError("non_finite", f"value {value!r}: must be finite")
    return Command(session, sequence, mode, value)


def status_names(status: int) -> list[str]:
    """Names of the known bits set in ``status``."""
    return [name for bit, name in STATUS_NAMES.items() if status & bit]
