"""Settling runs from recorded bags: load, measure, compare (no ROS node).

A bag written by the recorder (or any rosbag2 bag with the contract's topics)
is read with ``rosbags``' ``AnyReader``; each goal found in its ``move/goal``
messages becomes one :class:`Run` with that goal's samples of
``controller/state``, its events, its result, the latched ``run_config`` of
every node and (optionally) the plant's ``true_state``.  Metrics are those of
:func:`stage_control.metrics.compute_metrics` on the run's ``time`` and
``measured_carriage``, counted from the goal's ``reference_end_s``.

Decoding: every JSON message (goal, result, events, run_config) is decoded
with ``rclpy.serialization.deserialize_message``.  The per-sample topics
(``controller/state``, ``true_state``: one message per sample, 10^5 per run)
are decoded in bulk with numpy from their CDR layout (:mod:`stage_control.bags.cdr`);
every group of identically shaped messages is checked against rclpy on its
first and last message, and a message whose shape differs is decoded by rclpy.
"""
from __future__ import annotations

import json
import statistics
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stage_control import interface
from stage_control.bags import cdr, mcap_scan
from stage_control.metrics import SettlingMetrics, compute_metrics

STRING = "std_msgs/msg/String"
FLOAT64_ARRAY = "std_msgs/msg/Float64MultiArray"
JOINT_STATE = "sensor_msgs/msg/JointState"
#: a header stamp (integer ns) and a controller time (float s) of the same sample may differ by this
STAMP_TOLERANCE_S = 1.0e-9


# -- decoding ---------------------------------------------------------------------------------
def _message_class(msgtype: str):
    import importlib
    package, sub, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.{sub}"), name)


def decode(raw, msgtype: str):
    """One message with rclpy (the reference decoder)."""
    from rclpy.serialization import deserialize_message
    return deserialize_message(bytes(raw), _message_class(msgtype))


def _groups(raws: list) -> dict[int, list[int]]:
    by_length: dict[int, list[int]] = {}
    for index, raw in enumerate(raws):
        by_length.setdefault(len(raw), []).append(index)
    return by_length


def _rows(raws: list, indices: list[int]) -> np.ndarray:
    return np.frombuffer(b"".join(bytes(raws[i]) for i in indices), dtype=np.uint8).reshape(
        len(indices), -1)


def _doubles(rows: np.ndarray, offset: int, count: int) -> np.ndarray:
    if not count:
        return np.empty((len(rows), 0))
    return np.ascontiguousarray(rows[:, offset:offset + 8 * count]).view("<f8").reshape(-1, count)


def _same(rows: np.ndarray, regions) -> np.ndarray:
    """Rows whose bytes in every ``(start, stop)`` region equal the first row's."""
    same = np.ones(len(rows), dtype=bool)
    for start, stop in regions:
        block = rows[:, start:stop]
        same &= (block == block[0]).all(axis=1)
    return same


def decode_float64_arrays(raws: list) -> np.ndarray:
    """``data`` of many ``std_msgs/Float64MultiArray`` as one ``(n, width)`` array (NaN-padded)."""
    decoded: list = [None] * len(raws)
    for indices in _groups(raws).values():
        first = raws[indices[0]]
        if first[1] != 1:                                   # big-endian: leave it to rclpy
            continue
        count_at, data_at, count, _ = cdr.float64_array_layout(first)
        rows = _rows(raws, indices)
        same = _same(rows, [(4, count_at + 4)])
        values = _doubles(rows, data_at, count)
        _check(values[0], decode(first, FLOAT64_ARRAY).data)
        if same[-1]:
            _check(values[-1], decode(raws[indices[-1]], FLOAT64_ARRAY).data)
        for row, index in enumerate(indices):
            if same[row]:
                decoded[index] = values[row]
    for index, values in enumerate(decoded):
        if values is None:
            decoded[index] = np.asarray(decode(raws[index], FLOAT64_ARRAY).data, dtype=float)
    width = max((len(v) for v in decoded), default=0)
    out = np.full((len(raws), width), np.nan)
    for index, values in enumerate(decoded):
        out[index, :len(values)] = values
    return out


@dataclass
class JointStates:
    """Many ``sensor_msgs/JointState``: stamps (s) and ``(n, joints)`` arrays (NaN where absent)."""

    time: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray


def decode_joint_states(raws: list, joints: int = 2) -> JointStates:
    """Stamps, positions, velocities and efforts of many JointStates (first ``joints`` entries)."""
    n = len(raws)
    out = JointStates(np.empty(n), *(np.full((n, joints), np.nan) for _ in range(3)))
    done = np.zeros(n, dtype=bool)
    for indices in _groups(raws).values():
        first = raws[indices[0]]
        if first[1] != 1:
            continue
        layout = cdr.joint_state_layout(first)
        rows = _rows(raws, indices)
        same = _same(rows, layout["fixed"])
        stamps = rows[:, 4:12].copy().view("<i4")
        seconds = stamps[:, 0].astype(float) + stamps[:, 1].view("<u4").astype(float) * 1e-9
        reference = decode(first, JOINT_STATE)
        index = np.asarray(indices)
        keep = index[same]
        out.time[keep] = seconds[same]
        for name in ("position", "velocity", "effort"):
            _, data_at, count = layout[name]
            values = _doubles(rows, data_at, count)[:, :joints]
            _check(values[0], list(getattr(reference, name))[:joints])
            getattr(out, name)[keep, :values.shape[1]] = values[same]
        done[keep] = True
    for index in np.flatnonzero(~done):
        message = decode(raws[index], JOINT_STATE)
        out.time[index] = interface.stamp_to_seconds(message.header.stamp)
        for name in ("position", "velocity", "effort"):
            values = list(getattr(message, name))[:joints]
            getattr(out, name)[index, :len(values)] = values
    return out


def _check(bulk: np.ndarray, reference) -> None:
    reference = np.asarray(reference, dtype=float)
    if bulk.shape != reference.shape or not np.array_equal(bulk, reference, equal_nan=True):
        raise ValueError("bulk CDR decoding disagrees with rclpy; the bag has an unexpected layout")


# -- runs -------------------------------------------------------------------------------------
@dataclass
class Run:
    """One goal of a recorded bag: its configuration, signals, events and result (SI units)."""

    bag: str
    goal: dict
    result: dict | None
    run_config: dict                       # node name -> run_config payload
    state: dict                            # STATE_FIELDS name -> array, this goal's samples
    events: list
    true_state: JointStates | None = None  # the plant's state during the goal (if loaded)
    lost_samples: dict | None = None       # the bag's stage_control/lost_samples, if it has one
    lost_states: int = 0                   # the goal's controller states missing from the bag
    held: dict | None = None               # STATE_FIELDS name -> array, samples after the goal
                                           # (goal id 0, holding its setpoint) until the next goal

    @property
    def goal_id(self) -> int:
        """The goal id of the controller."""
        return int(self.goal["goal_id"])

    @property
    def strategy(self) -> str:
        """Controller strategy of the goal."""
        return str(self.goal.get("strategy") or self.goal.get("controller", {}).get("strategy"))

    @property
    def code(self) -> str | None:
        """Result code, ``None`` when the bag has no result for the goal."""
        return None if self.result is None else self.result.get("code")

    def node_config(self, name: str) -> dict:
        """run_config of the node called ``name`` (in any namespace); empty if not recorded."""
        for node, payload in self.run_config.items():
            if node.rsplit("/", 1)[-1] == name:
                return payload
        return {}

    @property
    def plant(self) -> dict:
        """The plant's model parameters from its run_config (empty if not recorded)."""
        return self.node_config(interface.PLANT_NODE).get("plant") or {}

    @property
    def two_mass(self) -> bool:
        """Whether the plant has two masses (motor and carriage)."""
        return len(self.plant.get("masses") or ()) == 2

    @property
    def label(self) -> str:
        """Short name: bag folder and goal id."""
        return f"{Path(self.bag).name}#{self.goal_id}"

    def resets(self) -> int:
        """Reset events of this goal."""
        return sum(1 for e in self.events if e.get("kind") == "reset")

    def switches(self) -> int:
        """Switch events of this goal."""
        return sum(1 for e in self.events if e.get("kind") == "switch")

    def metrics(self, band: float | None = None) -> SettlingMetrics:
        """Settling metrics of the run (band defaults to the goal's ``band_m``)."""
        goal = self.goal
        return compute_metrics(
            self.state["time"], self.state["measured_carriage"], float(goal["setpoint_m"]),
            float(goal.get("start_m", 0.0)), float(goal["reference_end_s"]),
            band=float(goal.get("band_m") or 1e-8) if band is None else band,
            dwell=float(goal.get("dwell_s") or 0.0), resets=self.resets(),
            switches=self.switches(), force=self.state["force"])

    def settled_at(self, band: float | None = None) -> float | None:
        """``settled_at_s`` (stage s) over the goal's samples and the held ones up to the next goal.

        ``None`` if the carriage was outside the band at the last of them (or
        inside for less than the dwell): in position once, perhaps, but not settled."""
        if not self.held or not len(self.held["time"]):
            return self.metrics(band).settled_at_s
        goal = self.goal
        time = np.concatenate((self.state["time"], self.held["time"]))
        measured = np.concatenate((self.state["measured_carriage"], self.held["measured_carriage"]))
        return compute_metrics(
            time, measured, float(goal["setpoint_m"]), float(goal.get("start_m", 0.0)),
            float(goal["reference_end_s"]),
            band=float(goal.get("band_m") or 1e-8) if band is None else band,
            dwell=float(goal.get("dwell_s") or 0.0)).settled_at_s

    def summary(self, band: float | None = None) -> dict:
        """The JSON object of ``stage-analyze --json`` for this run."""
        controller = dict(self.goal.get("controller") or {})
        time = self.state["time"]
        plant_parameters = self.node_config(interface.PLANT_NODE).get("parameters") or {}
        return {
            "bag": self.bag, "goal_id": self.goal_id, "strategy": self.strategy,
            "code": self.code, "message": None if self.result is None else self.result.get("message"),
            "preset": plant_parameters.get("preset"),
            "target_m": float(self.goal["setpoint_m"]), "start_m": float(self.goal.get("start_m", 0.0)),
            "duration_s": float(time[-1] - time[0]) if len(time) else 0.0,
            "sample_time_s": self.goal.get("sample_time_s"),
            "reference_end_s": float(self.goal["reference_end_s"]),
            "alpha": controller.get("alpha"), "controller": controller,
            "samples": int(len(time)),
            "lost_samples": (self.lost_samples or {}).get("count", 0),
            "lost_states": self.lost_states,
            **self.metrics(band).as_dict(),
            "held_s": float(self.held["time"][-1] - time[-1]) if self.held and len(self.held["time"]) else 0.0,
            "settled_at_s": self.settled_at(band),
            "left_band": sum(1 for e in self.events if e.get("kind") == "left_band"),
            "reported": self.result,
        }

    def signals(self, band: float | None = None):
        """:class:`stage_control.bags.plotting.RunSignals` of the run (2-DOF parts from true_state)."""
        from stage_control.bags.plotting import RunSignals
        time = self.state["time"]
        target = float(self.goal["setpoint_m"])
        signals = RunSignals(
            title=f"{self.label}: {self.strategy}" + (
                f" alpha={self.goal['controller']['alpha']:g}"
                if self.strategy == "reset_pid" and "alpha" in self.goal.get("controller", {})
                else ""),
            time=time, error=self.state["measured_carriage"] - target, force=self.state["force"],
            band=float(self.goal.get("band_m") or 1e-8) if band is None else band,
            reset_times=[e["time_s"] for e in self.events if e.get("kind") == "reset"],
            switch_times=[e["time_s"] for e in self.events if e.get("kind") == "switch"],
            integral=self.state["integral"])
        if self.two_mass and self.true_state is not None and len(self.true_state.time):
            x1, x2, v1, v2 = self.plant_motion(time)
            signals.motor_position, signals.load_position = x1, x2
            signals.internal_force = self.internal_force(x1, x2, v1, v2)
        return signals

    def plant_motion(self, time: np.ndarray):
        """``x1, x2, v1, v2`` of the true state, interpolated onto ``time``."""
        ts = self.true_state
        order = np.argsort(ts.time, kind="stable")
        columns = [ts.position[:, 0], ts.position[:, 1], ts.velocity[:, 0], ts.velocity[:, 1]]
        return tuple(np.interp(time, ts.time[order], c[order]) for c in columns)

    def internal_force(self, x1, x2, v1, v2) -> np.ndarray:
        """Force of the coupling on the carriage, ``k (x2 - x1) + d (v2 - v1)`` (N)."""
        return (float(self.plant.get("stiffness", 0.0)) * (x2 - x1)
                + float(self.plant.get("damping", 0.0)) * (v2 - v1))


def bag_folders(paths) -> list[Path]:
    """Bag folders from the given paths: a bag itself, or a folder holding bags."""
    out = []
    for path in map(Path, paths):
        if (path / "metadata.yaml").is_file():
            out.append(path)
        elif path.is_dir() and (inner := sorted(p.parent for p in path.glob("*/metadata.yaml"))):
            out.extend(inner)
        else:
            raise FileNotFoundError(f"{path}: not a rosbag2 bag (no metadata.yaml) nor a folder of bags")
    return out


_READ = (interface.CONTROLLER_STATE, interface.CONTROLLER_EVENTS, interface.GOAL,
         interface.RESULT, interface.RUN_CONFIG, interface.TRUE_STATE)


def _role(topic: str) -> str | None:
    """The contract name of a recorded topic in any namespace (``/stage/move/goal`` -> ``move/goal``)."""
    return next((name for name in _READ if topic.endswith("/" + name)), None)


def _read_bag(path: Path, true_state: bool) -> dict:
    """Raw payloads per contract topic: MCAP bags by the fast scan, others through rosbags."""
    from rosbags.highlevel import AnyReader
    wanted = {interface.CONTROLLER_STATE, interface.CONTROLLER_EVENTS, interface.GOAL,
              interface.RESULT, interface.RUN_CONFIG}
    if true_state:
        wanted.add(interface.TRUE_STATE)
    raws: dict[str, list] = {name: [] for name in wanted}
    files = sorted(path.glob("*.mcap"))
    if files and not any(path.glob("*.db3")):
        for topic, payloads in mcap_scan.scan(files, lambda t: _role(t) in wanted).items():
            raws[_role(topic)].extend(payloads)
        return raws
    with AnyReader([path]) as reader:
        lists = {c.id: raws[_role(c.topic)] for c in reader.connections if _role(c.topic) in wanted}
        connections = [c for c in reader.connections if c.id in lists]
        for connection, _, raw in reader.messages(connections=connections):
            lists[connection.id].append(raw)
    return raws


def _json_messages(raws: list) -> list[dict]:
    out = []
    for raw in raws:
        try:
            payload = json.loads(decode(raw, STRING).data)
        except ValueError:
            continue
        if isinstance(payload, dict):
            out.append(payload)
    return out


def load_runs(bag_paths, true_state: bool = True) -> list[Run]:
    """Every goal in the bags as a :class:`Run` (bags in the given order, goals by id).

    ``bag_paths``: bag folders or folders of bags.  A goal without any
    controller sample in a bag is skipped.  ``true_state=False`` skips the
    plant's state (only the plots need it).
    """
    runs = []
    fields = interface.STATE_FIELDS
    for path in bag_folders(bag_paths):
        raws = _read_bag(path, true_state)
        goals = _goals_in_order(_json_messages(raws[interface.GOAL]))
        results = _results_by_goal(_json_messages(raws[interface.RESULT]))
        configs = {str(c.get("node")): c for c in _json_messages(raws[interface.RUN_CONFIG])}
        events = _json_messages(raws[interface.CONTROLLER_EVENTS])
        table = decode_float64_arrays(raws[interface.CONTROLLER_STATE])
        if table.size and table.shape[1] < len(fields):
            raise ValueError(f"{path}: controller/state has {table.shape[1]} fields, "
                             f"expected {len(fields)} ({', '.join(fields)})")
        joint_states = decode_joint_states(raws[interface.TRUE_STATE]) if true_state else None
        lost, lost_states = _losses(path)
        for index, goal in enumerate(goals):
            if not table.size:
                break
            goal_id, start = int(goal["goal_id"]), float(goal["start_time_s"])
            # the next goal of the same id (a restarted controller counts from 1 again) ends it
            until = next((float(g["start_time_s"]) for g in goals[index + 1:]
                          if int(g["goal_id"]) == goal_id), np.inf)
            times = table[:, 0]
            rows = table[(table[:, fields.index("goal_id")] == goal_id)
                         & (times >= start - STAMP_TOLERANCE_S) & (times < until - STAMP_TOLERANCE_S)]
            _, unique = np.unique(rows[:, 0], return_index=True)   # sorted by time, no repeats
            rows = rows[unique]
            if not len(rows):
                continue
            state = {name: rows[:, i] for i, name in enumerate(fields)}
            held = _held_after(table, rows[-1, 0], goal_id, until)
            plant = None
            if joint_states is not None:
                inside = ((joint_states.time >= rows[0, 0] - STAMP_TOLERANCE_S)
                          & (joint_states.time <= rows[-1, 0] + STAMP_TOLERANCE_S))
                plant = JointStates(*(getattr(joint_states, f)[inside]
                                      for f in ("time", "position", "velocity", "effort")))
            result = results.get((goal_id, start), results.get((goal_id, None)))
            runs.append(Run(bag=str(path), goal=goal, result=result,
                            run_config=configs, state=state,
                            events=[e for e in events if e.get("goal_id") == goal_id
                                    and _within(e.get("time_s"), start, until)],
                            true_state=plant, lost_samples=lost, lost_states=lost_states,
                            held=held))
    return runs


def _losses(path: Path) -> tuple[dict | None, int]:
    """The recorder's counts of what is missing from the bag (metadata custom_data): the
    samples (LOST_KEY, None if none) and the goal's controller states (LOST_STATES_KEY)."""
    from stage_control.bags.recording import LOST_KEY, LOST_STATES_KEY, load_yaml
    try:
        info = load_yaml((Path(path) / "metadata.yaml").read_text())
        custom = info["rosbag2_bagfile_information"].get("custom_data") or {}
    except (OSError, KeyError, TypeError, ValueError, AttributeError):
        return None, 0
    try:
        samples = json.loads(custom[LOST_KEY]) if custom.get(LOST_KEY) else None
    except (TypeError, ValueError):
        samples = None
    try:
        states = int(json.loads(custom[LOST_STATES_KEY])["count"]) if custom.get(LOST_STATES_KEY) else 0
    except (TypeError, ValueError, KeyError):
        states = 0
    return samples, states


def _goals_in_order(goals: list[dict]) -> list[dict]:
    """Goal messages with an id and a start time, once each (latched ones repeat), by start."""
    unique = {}
    for goal in goals:
        if isinstance(goal.get("goal_id"), int) and isinstance(goal.get("start_time_s"), (int, float)):
            unique.setdefault((goal["goal_id"], float(goal["start_time_s"])), goal)
    return [unique[key] for key in sorted(unique, key=lambda key: (key[1], key[0]))]


def _results_by_goal(results: list[dict]) -> dict:
    """Results by (goal id, start time s), or (goal id, None) for those without a start time."""
    out = {}
    for result in results:
        if isinstance(result.get("goal_id"), int):
            start = result.get("start_time_s")
            out[(result["goal_id"], float(start) if isinstance(start, (int, float)) else None)] = result
    return out


def _within(time, start: float, until: float) -> bool:
    """An event's stage time (s) lies in its goal's span (an event without a time does)."""
    if not isinstance(time, (int, float)):
        return True
    return start - STAMP_TOLERANCE_S <= time < until - STAMP_TOLERANCE_S


def _held_after(table: np.ndarray, last_time: float, goal_id: int, until: float) -> dict:
    """Samples without a goal (goal id 0) after ``last_time``, before any other goal's sample
    and before ``until`` (s, the start of the next goal of the same id)."""
    fields = interface.STATE_FIELDS
    time, ids = table[:, 0], table[:, fields.index("goal_id")]
    later_goals = time[(time > last_time) & (ids != 0) & (ids != goal_id)]
    until = min(until, later_goals.min()) if later_goals.size else until
    rows = table[(ids == 0) & (time > last_time) & (time < until)]
    _, unique = np.unique(rows[:, 0], return_index=True)
    rows = rows[unique]
    return {name: rows[:, i] for i, name in enumerate(fields)}


# -- comparison -------------------------------------------------------------------------------
COMPARISON_HEADER = (f"{'run':<44} {'strategy':<12} {'alpha':>5} {'code':<9} {'t_in [s]':>9} "
                     f"{'t_s [s]':>9} "
                     f"{'resets':>6} {'e_final[nm]':>11} {'overshoot[nm]':>13} {'sticks':>6} "
                     f"{'cycle':>5}")


def comparison_rows(summaries: list[dict]) -> list[str]:
    """The comparison table (Sec. 3.5.2 style: strategy, alpha, settling time, resets, error).

    ``t_in`` is the first in-position (``in_position_s``), ``t_s`` the settled-for-good
    time (``settled_at_s`` over the samples up to the next move, from the end of the
    reference); ``-`` when there is none."""
    rows = [COMPARISON_HEADER]
    for s in summaries:
        alpha = s.get("alpha")
        entered, settled_at = s.get("in_position_s"), s.get("settled_at_s")
        settle = None if settled_at is None else settled_at - s["reference_end_s"]
        rows.append(
            f"{Path(s['bag']).name[-38:] + '#' + str(s['goal_id']):<44} {s['strategy']:<12} "
            f"{(f'{alpha:.2f}' if isinstance(alpha, (int, float)) else '-'):>5} "
            f"{(s.get('code') or '-'):<9} {(f'{entered:9.4f}' if entered is not None else '-'):>9} "
            f"{(f'{settle:9.4f}' if settle is not None else '-'):>9} "
            f"{s['resets']:6d} {s['final_error_m'] * 1e9:11.2f} {s['overshoot_m'] * 1e9:13.2f} "
            f"{s['stick_phases']:6d} {'yes' if s['limit_cycle'] else 'no':>5}")
    return rows


def _move_key(summary: dict) -> str:
    return json.dumps([summary["strategy"], summary["controller"], summary["target_m"],
                       summary["start_m"]], sort_keys=True, default=str)


def repeatability(summaries: list[dict]) -> list[dict]:
    """Spread of the settling time over runs of the same move (Sec. 3.5.4), groups of >= 2."""
    groups: dict[str, list[dict]] = {}
    for s in summaries:
        groups.setdefault(_move_key(s), []).append(s)
    out = []
    for members in groups.values():
        if len(members) < 2:
            continue
        times = [m["settling_time_s"] for m in members if m["settling_time_s"] is not None]
        first = members[0]
        out.append({"strategy": first["strategy"], "alpha": first.get("alpha"),
                    "target_m": first["target_m"], "runs": len(members), "settled": len(times),
                    "settling_min_s": min(times) if times else None,
                    "settling_median_s": statistics.median(times) if times else None,
                    "settling_max_s": max(times) if times else None})
    return out


def repeatability_rows(groups: list[dict]) -> list[str]:
    """Text rows of :func:`repeatability`."""
    rows = [f"{'strategy':<12} {'alpha':>5} {'target[um]':>10} {'settled':>9} "
            f"{'min[s]':>9} {'median[s]':>9} {'max[s]':>9}"]
    for g in groups:
        def fmt(value):
            return f"{value:9.4f}" if value is not None else f"{'-':>9}"
        alpha = g["alpha"]
        rows.append(f"{g['strategy']:<12} {(f'{alpha:.2f}' if isinstance(alpha, (int, float)) else '-'):>5} "
                    f"{g['target_m'] * 1e6:10.3f} {str(g['settled']) + '/' + str(g['runs']):>9} "
                    f"{fmt(g['settling_min_s'])} {fmt(g['settling_median_s'])} "
                    f"{fmt(g['settling_max_s'])}")
    return rows


def write_plots(runs: list[Run], folder, band: float | None = None) -> list[str]:
    """PNG per run (error/force, 2-DOF positions and internal force) and 2-DOF phase planes."""
    from stage_control.bags.plotting import plot_phase_plane, plot_run
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for run in runs:
        stem = f"{Path(run.bag).name}_goal{run.goal_id:04d}"
        signals = run.signals(band)
        path = folder / f"{stem}.png"
        plot_run(signals, str(path))
        written.append(str(path))
        if signals.motor_position is not None:
            path = folder / f"{stem}_phase.png"
            plot_phase_plane([(run.label, signals.motor_position, signals.load_position)], str(path),
                             title=f"{run.label}: x1 against x2")
            written.append(str(path))
    return written
