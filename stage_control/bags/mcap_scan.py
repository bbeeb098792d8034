"""A fast, read-only scan of MCAP files for the messages of a few topics (no ROS, no decoding).

The analysis needs the payloads of a handful of topics out of bags that also
hold several per-sample topics it skips.  A general MCAP reader parses every
record into an object; this scan walks the records of each (decompressed)
chunk with ``struct`` and copies out only the wanted messages, about three
times faster.  Record layouts follow the MCAP specification (v0):

    record   = opcode:u8  length:u64  body
    Channel  (0x04) = id:u16 schema_id:u16 topic:str encoding:str metadata:map
    Message  (0x05) = channel_id:u16 sequence:u32 log_time:u64 publish_time:u64 data
    Chunk    (0x06) = start:u64 end:u64 size:u64 crc:u32 compression:str records:bytes

Strings are a u32 length and UTF-8 bytes; chunks are uncompressed, ``zstd`` or ``lz4``.
"""
from __future__ import annotations

import struct
from pathlib import Path

MAGIC = b"\x89MCAP0\r\n"
CHANNEL, MESSAGE, CHUNK, DATA_END, FOOTER = 0x04, 0x05, 0x06, 0x0F, 0x02
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")


def _string(buffer, position: int) -> tuple[str, int]:
    size = _U32.unpack_from(buffer, position)[0]
    start = position + 4
    return bytes(buffer[start:start + size]).decode(), start + size


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame
        return lz4.frame.decompress(data)
    raise ValueError(f"unsupported MCAP chunk compression {compression!r}")


class _Scan:
    """State of one scan: channel table and the collected payloads."""

    def __init__(self, wanted) -> None:
        self.wanted = wanted                       # topic -> bool
        self.topics: dict[int, str] = {}           # channel id -> topic
        self.keep: dict[int, list] = {}            # channel id -> [(log_time, payload)]
        self.out: dict[str, list] = {}

    def records(self, buffer, position: int, end: int) -> None:
        while position < end:
            opcode = buffer[position]
            length = _U64.unpack_from(buffer, position + 1)[0]
            body = position + 9
            if opcode == MESSAGE:
                messages = self.keep.get(_U16.unpack_from(buffer, body)[0])
                if messages is not None:
                    messages.append((_U64.unpack_from(buffer, body + 6)[0],
                                     bytes(buffer[body + 22:body + length])))
            elif opcode == CHUNK:
                self.chunk(buffer, body)
            elif opcode == CHANNEL:
                self.channel(buffer, body)
            elif opcode in (DATA_END, FOOTER):
                return
            position = body + length

    def chunk(self, buffer, body: int) -> None:
        size = _U64.unpack_from(buffer, body + 16)[0]
        compression, position = _string(buffer, body + 28)
        records_length = _U64.unpack_from(buffer, position)[0]
        data = bytes(buffer[position + 8:position + 8 + records_length])
        inner = _decompress(compression, data, size)
        self.records(memoryview(inner), 0, len(inner))

    def channel(self, buffer, body: int) -> None:
        channel_id = _U16.unpack_from(buffer, body)[0]
        topic, _ = _string(buffer, body + 4)
        if channel_id not in self.topics and self.wanted(topic):
            self.topics[channel_id] = topic
            self.keep[channel_id] = self.out.setdefault(topic, [])


def scan(paths, wanted) -> dict[str, list[bytes]]:
    """Payloads per topic for which ``wanted(topic)`` holds, in log-time order, over ``paths``."""
    state = _Scan(wanted)
    for path in paths:
        data = Path(path).read_bytes()
        if not data.startswith(MAGIC):
            raise ValueError(f"{path}: not an MCAP file")
        state.topics.clear()  # channel ids are per file
        state.keep.clear()
        state.records(memoryview(data), len(MAGIC), len(data))
    return {topic: [payload for _, payload in sorted(items, key=lambda item: item[0])]
            for topic, items in state.out.items()}
