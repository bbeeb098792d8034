"""Identification records from recorded bags: per goal, the samples of ``d_s``, ``u`` and the encoders.

A goal of a bag (see :func:`stage_control.bags.analysis.load_runs`) gives the
controller's samples: ``time``, the carriage and motor readings and the
command ``force`` (the plant input ``u``, which includes ``d_s`` during an
experiment).  The injected ``d_s`` comes from the ``excitation`` topic
(geometry_msgs/WrenchStamped, ``force.x`` in N, stamped with its sample) and
is matched to the samples by stamp; a sample without an excitation message
has ``d_s = 0``.  Spectra need equally spaced samples, so a goal whose
samples have gaps (messages the recorder lost) keeps its longest gap-free
stretch, and the record says how many samples were left out.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stage_control import interface
from stage_control.bags import analysis, mcap_scan


@dataclass
class Record:
    """One goal's samples (SI units) and where they come from."""

    label: str
    sample_time: float
    time: np.ndarray
    excitation: np.ndarray
    force: np.ndarray
    carriage: np.ndarray
    motor: np.ndarray
    preset: str
    has_excitation_topic: bool
    left_out: int = 0
    #: the goal message's ``experiment`` (kind and settings; empty for a move or an older bag)
    experiment: dict = field(default_factory=dict)


def _wrench_force_x(raw) -> tuple[int, float]:
    """(stamp ns, force.x N) of a little-endian CDR geometry_msgs/WrenchStamped."""
    order = "<" if raw[1] == 1 else ">"
    sec, nanosec = struct.unpack_from(order + "iI", raw, 4)
    (length,) = struct.unpack_from(order + "I", raw, 12)
    end = 16 + length
    offset = 4 + (end - 4 + 7) // 8 * 8
    (force,) = struct.unpack_from(order + "d", raw, offset)
    return sec * 1_000_000_000 + nanosec, force


def _excitation_raws(path: Path) -> tuple[list, bool]:
    def is_excitation(topic: str) -> bool:
        return topic.endswith("/" + interface.EXCITATION)
    files = sorted(path.glob("*.mcap"))
    if files and not any(path.glob("*.db3")):
        found = mcap_scan.scan(files, is_excitation)
        return [raw for payloads in found.values() for raw in payloads], bool(found)
    from rosbags.highlevel import AnyReader
    with AnyReader([path]) as reader:
        connections = [c for c in reader.connections if is_excitation(c.topic)]
        return [raw for _, _, raw in reader.messages(connections=connections)], bool(connections)


def load_records(bag_paths) -> list[Record]:
    """Every goal of the bags as a :class:`Record` (``ValueError`` naming what is missing)."""
    records = []
    for path in analysis.bag_folders(bag_paths):
        runs = analysis.load_runs([path], true_state=False)
        if not runs:
            raise ValueError(f"{path}: no goal with controller samples (topics move/goal and "
                             f"controller/state are needed)")
        raws, present = _excitation_raws(path)
        pairs = np.array([_wrench_force_x(raw) for raw in raws], dtype=float).reshape(-1, 2)
        for run in runs:
            sample_time = float(run.goal.get("sample_time_s", 0.0))
            if not sample_time > 0.0:
                raise ValueError(f"{run.label}: the goal message has no sample_time_s")
            samples = np.round(run.state["time"] / sample_time).astype(np.int64)
            breaks = np.flatnonzero(np.diff(samples) != 1) + 1
            pieces = np.split(np.arange(len(samples)), breaks)
            keep = max(pieces, key=len)
            samples, time = samples[keep], run.state["time"][keep]
            excitation = np.zeros(len(time))
            if len(pairs):
                stamped = np.round(pairs[:, 0] * 1e-9 / sample_time).astype(np.int64)
                where = np.searchsorted(samples, stamped)
                hit = (where < len(samples)) & (samples[np.minimum(where, len(samples) - 1)] == stamped)
                excitation[where[hit]] = pairs[hit, 1]
            preset = str(run.node_config(interface.CONTROLLER_NODE).get("parameters", {})
                         .get("preset", run.node_config(interface.PLANT_NODE).get("preset", "")))
            records.append(Record(label=run.label, sample_time=sample_time, time=time,
                                  excitation=excitation, force=run.state["force"][keep],
                                  carriage=run.state["measured_carriage"][keep],
                                  motor=run.state["measured_motor"][keep], preset=preset,
                                  has_excitation_topic=present,
                                  left_out=int(len(run.state["time"]) - len(keep)),
                                  experiment=dict(run.goal.get("experiment") or {})))
    return records
