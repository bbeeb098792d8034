"""What the recorder node does, without ROS: which topics, how bags are split and written.

The node (:mod:`stage_control.nodes.recorder_node`) only subscribes and hands every
message to a :class:`Recorder` as the CDR bytes it arrived in, together with
the topic's fully qualified name.  Everything else lives here:

* :data:`RECORDED_TOPICS`: the contract's topics with their types and QoS kind.
* :class:`SegmentedBag`: one rosbag2 bag (metadata version 9, MCAP or SQLite3)
  written as a series of closed storage files.  Each segment is written with
  the ``rosbags`` writer into a hidden folder; when it is closed its file moves
  into the bag as ``<bag>_<n>.mcap`` and the bag's ``metadata.yaml`` is rewritten
  (atomically) to list every closed file, exactly like a split bag of
  ``ros2 bag record --max-bag-duration``.  After a SIGKILL the bag therefore
  holds every message of every closed segment; only the open segment (at most
  ``segment_s`` of wall time) is lost.
* :class:`Recorder`: one bag per goal (from the goal message to its result) or
  one continuous bag with goal markers, and the time stamp of every message.
* :func:`goal_fields` / :func:`result_fields`: the one check every goal and
  result message passes before it opens, names or ends a bag; a message that
  fails it is dropped and counted, never raised.
* :class:`SampleGaps`: samples of ``true_state`` missing from a bag (lockstep),
  written to the bag's ``custom_data`` under :data:`LOST_KEY`.
* Per goal, the ``controller/state`` messages its bag got against the result's
  ``states_published`` (any loop mode): the missing ones under :data:`LOST_STATES_KEY`.
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import struct
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from stage_control import interface
from stage_control.bags.cdr import float64_array, float64_values, header_stamp_ns, string_data

MODES = ("per_goal", "continuous")
STORAGES = ("mcap", "sqlite3")

#: QoS kinds of the recorded topics (how the recorder subscribes, see msg_docs/recorder.md)
STREAM, LATCHED, BEST_EFFORT = "stream", "latched", "best_effort"

#: How a recorded message gets its bag time and its goal.  A bag holds one time base, the
#: loop's: stage time in lockstep, wall time in realtime.
#:
#: * OWN_STAMP: the message starts with a stamp of the loop (a std_msgs/Header, or the time of
#:   a Clock); bag time and goal follow that stamp.
#: * ARRIVAL: the recorder's clock when it arrives (it follows /clock in lockstep); the goal is
#:   the one the message names (state, events, feedback) or the message is a goal, result
#:   or configuration.
#: * STATUS: the recorder's clock when it arrives; the goal is the newest one still running.
#:   /diagnostics is stamped in wall time by every node (node_health.diagnostic_array), so its
#:   own stamp would put a second time base into a lockstep bag.
OWN_STAMP, ARRIVAL, STATUS = "own_stamp", "arrival", "status"

#: (name as in the contract, ROS type, QoS kind, time base)
RECORDED_TOPICS = (
    (interface.TRUE_STATE, "sensor_msgs/msg/JointState", STREAM, OWN_STAMP),
    (interface.MOTOR_ENCODER, "sensor_msgs/msg/JointState", STREAM, OWN_STAMP),
    (interface.CARRIAGE_ENCODER, "sensor_msgs/msg/JointState", STREAM, OWN_STAMP),
    (interface.COMMAND, "geometry_msgs/msg/WrenchStamped", STREAM, OWN_STAMP),
    (interface.EXCITATION, "geometry_msgs/msg/WrenchStamped", STREAM, OWN_STAMP),
    (interface.CONTROLLER_STATE, "std_msgs/msg/Float64MultiArray", STREAM, ARRIVAL),
    (interface.SERVO_RECORDS, "std_msgs/msg/Float64MultiArray", STREAM, ARRIVAL),
    (interface.CONTROLLER_EVENTS, "std_msgs/msg/String", STREAM, ARRIVAL),
    (interface.FEEDBACK, "std_msgs/msg/String", STREAM, ARRIVAL),
    (interface.RESULT, "std_msgs/msg/String", LATCHED, ARRIVAL),
    (interface.GOAL, "std_msgs/msg/String", LATCHED, ARRIVAL),
    (interface.RUN_CONFIG, "std_msgs/msg/String", LATCHED, ARRIVAL),
    (interface.CLOCK, "rosgraph_msgs/msg/Clock", BEST_EFFORT, OWN_STAMP),
    (interface.DIAGNOSTICS, "diagnostic_msgs/msg/DiagnosticArray", BEST_EFFORT, STATUS),
)

#: custom_data key of the bag metadata with the configuration of the run (JSON)
RUN_CONFIG_KEY = "stage_control/run_config"
#: custom_data key with the goals recorded in the bag (JSON list of goal messages)
GOALS_KEY = "stage_control/goals"

#: custom_data key with the samples of true_state missing from the bag (JSON, see SampleGaps)
LOST_KEY = "stage_control/lost_samples"
#: custom_data key with the goal's controller/state messages missing from its bag (JSON:
#: count, and the result's states_published)
LOST_STATES_KEY = "stage_control/lost_states"

#: custom_data key with the goals whose bag could not be written (JSON list, see Recorder)
UNRECORDED_KEY = "stage_control/unrecorded_goals"
#: goals named as unrecorded that wait for a bag to carry them (oldest forgotten first)
MAX_UNRECORDED = 100
#: while the recorder cannot write, it tries a file of this many bytes every PROBE_PERIOD_S
PROBE_BYTES = 256 * 1024
PROBE_PERIOD_S = 1.0

#: goal ids the recorder accepts (the controller counts from 1)
MAX_GOAL_ID = 2**31 - 1
#: a strategy name that may become part of a bag name
STRATEGY_PATTERN = re.compile(r"[a-z][a-z0-9_]{0,31}")
#: gaps listed in a bag's metadata; beyond that only the count and the last gap grow
MAX_GAPS_LISTED = 100

#: a superseded goal's bag is closed after this long (wall s) without messages or result
RESULT_GRACE_S = 2.0
#: a finished goal's bag is closed after this long (wall s) without messages still in flight
RESULT_TAIL_S = 0.5
#: ... or, while it lacks samples up to the result's end, this long (a servo bridge publishes a
#: goal's last records up to 0.04 s after its result, and a recorder that is behind gets them
#: later still); the samples still missing then are named in its metadata
MISSING_TAIL_S = 5.0
#: results kept for goals whose goal message has not arrived yet
MAX_EARLY_RESULTS = 100
#: recent messages kept for the bag of a goal whose goal message arrives after them
PREROLL = 50000


@dataclass(frozen=True)
class RecorderConfig:
    """Settings of the recorder node (see msg_docs/recorder.md)."""

    mode: str = "per_goal"
    storage: str = "mcap"
    output_dir: str = "bags"
    segment_s: float = 1.0

    def problems(self) -> list[str]:
        """Every setting outside its allowed range, naming the parameter."""
        out = []
        if self.mode not in MODES:
            out.append(f"mode={self.mode!r} is not one of {', '.join(MODES)}")
        if self.storage not in STORAGES:
            out.append(f"storage={self.storage!r} is not one of {', '.join(STORAGES)}")
        if not self.output_dir:
            out.append("output_dir must not be empty")
        if not (math.isfinite(self.segment_s) and 0.05 <= self.segment_s <= 3600.0):
            out.append(f"segment_s={self.segment_s!r} is outside the allowed range [0.05, 3600] s")
        return out


def folder_problem(path: str) -> str:
    """Why the bags cannot go into ``path`` (created if missing), or an empty string."""
    folder = Path(path)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        return f"cannot create it: {error.strerror or error}"
    if not folder.is_dir():
        return "not a folder"
    if not os.access(folder, os.W_OK | os.X_OK):
        return "not writable"
    return ""


def qos_to_rosbags(profile):
    """An rclpy ``QoSProfile`` (as discovery reports it) as a ``rosbags.interfaces.Qos``.

    The enum numbers are rmw's in both; infinite durations become
    ``9223372036 s 854775807 ns`` as ``ros2 bag`` writes them.
    """
    from rosbags.interfaces import (
        Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime)

    def duration(value) -> QosTime:
        ns = value.nanoseconds
        if ns < 0 or ns >= 0x7FFFFFFFFFFFFFFF:
            return QosTime(9223372036, 854775807)
        return QosTime(ns // 1_000_000_000, ns % 1_000_000_000)

    return Qos(QosHistory(int(profile.history)), int(profile.depth),
               QosReliability(int(profile.reliability)), QosDurability(int(profile.durability)),
               duration(profile.deadline), duration(profile.lifespan),
               QosLiveliness(int(profile.liveliness)), duration(profile.liveliness_lease_duration),
               bool(profile.avoid_ros_namespace_conventions))


def bag_name(wall_time: float, goal_id: int | None = None, strategy: str | None = None) -> str:
    """``YYYYmmdd-HHMMSS_goal0003_reset_pid`` (local time), or ``..._continuous``.

    ``goal_id`` and ``strategy`` must have passed :func:`goal_fields`; anything else raises.
    """
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(wall_time))
    if goal_id is None:
        return f"{stamp}_continuous"
    if not _valid_goal_id(goal_id) or not STRATEGY_PATTERN.fullmatch(str(strategy)):
        raise ValueError(f"bag name from goal_id={goal_id!r}, strategy={strategy!r}")
    return f"{stamp}_goal{goal_id:04d}_{strategy}"


def _valid_goal_id(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and 1 <= value <= MAX_GOAL_ID


def _goal_id_problem(payload: dict) -> str:
    value = payload.get("goal_id")
    if not _valid_goal_id(value):
        return f"goal_id={value!r}: must be an integer in [1, {MAX_GOAL_ID}]"
    return ""


def _time_problem(payload: dict, key: str) -> str:
    value = payload.get(key)
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not (number and 0.0 <= value <= 4.1e9):            # NaN fails too; huge ints compare fine
        return f"{key}={str(value)[:40]}: must be a number of seconds in [0, 4.1e9]"
    return ""


def goal_fields(payload: dict) -> tuple[int, int, str] | str:
    """``(goal_id, start time in ns, strategy)`` of a goal message, or why it is refused."""
    problem = _goal_id_problem(payload) or _time_problem(payload, "start_time_s")
    strategy = payload.get("strategy")
    if not problem and not (isinstance(strategy, str) and STRATEGY_PATTERN.fullmatch(strategy)):
        problem = (f"strategy={str(strategy)[:40]!r}: must match {STRATEGY_PATTERN.pattern} "
                   "(it becomes part of the bag name)")
    if problem:
        return problem
    return payload["goal_id"], round(payload["start_time_s"] * 1e9), strategy


def result_fields(payload: dict) -> tuple[int, int | None, int | None] | str:
    """``(goal_id, start time in ns or None, end time in ns or None)`` of a result message,
    or why it is refused.  A result without a start time is of a goal that never started."""
    problem = _goal_id_problem(payload)
    if problem:
        return problem
    times = []
    for key in ("start_time_s", "end_time_s"):
        problem = _time_problem(payload, key) if key in payload else ""
        if problem:
            return problem
        times.append(round(payload[key] * 1e9) if key in payload else None)
    return payload["goal_id"], times[0], times[1]


class SampleGaps:
    """Samples of ``true_state`` that never reached a bag, from the gaps in their stamps.

    In lockstep every state is stamped exactly ``k * Ts``, so a jump from sample
    ``k`` to ``k + n`` (n > 1) means ``n - 1`` samples were lost on the way (the
    recorder fell further behind than the publisher's history).  Repeated or
    older stamps (re-sent states) are not gaps.
    """

    def __init__(self) -> None:
        self.count = 0
        self.gaps: list[list[int]] = []      # [first, last] sample index of each gap
        self._last: int | None = None
        self.noted = False                   # a sample was written

    def expect_from(self, sample: int) -> None:
        """The bag's first sample should be ``sample`` (a goal's start): a later first one is a gap."""
        if self._last is None:
            self._last = sample - 1

    def has(self, sample: int) -> bool:
        """Whether the samples up to ``sample`` have been written or counted missing."""
        return self._last is not None and self._last >= sample

    def expect_until(self, sample: int) -> bool:
        """The bag's last sample should be ``sample`` (a goal's end): the ones after the newest
        written up to it are a gap (they never came); True when there were any."""
        if self._last is None or self._last >= sample:
            return False
        noted = self.noted
        self.note(sample + 1)          # as if sample + 1 came: the ones before it are the gap
        self._last, self.noted = sample, noted
        return True

    def note(self, sample: int) -> bool:
        """Record that sample ``sample`` was written; True when it closes a new gap."""
        self.noted = True
        last, self._last = self._last, sample if self._last is None else max(self._last, sample)
        if last is None or sample <= last + 1:
            return False
        self.count += sample - last - 1
        if len(self.gaps) < MAX_GAPS_LISTED:
            self.gaps.append([last + 1, sample - 1])
        else:
            self.gaps[-1] = [self.gaps[-1][0], sample - 1]
        return True

    def note_run(self, first: int, last: int) -> bool:
        """Record that samples ``first`` to ``last`` were written; True when ``first`` closes a gap."""
        closed = self.note(first)
        self._last = max(self._last, last)
        return closed

    def as_json(self) -> str:
        return json.dumps({"count": self.count, "gaps": self.gaps})


def load_yaml(text: str):
    """A YAML document (a bag's metadata) parsed by libyaml through PyYAML, which comes with
    rclpy: about ten times faster than rosbags' ruamel.yaml, and the recorder reads a segment's
    metadata and writes the bag's own at every rotation (0.09 s each in pure Python, measured)."""
    import yaml
    return yaml.load(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))


def dump_yaml(document) -> str:
    """``document`` as block-style YAML, in the order given (see :func:`load_yaml`)."""
    import yaml
    return yaml.dump(document, Dumper=getattr(yaml, "CSafeDumper", yaml.SafeDumper),
                     default_flow_style=False, sort_keys=False, allow_unicode=True)


class SegmentedBag:
    """A rosbag2 bag written as closed segments (see the module docstring)."""

    def __init__(self, path: Path, storage: str, typestore,
                 offered_qos: Callable[[str], list]) -> None:
        from rosbags.rosbag2 import StoragePlugin
        path = Path(path)
        if path.exists():
            raise FileExistsError(f"{path} exists already")
        self.path = path
        self.broken = ""          # the write error that stopped this bag (nothing written after it)
        self.unwritten = []       # [first, last, count] of the true_state messages it lost so
        self.carries: list = []   # the unrecorded goals its metadata names
        try:
            path.mkdir(parents=True)
        except OSError as error:
            self.broken = _error_text(error)
        self.storage = storage
        self._plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self._typestore = typestore
        self._offered_qos = offered_qos
        self._qos: dict[str, list] = {}          # topic -> offered QoS, frozen per bag
        self._topics: dict[str, dict] = {}       # topic -> topics_with_message_count entry
        self._files: list[dict] = []
        self._start = 2**63 - 1
        self._end = 0
        self.custom_data: dict[str, str] = {}
        self._writer = None
        self._connections: dict[str, object] = {}
        self._segment = 0
        self._opened_at = 0.0
        self.message_count = 0
        self.lost = SampleGaps()

    # -- writing -------------------------------------------------------------------------------
    def write(self, topic: str, msgtype: str, stamp_ns: int, data) -> None:
        """Append one message (CDR bytes) with the bag time stamp ``stamp_ns``."""
        if self._writer is None:
            self._open_segment()
        connection = self._connections.get(topic)
        if connection is None:
            if topic not in self._qos:
                self._qos[topic] = self._offered_qos(topic)
            connection = self._writer.add_connection(
                topic, msgtype, typestore=self._typestore, serialization_format="cdr",
                offered_qos_profiles=self._qos[topic])
            self._connections[topic] = connection
        self._writer.write(connection, stamp_ns, data)

    def fail(self, error: BaseException) -> None:
        """A write error: the bag takes nothing more; its open segment is given up."""
        self.broken = self.broken or _error_text(error)
        writer, self._writer = self._writer, None
        if writer is not None:
            try:
                writer.abort()     # closes its file: the space of the removed segment comes back
            except Exception:  # noqa: BLE001 - the segment is given up whatever its writer says
                pass
            shutil.rmtree(writer.path, ignore_errors=True)
            self._segment += 1     # a later segment never meets the remains of this one

    def note_unwritten(self, sample: int) -> None:
        """One ``true_state`` message (sample index, or message count in realtime) not written."""
        if not self.unwritten:
            self.unwritten = [sample, sample, 0]
        self.unwritten[1] = sample
        self.unwritten[2] += 1

    def note_run(self, first: int, last: int) -> int:
        """Record samples ``first`` to ``last`` written (sample indices of ``true_state``, or
        target sequences of servo records); returns the samples newly found missing before them."""
        before = self.lost.count
        if self.lost.note_run(first, last):
            self.custom_data[LOST_KEY] = self.lost.as_json()
        return self.lost.count - before

    def note_end(self, sample: int) -> int:
        """The goal ended at ``sample``: returns the samples missing after the newest written."""
        before = self.lost.count
        if self.lost.expect_until(sample):
            self.custom_data[LOST_KEY] = self.lost.as_json()
        return self.lost.count - before

    def note_records(self, sequences) -> int:
        """:meth:`note_run` for each run of consecutive target sequences of servo records (in
        order); a sample missing between them was lost on the socket, by a full ring or on the
        way here: the bag has no record of it."""
        ends = np.flatnonzero(np.diff(sequences) != 1)
        return sum(self.note_run(int(sequences[first]), int(sequences[last]))
                   for first, last in zip(np.r_[0, ends + 1], np.r_[ends, len(sequences) - 1]))

    def segment_age(self, now: float) -> float:
        """Wall seconds since the open segment was started (0 when none is open)."""
        return now - self._opened_at if self._writer is not None else 0.0

    def rotate(self) -> None:
        """Close the open segment (if it holds messages) so that it becomes durable."""
        writer, self._writer = self._writer, None
        if writer is None:
            return
        self._connections = {}
        if not any(writer.counts.values()):
            writer.abort()
            shutil.rmtree(writer.path, ignore_errors=True)
            return
        writer.close()
        info = load_yaml((writer.path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        suffix = ".mcap" if self.storage == "mcap" else ".db3"
        target = f"{self.path.name}_{self._segment}{suffix}"
        (writer.path / info["relative_file_paths"][0]).replace(self.path / target)
        shutil.rmtree(writer.path)
        self._segment += 1
        self._merge(info, target)
        self._write_metadata()

    def close(self) -> None:
        """Close the last segment and write the metadata once more, with what was noted since
        the last segment closed (losses, found at the end); a bag without any message is removed."""
        if not self.broken:
            self.rotate()
            if self._files:
                self._write_metadata()
        if not self._files:
            shutil.rmtree(self.path, ignore_errors=True)

    # -- internals -----------------------------------------------------------------------------
    def _open_segment(self) -> None:
        from rosbags.rosbag2 import Writer
        writer = Writer(self.path / f".seg_{self._segment:05d}", version=9,
                        storage_plugin=self._plugin)
        writer.open()
        self._writer = writer
        self._opened_at = time.monotonic()

    def _merge(self, info: dict, target: str) -> None:
        start = info["starting_time"]["nanoseconds_since_epoch"]
        duration = info["duration"]["nanoseconds"]
        count = info["message_count"]
        self._files.append({"path": target, "starting_time": {"nanoseconds_since_epoch": start},
                            "duration": {"nanoseconds": duration}, "message_count": count})
        self._start = min(self._start, start)
        self._end = max(self._end, start + duration)
        self.message_count += count
        for entry in info["topics_with_message_count"]:
            name = entry["topic_metadata"]["name"]
            if name in self._topics:
                self._topics[name]["message_count"] += entry["message_count"]
            else:
                self._topics[name] = entry

    def _write_metadata(self) -> None:
        info = {
            "version": 9,
            "storage_identifier": self.storage,
            "relative_file_paths": [f["path"] for f in self._files],
            "duration": {"nanoseconds": max(0, self._end - self._start)},
            "starting_time": {"nanoseconds_since_epoch": self._start},
            "message_count": self.message_count,
            "topics_with_message_count": list(self._topics.values()),
            "compression_format": "",
            "compression_mode": "",
            "files": self._files,
            "custom_data": dict(self.custom_data) or None,
            "ros_distro": "jazzy",
        }
        tmp = self.path / "metadata.yaml.tmp"
        tmp.write_text(dump_yaml({"rosbag2_bagfile_information": info}), "utf8")
        tmp.replace(self.path / "metadata.yaml")


@dataclass
class _GoalBag:
    bag: SegmentedBag
    goal_id: int
    start_ns: int                        # stage time of the goal's start
    end_ns: int | None = None            # stage time of its end, from the result
    done: bool = False                   # result written
    superseded: bool = False             # a newer goal exists
    last_write: float = 0.0              # wall time (time.monotonic) of the last message
    sample_time_ns: int | None = None    # Ts of the samples its bag may count (None: none)
    counting: bool = False               # it counts them whether or not any came (lockstep, or
    #                                      a servo bridge known when it started)
    last_sample: int | None = None       # the result's end sample, when its bag counts samples
    newer_start_ns: int = 2**63 - 1      # stage time of the start of the first newer goal
    states: int = 0                      # controller/state messages of the goal written
    states_published: int | None = None  # how many the controller sent, from the result

    def lacks_tail(self) -> bool:
        """Whether samples up to the result's end are neither written nor counted missing yet,
        in a bag that counts samples (or has been given some: servo records whose bridge's
        run_config has not come yet)."""
        return (self.last_sample is not None and not self.bag.broken
                and (self.counting or self.bag.lost.noted)
                and not self.bag.lost.has(self.last_sample))

    def lacks_states(self) -> bool:
        """Whether controller states the result says were published have not been written."""
        return (self.states_published is not None and not self.bag.broken
                and self.states < self.states_published)

    @property
    def key(self) -> tuple[int, int]:
        """What names the goal: its id and start time (ids start again with a new controller)."""
        return self.goal_id, self.start_ns


@dataclass
class Recorder:
    """Routes messages into bags.

    ``topics`` maps the fully qualified name of every recorded topic to its
    contract name (an entry of :data:`RECORDED_TOPICS`); ``now_ns`` is the node
    clock (sim time when ``use_sim_time``); ``offered_qos(topic)`` returns the
    offered QoS profiles (``rosbags`` ``Qos``) of the topic's publishers.

    Per goal, a message goes to the bag of the goal it belongs to by content,
    not by arrival order (subscriptions are served in no fixed order when the
    recorder lags): ``controller/state``, events and feedback carry a goal id;
    stamped messages and ``/clock`` belong to the latest goal whose stage-time
    interval ``[start_time_s, end_time_s]`` holds their stamp; ``/diagnostics`` to the
    newest goal still running when it arrives (see :data:`STATUS`).  Messages that
    arrive before their goal's message are kept in a pre-roll of the last
    :data:`PREROLL` messages.  A goal's bag is closed once its result is written
    and nothing was routed to it for :data:`RESULT_TAIL_S`; a superseded goal
    without a result, after :data:`RESULT_GRACE_S` of quiet.

    Goal and result messages pass :func:`goal_fields` / :func:`result_fields`;
    what fails, and any message that cannot be read, is dropped and reported
    through ``count_drop(kind, reason)``.  When the plant's ``run_config`` says
    lockstep, the samples missing from ``true_state`` are counted per bag
    (:class:`SampleGaps`) and in :attr:`lost_samples`; in every mode, the goal's
    ``controller/state`` messages missing from its bag in :attr:`lost_states`.
    """

    config: RecorderConfig
    topics: dict[str, str]
    now_ns: Callable[[], int]
    offered_qos: Callable[[str], list]
    log: Callable[[str], None] = print
    count_drop: Callable[[str, str], None] = lambda kind, reason: None
    bags_written: list[Path] = field(default_factory=list)

    def __post_init__(self) -> None:
        from rosbags.typesys import Stores, get_typestore
        self._typestore = get_typestore(Stores.ROS2_JAZZY)
        contract = {name: (msgtype, time_base) for name, msgtype, _, time_base in RECORDED_TOPICS}
        self._types = {full: contract[role] for full, role in self.topics.items()}
        self._by_role = {role: full for full, role in self.topics.items()}
        self._root = Path(self.config.output_dir)
        self._run_configs: dict[str, tuple[bytes, dict]] = {}
        self._goals: list[_GoalBag] = []
        # goals are known by (goal id, start ns): a restarted controller counts from 1 again
        self._finished: set[tuple[int, int]] = set()
        self._early_results: dict[tuple[int, int], tuple] = {}
        self._continuous: SegmentedBag | None = None
        self._goal_markers: list[dict] = []
        self._preroll: deque = deque(maxlen=PREROLL)
        self._sample_time_ns: int | None = None   # lockstep plant's Ts; None: no gap accounting
        self._servo_nodes: set[str] = set()       # bridges whose servo loop records every sample
        self.lost_samples = 0
        self.lost_states = 0
        self.last_gap: list[int] | None = None
        self.write_error = ""        # why the recorder cannot write now (empty: it can)
        self.unrecorded: list[dict] = []   # goals whose bag failed, until a bag names them
        self.unrecorded_count = 0
        self._next_probe = 0.0

    # -- input ---------------------------------------------------------------------------------
    def on_message(self, topic: str, raw) -> None:
        """One received message (CDR bytes) on the fully qualified ``topic``.

        A message that cannot be read is dropped and counted; nothing raises.
        """
        try:
            self._on_message(topic, raw)
        except (ValueError, TypeError, OverflowError, struct.error, UnicodeDecodeError) as error:
            self.count_drop(self.topics.get(topic, topic), f"{type(error).__name__}: {error}")

    def _on_message(self, topic: str, raw) -> None:
        msgtype, time_base = self._types[topic]
        stamp = header_stamp_ns(raw) if time_base == OWN_STAMP else self.now_ns()
        role = self.topics[topic]
        if role == interface.GOAL:
            self._on_goal(topic, raw, stamp)
        elif role == interface.RESULT:
            self._on_result(topic, raw, stamp)
        elif self.config.mode == "continuous":
            if role == interface.RUN_CONFIG:
                self._remember_run_config(raw)
            self._write_bag(self._continuous_bag(), topic, stamp, raw)
        elif role == interface.RUN_CONFIG:
            self._remember_run_config(raw)
            for entry in self._goals:
                self._write(entry, topic, stamp, raw)
        elif time_base == STATUS:
            entry = next((e for e in reversed(self._goals) if e.end_ns is None), None)
            if entry is not None:
                self._write(entry, topic, stamp, raw)
        else:
            self._preroll.append((topic, role, stamp, raw))
            entry = self._route(role, raw)
            if entry is not None:
                self._write(entry, topic, stamp, raw)

    def tick(self, now: float) -> None:
        """Periodic housekeeping (wall time ``now`` from ``time.monotonic``): rotate, expire."""
        for entry in list(self._goals):
            quiet = now - entry.last_write
            if entry.done:     # its last samples may still be on their way
                missing = entry.lacks_tail() or entry.lacks_states()
                if quiet >= (MISSING_TAIL_S if missing else RESULT_TAIL_S):
                    self._close_goal(entry)
            elif entry.superseded and quiet >= RESULT_GRACE_S:
                self._close_goal(entry)
        for bag in self._all_bags():
            if bag.segment_age(now) >= self.config.segment_s:
                self._rotate(bag)
        if self.write_error and now >= self._next_probe:
            self._next_probe = now + PROBE_PERIOD_S
            self._probe()

    def _rotate(self, bag: SegmentedBag) -> None:
        """Make the open segment durable; a write error breaks the bag instead of raising."""
        if bag.broken:
            return
        try:
            bag.rotate()
        except _write_errors() as error:
            self._failed(bag, error)
            return
        if bag.carries and bag.custom_data.get(UNRECORDED_KEY):   # on disk now: named
            self.unrecorded = [goal for goal in self.unrecorded if goal not in bag.carries]
            bag.carries = []

    def _failed(self, bag: SegmentedBag, error: BaseException) -> None:
        bag.fail(error)
        if not self.write_error:
            self.log(f"cannot write {bag.path.name}: {bag.broken}; its goal's samples are lost")
        self.write_error = bag.broken
        self._next_probe = time.monotonic() + PROBE_PERIOD_S

    def _probe(self) -> None:
        """While the recorder cannot write: a file of PROBE_BYTES in the record folder, written,
        flushed to disk and removed; once that works, new bags are tried again."""
        probe = self._root / ".write_probe"
        try:
            with open(probe, "wb") as stream:
                stream.write(b"\0" * PROBE_BYTES)
                stream.flush()
                os.fsync(stream.fileno())
        except OSError as error:
            self.write_error = _error_text(error)
        else:
            self.log(f"the record folder takes writes again (was: {self.write_error})")
            self.write_error = ""
        finally:
            try:
                probe.unlink()
            except OSError:
                pass

    def close(self) -> None:
        """Finish every open bag (on shutdown)."""
        for entry in list(self._goals):
            self._close_goal(entry)
        if self._continuous is not None:
            self._finish(self._continuous)
            self._continuous = None

    # -- routing -------------------------------------------------------------------------------
    def _route(self, role: str, raw) -> _GoalBag | None:
        """The open goal a per-sample message belongs to (see the class docstring)."""
        if role == interface.SERVO_RECORDS:
            # a chunk of records belongs to the newest goal its samples' times overlap
            first, last = _record_span(raw)
            return next((e for e in reversed(self._goals) if e.start_ns <= last
                         and (e.end_ns is None or first <= e.end_ns)), None)
        carried = _goal_id(role, raw)
        if carried is not None:
            # the newest goal of that id that had started by then: after a controller restart
            # an older goal of the same id may still be open.  A state also falls within its
            # goal's end (events may come later: left_band after the result)
            goal_id, time = carried
            state = role == interface.CONTROLLER_STATE
            return next((e for e in reversed(self._goals) if e.goal_id == goal_id
                         and not time * 1e9 < e.start_ns - 1
                         and not (state and e.end_ns is not None and time * 1e9 > e.end_ns + 1)),
                        None)
        stamp = header_stamp_ns(raw)                    # Clock has the same layout
        owner = None
        for entry in self._goals:
            if entry.start_ns <= stamp and (entry.end_ns is None or stamp <= entry.end_ns):
                if owner is None or entry.start_ns >= owner.start_ns:
                    owner = entry
        return owner

    def _write(self, entry: _GoalBag, topic: str, stamp: int, raw) -> None:
        self._write_bag(entry.bag, topic, stamp, raw)
        entry.last_write = time.monotonic()
        if self.topics[topic] == interface.CONTROLLER_STATE and not entry.bag.broken:
            entry.states += 1

    def _write_bag(self, bag: SegmentedBag, topic: str, stamp: int, raw) -> None:
        if not bag.broken:
            try:
                bag.write(topic, self._types[topic][0], stamp, raw)
            except _write_errors() as error:
                self._failed(bag, error)
        if bag.broken:
            if self.topics[topic] == interface.TRUE_STATE:   # a sample of the goal, lost
                self.lost_samples += 1
                bag.note_unwritten(round(stamp / self._sample_time_ns) if self._sample_time_ns
                                   else bag.unwritten[2] + 1 if bag.unwritten else 1)
            return
        if self._sample_time_ns and self.topics[topic] == interface.TRUE_STATE:
            sample = round(stamp / self._sample_time_ns)
            lost, what = bag.note_run(sample, sample), "samples of true_state"
        elif self.topics[topic] == interface.SERVO_RECORDS:
            sequences = _record_sequences(raw)
            lost, what, sample = bag.note_records(sequences), "servo records", int(sequences[-1])
        else:
            return
        if lost:
            self.lost_samples += lost
            self.last_gap = bag.lost.gaps[-1]
            self.log(f"{lost} {what} missing before sample {sample} in {bag.path.name}")

    def _continuous_bag(self) -> SegmentedBag:
        if self._continuous is not None and self._continuous.broken and not self.write_error:
            self._finish(self._continuous)     # the folder takes writes again: a new bag
            self._continuous = None
        if self._continuous is None:
            self._continuous = self._new_bag(bag_name(time.time()))
            self._update_run_config()
        return self._continuous

    def _all_bags(self):
        bags = [entry.bag for entry in self._goals]
        return bags + ([self._continuous] if self._continuous is not None else [])

    def _remember_run_config(self, raw) -> None:
        payload = _json(raw)
        node = payload.get("node")
        if not (isinstance(node, str) and 0 < len(node) <= 255):
            raise ValueError(f"run_config node={str(node)[:40]!r}: must be a node name")
        self._run_configs[node] = (bytes(raw), payload)
        self._update_run_config()
        parameters = payload.get("parameters")
        bridge = payload.get("bridge")
        if isinstance(bridge, dict) and bridge.get("loop") == "servo":
            self._servo_nodes.add(node)        # its goals' records carry their sample sequence
        else:
            self._servo_nodes.discard(node)
        if isinstance(parameters, dict) and "sample_time" in parameters and \
                parameters.get("mode") in ("lockstep", "realtime"):   # the plant's configuration
            sample_time = parameters["sample_time"]
            lockstep = parameters["mode"] == "lockstep" and isinstance(sample_time, float) and \
                math.isfinite(sample_time) and 1e-6 <= sample_time <= 0.1
            self._sample_time_ns = round(sample_time * 1e9) if lockstep else None

    def _on_goal(self, topic: str, raw, stamp: int) -> None:
        goal = _json(raw)
        fields = goal_fields(goal)
        if isinstance(fields, str):
            self.count_drop(interface.GOAL, fields)
            return
        goal_id, start_ns, strategy = fields
        key = (goal_id, start_ns)
        if self.config.mode == "continuous":
            if all(_marker_key(marker) != key for marker in self._goal_markers):
                self._goal_markers.append(goal)
                self._continuous_markers()
            self._continuous_bag().write(topic, self._types[topic][0], stamp, raw)
            return
        if key in self._finished or any(e.key == key for e in self._goals):
            return                      # a latched goal delivered again, or already finished
        for entry in self._goals:
            entry.superseded = True
            entry.newer_start_ns = min(entry.newer_start_ns, start_ns)
            if entry.end_ns is None or entry.end_ns > start_ns:
                entry.end_ns = start_ns
        bag = self._new_bag(bag_name(time.time(), goal_id, strategy))
        bag.custom_data[GOALS_KEY] = json.dumps([goal])
        entry = _GoalBag(bag, goal_id, start_ns, last_write=time.monotonic())
        sample_time = goal.get("sample_time_s")
        if self._sample_time_ns:   # samples of the goal that never arrive count as lost, its first too
            entry.sample_time_ns, entry.counting = self._sample_time_ns, True
        elif (isinstance(sample_time, (int, float)) and not isinstance(sample_time, bool)
              and math.isfinite(sample_time) and sample_time > 0.0):
            # a servo loop's records: their sequences are k (target_time = k Ts), its first too
            entry.sample_time_ns = round(sample_time * 1e9)
            entry.counting = bool(self._servo_nodes)
        if entry.sample_time_ns:
            bag.lost.expect_from(round(start_ns / entry.sample_time_ns))
        self._goals.append(entry)
        self._update_run_config()
        config_topic = self._by_role[interface.RUN_CONFIG]
        for config_raw, _ in self._run_configs.values():
            self._write(entry, config_topic, stamp, config_raw)
        self._write(entry, topic, stamp, raw)
        for old_topic, role, old_stamp, old_raw in self._preroll:
            if self._route(role, old_raw) is entry:
                self._write(entry, old_topic, old_stamp, old_raw)
        self._rotate(bag)               # the configuration is on disk before the move goes on
        if key in self._early_results:
            self._on_result(*self._early_results.pop(key))

    def _on_result(self, topic: str, raw, stamp: int) -> None:
        result = _json(raw)
        fields = result_fields(result)
        if isinstance(fields, str):
            self.count_drop(interface.RESULT, fields)
            return
        goal_id, start_ns, end_ns = fields
        if self.config.mode == "continuous":
            self._continuous_bag().write(topic, self._types[topic][0], stamp, raw)
            for marker in self._goal_markers:
                if _marker_key(marker) == (goal_id, start_ns):
                    marker["result_code"] = result.get("code")
            self._continuous_markers()
            return
        if start_ns is None:
            return                      # the goal never started: it has no bag
        key = (goal_id, start_ns)
        entry = next((e for e in self._goals if e.key == key), None)
        if entry is None and key not in self._finished:
            # topics are delivered independently: the result may overtake its goal message
            if len(self._early_results) >= MAX_EARLY_RESULTS:   # forged ones must not pile up
                self._early_results.pop(next(iter(self._early_results)))
            self._early_results[key] = (topic, raw, stamp)
            return
        if entry is not None:
            self._write(entry, topic, stamp, raw)
            if end_ns is not None:
                entry.end_ns = min(end_ns, entry.end_ns or 2**63 - 1)
                if entry.sample_time_ns:     # a newer goal's samples are in the newer bag
                    entry.last_sample = min(round(end_ns / entry.sample_time_ns),
                                            -(-entry.newer_start_ns // entry.sample_time_ns) - 1)
            entry.states_published = _states_published(result)
            if entry.states_published is None and "states_published" in result:
                self.count_drop(interface.RESULT, f"states_published="
                                f"{str(result['states_published'])[:40]}: must be an integer in "
                                "[0, 2**53]; the goal's states are not counted")
            entry.done = True
        self._finished.add(key)

    def _close_goal(self, entry: _GoalBag) -> None:
        self._goals.remove(entry)
        self._finished.add(entry.key)
        if entry.lacks_tail():     # the goal's last samples never came
            lost = entry.bag.note_end(entry.last_sample)
            self.lost_samples += lost
            self.last_gap = entry.bag.lost.gaps[-1]
            self.log(f"{lost} samples missing at the end of {entry.bag.path.name} "
                     f"(up to sample {entry.last_sample})")
        if entry.lacks_states():
            missing = entry.states_published - entry.states
            entry.bag.custom_data[LOST_STATES_KEY] = json.dumps(
                {"count": missing, "published": entry.states_published})
            self.lost_states += missing
            self.log(f"{missing} of the {entry.states_published} controller states of goal "
                     f"{entry.goal_id} missing from {entry.bag.path.name}")
        self._finish(entry.bag)

    def _finish(self, bag: SegmentedBag) -> None:
        if not bag.broken:
            try:
                bag.close()
            except _write_errors() as error:
                self._failed(bag, error)
        if bag.broken:
            self._unrecorded(bag)
            return
        if bag.path.exists():
            self.bags_written.append(bag.path)
            self.log(f"bag written: {bag.path} ({bag.message_count} messages)")

    def _new_bag(self, name: str) -> SegmentedBag:
        """A new bag; it names the goals not recorded before it (UNRECORDED_KEY).  While the
        recorder cannot write (until its probe succeeds) the bag is broken from the start."""
        path = self._root / name
        suffix = 1
        while path.exists():
            suffix += 1
            path = self._root / f"{name}-{suffix}"
        bag = SegmentedBag(path, self.config.storage, self._typestore, self.offered_qos)
        if self.write_error and not bag.broken:
            bag.fail(OSError(f"not tried: {self.write_error}"))
            shutil.rmtree(bag.path, ignore_errors=True)
        elif bag.broken:
            self._failed(bag, OSError(bag.broken))
        if self.unrecorded and not bag.broken:
            bag.carries = list(self.unrecorded)
            bag.custom_data[UNRECORDED_KEY] = json.dumps(bag.carries)
        return bag

    def _unrecorded(self, bag: SegmentedBag) -> None:
        """A broken bag is done: its goal is named in the next bag that can be written."""
        goals = json.loads(bag.custom_data.get(GOALS_KEY, "[]"))
        first, last, count = bag.unwritten or [None, None, 0]
        entry = {"bag": bag.path.name, "error": bag.broken, "lost_true_state": count,
                 "first_lost": first, "last_lost": last,
                 "goals": [{"goal_id": g.get("goal_id"), "start_time_s": g.get("start_time_s")}
                           for g in goals if isinstance(g, dict)]}
        self.unrecorded = (self.unrecorded + [entry])[-MAX_UNRECORDED:]
        self.unrecorded_count += 1
        self.log(f"not recorded: {bag.path.name} ({bag.broken}); {count} true_state messages "
                 "lost; named in the next bag")

    def _update_run_config(self) -> None:
        text = json.dumps({node: payload for node, (_, payload) in self._run_configs.items()},
                          sort_keys=True)
        for bag in self._all_bags():
            bag.custom_data[RUN_CONFIG_KEY] = text

    def _continuous_markers(self) -> None:
        self._continuous_bag().custom_data[GOALS_KEY] = json.dumps(self._goal_markers)


def _write_errors() -> tuple:
    """What a full or failing disk raises while a bag is written."""
    from rosbags.rosbag2 import WriterError
    return OSError, WriterError


def _error_text(error: BaseException) -> str:
    return f"{type(error).__name__}: {error}"


def _marker_key(goal: dict) -> tuple[int, int]:
    """(goal id, start ns) of a goal message that passed :func:`goal_fields`."""
    return goal["goal_id"], round(goal["start_time_s"] * 1e9)


def _states_published(result: dict) -> int | None:
    """The result's count of the goal's controller states, if it has a valid one."""
    value = result.get("states_published")
    valid = isinstance(value, int) and not isinstance(value, bool) and 0 <= value <= 2**53
    return value if valid else None


def _goal_id(role: str, raw) -> tuple[int, float] | None:
    """``(goal id, stage time in s)`` a message carries (controller state, events, feedback),
    else ``None``; an invalid id is -1, an unknown time NaN."""
    if role == interface.CONTROLLER_STATE:
        values = float64_array(raw)
        index, time_index = interface.state_index("goal_id"), interface.state_index("time")
        value = values[index] if len(values) > index else -1.0
        time = values[time_index] if len(values) > time_index else math.nan
        return (int(value) if math.isfinite(value) and 1 <= value <= MAX_GOAL_ID else -1), time
    if role in (interface.CONTROLLER_EVENTS, interface.FEEDBACK):
        payload = _json(raw)
        value, time = payload.get("goal_id"), payload.get("time_s")
        time = float(time) if isinstance(time, (int, float)) and not isinstance(time, bool) else math.nan
        return (value if _valid_goal_id(value) else -1), time
    return None


def _records(raw) -> np.ndarray:
    """The records of a SERVO_RECORDS message, one row each (ValueError if not whole records)."""
    values = float64_values(raw)
    width = len(interface.SERVO_RECORD_FIELDS)
    if len(values) < width or len(values) % width:
        raise ValueError(f"{interface.SERVO_RECORDS}: {len(values)} values, not whole records of "
                         f"{width}")
    return np.reshape(values, (-1, width))


def _record_span(raw) -> tuple[float, float]:
    """Target times (ns) of the first and the last record of a SERVO_RECORDS message."""
    times = _records(raw)[:, interface.SERVO_RECORD_FIELDS.index("time")]
    return times[0] * 1e9, times[-1] * 1e9


def _record_sequences(raw) -> np.ndarray:
    """The target sequence of each record of a SERVO_RECORDS message, as integers."""
    return _records(raw)[:, interface.SERVO_RECORD_FIELDS.index("sequence")].astype(np.int64)


def _json(raw) -> dict:
    """The JSON object in a std_msgs/String message (``{}`` when it is not one)."""
    try:
        payload = json.loads(string_data(raw))
    except (ValueError, struct.error):
        return {}
    return payload if isinstance(payload, dict) else {}
