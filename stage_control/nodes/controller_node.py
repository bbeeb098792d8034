"""Controller node: runs one strategy of :mod:`stage_control.controllers` on the encoder readings.

Wiring only: the control laws live in ``stage_control/controllers``, the move
lifecycle in :mod:`stage_control.goal`, the reference in
:mod:`stage_control.reference`.

The setpoint service is action-like and uses the node's standard parameter
services: an (atomic) request that sets ``setpoint`` starts a move, optionally
with ``strategy``, ``alpha`` or any gain in the same request.  The answer comes
at once: accepted, or refused with a reason naming the field and its allowed
range, and a refused request changes nothing.  rclpy drops the reason of a
successful request, so the goal id is announced on the latched ``move/goal``
topic, carrying the ``goal_tag`` string a client may set in the same request.  Feedback follows on ``move/feedback``, one result per goal on the
latched ``move/result``; ``move/cancel`` (std_srvs/Trigger) cancels.  A new goal
preempts the running one.  Gains may change between moves; a request that
changes gains while a move runs (or is accepted and waits for its first sample)
without starting a new one is refused.

Every request crosses one gate, :meth:`ControllerNode._refusal`: controller
fields against their ranges (``controllers/config.py``), move settings against
:data:`MOVE_RANGES`, the setpoint against the travel.  Every incoming reading is
checked (shape, stamp) before use; a malformed one is dropped and counted on
``/diagnostics``.  The strategy runs behind
:class:`stage_control.safety.GuardedController`, which decides whether the loop
diverged (non-finite state, outside the travel, beyond the move's span, saturated too
long); a divergence or a non-finite command is a fault: 0 N from that sample on, every
state of the controller reset, the goal ends ``FAULT``, ``controller/state`` shows the
phase ``faulted``.  ``force_limit`` (read-only, the preset's actuator ceiling) bounds
``output_limit``, so no request can command more.  The plant's latched
``run_config`` is checked against this node's preset, mode and sample time
(:mod:`stage_control.nodes.setup_check`); while they disagree, moves are refused.

In lockstep the node answers the plant only while a move runs, so simulated
time stands still between moves.  In realtime it controls on every sample and
holds the last setpoint between moves; if the carriage encoder goes silent for
more than ``stale_samples`` sample periods it commands 0 N and faults (cleared by
``move/cancel``); its loop statistics (period p50/p99, missed and stale
readings) go on ``/diagnostics``.

Composed with a hardware bridge in ``loop: servo`` (msg_docs/bridge.md), the law
runs in the bridge's servo loop (:class:`stage_control.nodes.in_process.ServoPort`):
an accepted move sends the loop its law (the prepared controller's settings and
integral term) and its reference as samples from a sample :data:`SERVO_START_LEAD_S`
ahead; every record the loop drains comes back here and passes the same
bookkeeping as a sample of the topic loop (:meth:`ControllerNode._account`:
divergence monitor, goal, events, feedback, result), with ``command`` and
``controller/state`` published for every ``decimation``-th sample only.  The runs of
records at which nothing happens but the goal's sample are taken at once
(:meth:`ControllerNode._servo_block`: the compiled scans of the goal's and the
monitor's tests), with the same outcome.  The
loop's own faults (silence, falling behind, a non-finite reading) come with its
records; the monitor's go to the loop.  Identification experiments are refused
there (their excitation is not in the compiled law).
"""
from __future__ import annotations

import bisect
import dataclasses
import json
import math
import time as wall

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import WrenchStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.qos import (
    DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_parameters)
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import Trigger

from stage_control import interface
from stage_control.bags import cdr
from stage_control.controllers import (
    ControlOutput, ControllerConfig, Measurement, ReferenceSample, warm_up)
from stage_control.controllers.config import (
    ANTIWINDUP, INTERNAL_FORCE_SOURCES, RANGES, STRATEGIES, FieldRange)
from stage_control.controllers.switched import SwitchedController
from stage_control.goal import MoveGoal
from stage_control.identification import experiment as experiments
from stage_control.nodes import in_process, setup_check
from stage_control.nodes.base import (
    StageNode, declare, json_message, publish_run_config, sample_index, spin_node)
from stage_control.nodes.loop_stats import LoopStatistics, silence_fault
from stage_control.nodes.node_health import diagnostic_array
from stage_control.nodes.stage_graph import StageWatch
from stage_control.reference import MotionLimits, make_reference
from stage_control.safety import GuardedController, SafetyLimits
from stage_control.servo import (
    R_CARRIAGE, R_EVENT, R_FAULT, R_FORCE, R_INTEGRAL, R_MOTOR, R_REFERENCE,
    R_REFERENCE_VELOCITY, R_SATURATED, R_TIME, ReferenceProgram, ServoLaw, load_block_scans,
    record_marks, record_output)
from stage_control.simulation import resolve_gains
from stage_sim.presets import PRESETS, get_preset

#: realtime: default stale limit in sample periods (measured, see msg_docs/parameters.md)
DEFAULT_STALE_SAMPLES = 100
#: servo loop: a move's reference starts this far (s of stage time) after the newest sample
#: drained when it is accepted, so that its program is in the loop before its first sample
SERVO_START_LEAD_S = 0.1
#: realtime: the stale check runs at least this far apart (wall s)
STALE_CHECK_MIN_S = 1e-3
#: lockstep: a move requested while time stands still starts once every subscriber of
#: controller/state, command and move/feedback is matched, so that a recorder that joined
#: just before gets the first sample; checked this often (wall s) ...
STATE_MATCH_CHECK_S = 0.01
#: ... and started at the latest this long (wall s) after the request
STATE_MATCH_WAIT_S = 2.0

# _publish_state writes the entries in this order without looking the names up
assert interface.STATE_FIELDS == (
    "time", "goal_id", "reference", "reference_velocity", "measured_carriage", "measured_motor",
    "error", "force", "proportional", "integral", "derivative", "phase", "mode", "resets")

#: controller fields that are names, not numbers (the numbers have their ranges in config.RANGES)
TEXT_FIELDS = ("strategy", "antiwindup", "internal_force_source")
ALLOWED_TEXT = {"strategy": STRATEGIES, "antiwindup": ANTIWINDUP,
                "internal_force_source": INTERNAL_FORCE_SOURCES}
#: the stage's force ceiling: finite, within the range of the config's output_limit
FORCE_LIMIT = dataclasses.replace(RANGES["output_limit"], unlimited=False)
#: allowed ranges of the move settings
MOVE_RANGES = {
    "band": FieldRange(1.0e-12, 1.0e-3, "m"),
    "dwell": FieldRange(0.0, 3600.0, "s"),
    "goal_timeout": FieldRange(1.0e-3, 3600.0, "s"),
    "velocity_limit": FieldRange(1.0e-9, 10.0, "m/s"),
    "acceleration_limit": FieldRange(1.0e-9, 1.0e4, "m/s^2"),
    "jerk_limit": FieldRange(1.0e-9, 1.0e7, "m/s^3"),
    "snap_limit": FieldRange(1.0e-9, 1.0e10, "m/s^4"),
}
REFERENCES = ("step", "fourth_order")
#: move settings (and the experiment's): given in a request with ``setpoint`` they apply to
#: that move only; set on their own they become the settings of later moves (as gains do)
MOVE_SETTINGS = tuple(MOVE_RANGES) + ("reference",) + tuple(
    name for name in experiments.default_settings(1.0e-3, 1.0) if name != "experiment")
#: what one move request is: never stored, refused without a setpoint (unless the stored value)
REQUEST_ONLY = ("goal_tag", "experiment")
#: longest goal_tag (characters)
MAX_TAG_LENGTH = 256
#: the run_config reader: latched, deep enough for one message of every node of the stage
RUN_CONFIG_QOS = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST,
                            reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: a lockstep reading this many samples past the last one is taken as forged and dropped
MAX_SAMPLE_JUMP = 1000
#: a realtime reading stamped this far past the node's clock is dropped (s)
MAX_FUTURE_STAMP_S = 1.0


class ControllerNode(StageNode):
    """Closes the loop on the encoder topics and serves moves (see the module docstring)."""

    action_parameters = ("setpoint",)

    def __init__(self) -> None:
        super().__init__(interface.CONTROLLER_NODE)
        self.preset_name = declare(self, "preset", "nano_stage",
                                   "preset for the defaults: " + ", ".join(PRESETS), read_only=True)
        preset = get_preset(self.preset_name)
        self.preset = preset
        self.mode = declare(self, "mode", "lockstep", "lockstep or realtime", read_only=True,
                            choices=interface.LOOP_MODES)
        self.sample_time = declare(self, "sample_time", preset.sample_time, "sample time Ts (s)",
                                   low=1e-6, high=0.1, read_only=True)
        low, high = preset.travel
        self.travel = (declare(self, "travel_min", float(low), "lowest allowed setpoint (m)",
                               read_only=True),
                       declare(self, "travel_max", float(high), "highest allowed setpoint (m)",
                               read_only=True))
        self.feedback_period = declare(self, "feedback_period", 0.05,
                                       "feedback every this much stage time (s)", low=1e-3, high=0.1,
                                       read_only=True)
        self.band_watch_time = declare(self, "band_watch_time", 0.0,
                                       "lockstep: stage time (s) the clock runs on after a "
                                       "SUCCEEDED result while the band is watched", low=0.0,
                                       high=3600.0, read_only=True)
        self.stale_samples = declare(
            self, "stale_samples", DEFAULT_STALE_SAMPLES,
            "realtime: fault when the carriage encoder has been silent for more than this many "
            "sample periods Ts", low=2, high=1_000_000, read_only=True)
        # moves refused while a stage name is doubled or the recorder cannot write (stage_graph)
        self.stage_watch = StageWatch(self, declare(
            self, "require_recording", False, "refuse moves while the recorder reports that it "
            "cannot write (the bring-up sets it when it records)", read_only=True))
        self._sim_time = bool(self.get_parameter("use_sim_time").value)
        self.loop = LoopStatistics()
        self.missed_samples = self.stale_readings = 0
        self._last_reading_stamp_ns = None
        self.force_limit = declare(
            self, "force_limit", float(preset.force_limit), "the stage's force ceiling (N): the "
            "actuator's limit, from the preset (stage_sim/presets.py, sources['force_limit']); "
            "output_limit can only lower it", low=FORCE_LIMIT.low, high=FORCE_LIMIT.high,
            read_only=True)
        if not FORCE_LIMIT.contains(self.force_limit):
            raise ValueError(f"force_limit={self.force_limit!r} is outside the allowed range: "
                             f"{FORCE_LIMIT.text()}")
        #: output_limit may lower the ceiling, never raise it
        self.output_range = dataclasses.replace(FORCE_LIMIT, high=self.force_limit)
        self.values = self._declare_fields(preset)
        self.values["setpoint"] = declare(self, "setpoint", float(preset.start),
                                          "target of the carriage (m); setting it starts a move",
                                          low=self.travel[0], high=self.travel[1])
        self.values["goal_tag"] = declare(
            self, "goal_tag", "", "free text echoed on move/goal and move/result; belongs to the "
            "one request that sets it with setpoint", constraints=f"at most {MAX_TAG_LENGTH} "
            "characters; only together with setpoint")
        self._request_settings: dict = {}
        self._declare_experiment()
        problems = self._refusal(self.values, starts_move=False)
        if problems:
            raise ValueError(f"start parameters: {problems.removeprefix('refused: ')}")
        self.config = self._config_from(self.values)
        self.guarded = GuardedController(self.config, self.sample_time, SafetyLimits(
            self.travel[0], self.travel[1],
            margin=declare(self, "travel_margin", 1.0e-3, "fault when a reading is this far "
                           "outside the travel (m)", low=0.0, high=1.0, read_only=True),
            saturation_timeout=declare(self, "saturation_timeout", 10.0, "fault when the command "
                                       "stays saturated longer (s of stage time)", low=1e-3,
                                       high=3600.0, read_only=True),
            excursion_limit=declare(self, "excursion_limit", 0.0, "fault when the carriage is this "
                                    "far outside the latest move's span: its start, its setpoint, "
                                    "the carriage at its first sample (m; 0: not checked)",
                                    low=0.0, high=1.0, read_only=True)))
        self.goal: MoveGoal | None = None
        self.goal_count = 0
        self.hold_position = float(preset.start)
        self.last_sample = -1
        # per joint: (the sample of its latest reading, position m); see _on_reading for the sample
        self.latest: dict[str, tuple[object, float]] = {}
        self._last_carriage = math.nan   # m, the latest carriage reading controlled (NaN: none yet)
        self._span_carried: tuple[float, ...] = ()   # m, what a preempting move's span must cover
        self.last_carriage_wall = None
        self.samples_processed = 0
        self._next_feedback = 0.0
        self._resets_before = self._switches_before = 0
        qos = interface.stream_qos()
        # the per-sample messages are written as bytes and the readings read from bytes
        # (stage_control.bags.cdr): rclpy's message objects cost more than the control law
        self._command_writer = cdr.wrench_stamped_writer("motor")
        fields = len(interface.STATE_FIELDS)
        self._state_writer = cdr.float64_array_writer(
            [(",".join(interface.STATE_FIELDS), fields, fields)], fields)
        # the loop's topics are delivered in process first (nodes/in_process.py): composed with a
        # hardware bridge, the bridge's receive thread runs this loop and sends the command
        self.command_publisher = self.loop_publisher(WrenchStamped, interface.COMMAND, qos)
        self.excitation_publisher = self.create_publisher(WrenchStamped, interface.EXCITATION, qos)
        self._excitation_message = WrenchStamped()
        self._excitation_message.header.frame_id = "motor"
        self.state_publisher = self.create_publisher(Float64MultiArray, interface.CONTROLLER_STATE, qos)
        self.event_publisher = self.create_publisher(String, interface.CONTROLLER_EVENTS, qos)
        self.feedback_publisher = self.create_publisher(String, interface.FEEDBACK, qos)
        self.result_publisher = self.create_publisher(String, interface.RESULT, interface.latched_qos())
        self.goal_publisher = self.create_publisher(String, interface.GOAL, interface.latched_qos())
        self.diagnostics_publisher = self.create_publisher(DiagnosticArray, interface.DIAGNOSTICS, 10)
        self.loop_subscription(JointState, interface.CARRIAGE_ENCODER, self.guard(
            lambda raw: self._on_reading("carriage", raw), "carriage_reading"), qos, stream=True)
        self.loop_subscription(JointState, interface.MOTOR_ENCODER, self.guard(
            lambda raw: self._on_reading("motor", raw), "motor_reading"), qos, stream=True)
        # as deep a request queue as the parameter services (1000, rclpy's qos_profile_parameters)
        self.create_service(Trigger, interface.CANCEL, self.guard(
            self._on_cancel, "cancel", answer=_refuse_trigger), qos_profile=qos_profile_parameters)
        #: why this controller and the plant it finds disagree (setup_check), or an empty string
        self.setup_mismatch = ""
        # every node latches its run_config on the one topic: a reader of depth 1 (the
        # latched QoS) keeps only the last of them, often its own, so this one keeps 10
        self.create_subscription(String, interface.RUN_CONFIG, self.guard(
            self._on_run_config, "run_config"), RUN_CONFIG_QOS, raw=True)
        self.add_pre_set_parameters_callback(self._take_move_settings)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._config_publisher = publish_run_config(self)
        wall_clock = _wall_clock()
        self.create_timer(1.0, self.guard(self._publish_diagnostics, "diagnostics"), clock=wall_clock)
        if self.mode == "realtime":
            # the compiled laws loaded now, not by the first sample (which would then be late)
            warm_up(self.sample_time)
            self.use_realtime_settings()
            in_process.when_servo(self._attach_servo)
            check_period = max(self.stale_samples * self.sample_time / 2.0, STALE_CHECK_MIN_S)
            self.create_timer(check_period, self.guard(self._check_stale, "stale_check"),
                              clock=wall_clock)
        else:   # runs only while a move waits for its publishers to be matched
            self._goal_start_timer = self.create_timer(
                STATE_MATCH_CHECK_S, self.guard(self._start_waiting_goal, "goal_start"), clock=wall_clock)
            self._goal_start_timer.cancel()
        for warning in self.config.warnings():
            self.get_logger().warn(warning)

    # -- parameters ------------------------------------------------------------------------
    def _declare_fields(self, preset) -> dict:
        defaults = resolve_gains(preset.gains(preset.default_strategy))
        for strategy in ("switched", "damped_reset", "ic_pid", "presliding_reset"):
            if strategy in preset.strategy_gains:
                extra = resolve_gains(preset.gains(strategy))
                for name in ("pd_kp", "pd_kd", "switch_force_tolerance", "switch_hold_time", "kd_motor",
                             "basin_error", "basin_gain", "presliding_stiffness", "presliding_elements",
                             "presliding_level_pos", "presliding_level_neg", "presliding_damping_ratio"):
                    if name in extra:
                        defaults.setdefault(name, extra[name])
        base = ControllerConfig(strategy=preset.default_strategy)
        values = {}
        for name in ControllerConfig.field_names():
            value = defaults.get(name, getattr(base, name))
            if name in TEXT_FIELDS:
                values[name] = declare(self, name, value, f"controller field {name}, "
                                       "see stage_control/controllers/config.py",
                                       constraints="one of " + ", ".join(ALLOWED_TEXT[name]))
                continue
            field_range = self.output_range if name == "output_limit" else RANGES[name]
            if isinstance(getattr(base, name), float):
                value = float(value)
            if name == "output_limit":
                value = min(value, self.force_limit)
            high = math.inf if field_range.unlimited else field_range.high
            values[name] = declare(self, name, value, f"controller field {name}: "
                                   f"{field_range.text()}, see stage_control/controllers/config.py",
                                   low=field_range.low, high=high)
        limits = MotionLimits(**preset.motion_limits) if preset.motion_limits else MotionLimits()
        move_defaults = {"band": preset.band, "dwell": preset.dwell, "goal_timeout": preset.duration,
                         "velocity_limit": limits.velocity, "acceleration_limit": limits.acceleration,
                         "jerk_limit": limits.jerk, "snap_limit": limits.snap,
                         "reference": preset.reference}
        for name, field_range in MOVE_RANGES.items():
            values[name] = declare(self, name, float(move_defaults[name]),
                                   f"move setting {name}: {field_range.text()}",
                                   low=field_range.low, high=field_range.high)
        values["reference"] = declare(self, "reference", move_defaults["reference"],
                                      "move setting reference: " + " or ".join(REFERENCES),
                                      constraints="one of " + ", ".join(REFERENCES))
        return values

    @staticmethod
    def _config_from(values: dict) -> ControllerConfig:
        return ControllerConfig(**{name: values[name] for name in ControllerConfig.field_names()})

    def _take_move_settings(self, parameters):
        """Pre-set: a move request's own settings, tag and experiment go to its goal, not the store.

        So a later request with ``setpoint`` alone runs with the stored settings, and
        ``goal_tag`` or ``experiment`` never outlive the request that set them.
        """
        self._request_settings = {}
        if not any(p.name == "setpoint" for p in parameters):
            return parameters
        kept = []
        for parameter in parameters:
            if parameter.name in MOVE_SETTINGS or parameter.name in REQUEST_ONLY:
                self._request_settings[parameter.name] = parameter.value
            else:
                kept.append(parameter)
        return kept

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        """Validate a request as a whole; a request with ``setpoint`` starts a move."""
        request_settings, self._request_settings = self._request_settings, {}
        candidate = dict(self.values)
        for parameter in parameters:
            if parameter.name in candidate:
                candidate[parameter.name] = parameter.value
        starts_move = any(p.name == "setpoint" for p in parameters)
        if not starts_move:
            for name in REQUEST_ONLY:
                if candidate[name] != self.values[name]:
                    return SetParametersResult(successful=False, reason=(
                        f"refused: {name} names one move request: set it together with setpoint"))
        move_values = {**candidate, **request_settings}
        reason = self._refusal(move_values, starts_move)
        if reason:
            return SetParametersResult(successful=False, reason=reason)
        self.values = candidate
        self.config = self._config_from(candidate)
        if not starts_move:
            return SetParametersResult(successful=True, reason="applied; takes effect with the next move")
        goal_id = self._start_goal(move_values)
        for warning in self.config.warnings():
            self.get_logger().warn(warning)
        return SetParametersResult(successful=True, reason=f"accepted goal {goal_id}")

    def _refusal(self, candidate: dict, starts_move: bool) -> str:
        """Why a request is refused, or an empty string: the one gate of every setting."""
        try:
            config = self._config_from(candidate)
        except TypeError as error:
            return f"refused: {error}"
        # a strategy the stage cannot run is the reason, before the fields it would need
        unsupported = self.preset.strategy_problem(config.strategy) if config.strategy in STRATEGIES else ""
        ceiling = [] if self.output_range.contains(config.output_limit) else [
            f"output_limit={config.output_limit!r} is outside the allowed range: "
            f"{self.output_range.text()} (force_limit, the stage's ceiling, is the most it can be)"]
        problems = ([unsupported] if unsupported else []) + ceiling + config.problems()
        for name, field_range in MOVE_RANGES.items():
            if not field_range.contains(candidate[name]):
                problems.append(f"{name}={candidate[name]!r} is outside the allowed range: "
                                f"{field_range.text()}")
        if problems:
            return "refused: " + problems[0]
        if candidate["reference"] not in REFERENCES:
            return (f"refused: reference={candidate['reference']!r}: allowed values are "
                    + ", ".join(REFERENCES))
        tag = candidate["goal_tag"]
        if not (isinstance(tag, str) and len(tag) <= MAX_TAG_LENGTH):
            return f"refused: goal_tag: a string of at most {MAX_TAG_LENGTH} characters"
        setpoint = candidate["setpoint"]
        low, high = self.travel
        if not (isinstance(setpoint, float) and math.isfinite(setpoint) and low <= setpoint <= high):
            return (f"refused: setpoint={setpoint!r} is outside the allowed range [{low:g}, {high:g}] m "
                    "(travel limits)")
        if starts_move and self.setup_mismatch:
            return f"refused: {self.setup_mismatch}; start plant and controller with one setup"
        if starts_move and self.servo is not None and self.last_sample < 0:
            return "refused: no sample from the servo loop yet (is the target running?)"
        if starts_move and self.faulted:
            return f"refused: controller is faulted ({self.faulted}); call move/cancel to clear"
        outside = self.stage_watch.refusal() if starts_move else ""
        if outside:
            return f"refused: {outside}"
        waiting = self.goal if self.goal is not None else self._pending_goal
        if not starts_move and waiting is not None:
            changed = [n for n in candidate if candidate[n] != self.values[n] and n != "goal_tag"]
            if changed:
                goal_id = self.goal.goal_id if self.goal is not None else self._pending_goal[0]
                state = "" if self.goal is not None else " (accepted, waiting for its first sample)"
                return (f"refused: {', '.join(changed)} cannot change during move {goal_id}{state}; "
                        "set them together with a new setpoint, or after the result")
        return self._experiment_refusal(candidate, starts_move)

    @staticmethod
    def _limits(values: dict) -> MotionLimits:
        return MotionLimits(values["velocity_limit"], values["acceleration_limit"],
                            values["jerk_limit"], values["snap_limit"])

    # -- moves -----------------------------------------------------------------------------
    def _start_goal(self, values: dict) -> int:
        """Create the goal of ``values`` (preempting a running one); it starts with the next sample."""
        start = self.hold_position
        if self.goal is not None:
            start = self._reference_now()
            # the carriage may still be anywhere on the way: the new move's span covers the old
            self._span_carried = self.guarded.monitor.move_span or ()
            self._finish(interface.PREEMPTED, "preempted by a new goal")
        elif self._pending_goal is not None:
            # ... and the dropped goal's, whose program a servo loop may already run
            _, dropped_start, dropped, _ = self._pending_goal
            self._span_carried += (dropped_start, dropped["setpoint"])
            self._drop_pending(interface.PREEMPTED, "preempted by a new goal before it started")
        else:
            self._span_carried = ()
        # in realtime every move starts the controller's signal histories afresh: the samples held
        # between moves are no part of it, as in lockstep (where time stands still between moves)
        if self.servo is not None:   # the loop's integral term, carried over by prepare's rule
            self.controller.integral = self._servo_integral
        self.guarded.prepare(self.config, afresh=self.mode == "realtime")
        self.goal_count += 1
        self._pending_goal = (self.goal_count, start, dict(values), self.config)
        self._pending_since = wall.monotonic()
        if self.servo is not None:
            # the lead counts from the loop's newest sample, not the newest drained one: after a
            # stall (or at start-up) the drain is behind by the records waiting in the ring
            self._servo_first = (self.last_sample + self.servo.waiting()
                                 + math.ceil(SERVO_START_LEAD_S / self.sample_time))
            self.servo.set_law(self._servo_law())
            self.servo.set_program(ReferenceProgram.sampled(
                self._move_reference(values, start, self._servo_first * self.sample_time),
                self._servo_first, self.sample_time))
        if self.mode == "lockstep":
            self._start_waiting_goal()
        return self.goal_count

    def _start_waiting_goal(self) -> None:
        """Lockstep: time stands still at an unanswered sample, so that sample starts the
        pending move, once every subscriber the graph shows of controller/state, command and
        move/feedback is matched with our publisher (or STATE_MATCH_WAIT_S after the request)."""
        if self._pending_goal is None or self.goal is not None or self.last_sample < 0 or (
                self._answered is not None and self._answered[0] == self.last_sample):
            self._goal_start_timer.cancel()
            return   # no move waits, or the next sample starts it
        matched = all(publisher.get_subscription_count() >= self.count_subscribers(publisher.topic_name)
                      for publisher in (self.state_publisher, self.command_publisher,
                                        self.feedback_publisher))
        if matched or wall.monotonic() - self._pending_since >= STATE_MATCH_WAIT_S:
            self._goal_start_timer.cancel()
            self._control(self.last_sample)
        elif self._goal_start_timer.is_canceled():
            self._goal_start_timer.reset()   # look again in STATE_MATCH_CHECK_S

    def _activate_pending(self, time: float) -> None:
        goal_id, start, values, config = self._pending_goal
        self._pending_goal = None
        self.experiment = self._plan_experiment(values, start, time)
        self._experiment_first = round(time / self.sample_time)
        if self.experiment is None:   # (an experiment's open-loop pushes are not confined)
            self.guarded.monitor.confine_to(start, values["setpoint"], self._last_carriage,
                                            *self._span_carried)
        else:
            self.guarded.monitor.release()
        self._span_carried = ()
        reference = (self.experiment.reference if self.experiment is not None
                     and self.experiment.reference is not None
                     else self._move_reference(values, start, time))
        self.goal = MoveGoal(goal_id=goal_id, setpoint=values["setpoint"], start=start,
                             strategy=values["strategy"], reference=reference, start_time=time,
                             band=values["band"], dwell=values["dwell"],
                             timeout=values["goal_timeout"], sample_time=self.sample_time,
                             controller=config.as_dict(), tag=values["goal_tag"])
        self.hold_position = values["setpoint"]
        self._resets_before = self.controller.reset_count
        self._switches_before = self.controller.switch_count
        self._servo_events = [0, 0]
        self._next_feedback = time
        # band_watch_s tells the plant how long after a SUCCEEDED result it still takes commands;
        # warnings: settings that are allowed but probably not meant (rclpy drops the reason of
        # an accepted parameter request, so the announcement is where a caller can see them)
        self.goal_publisher.publish(json_message({**self.goal.description(),
                                                  "experiment": (self.experiment.description()
                                                                 if self.experiment else None),
                                                  "band_watch_s": self.band_watch_time,
                                                  "warnings": self.config.warnings()}))

    def _move_reference(self, values: dict, start: float, time: float):
        """The reference of a plain move of ``values`` from ``start`` (m) at ``time`` (s)."""
        return make_reference(values["reference"], start, values["setpoint"],
                              self._limits(values), start_time=time)

    def _finish(self, code: str, message: str, end_time: float | None = None) -> None:
        goal, self.goal = self.goal, None
        # the band is watched after a move that got in position, not after an experiment
        in_position = code == interface.SUCCEEDED and self.experiment is None
        self.experiment = None
        self._band_watch = goal.band_watch() if in_position else None
        self._clock_runs_until = (goal.times[-1] + self.band_watch_time
                                  if in_position and goal.times else -math.inf)
        self.result_publisher.publish(json_message(goal.result(code, message, end_time)))
        self.get_logger().info(f"goal {goal.goal_id}: {code} ({message})")

    def _reference_now(self) -> float:
        """Position of the running goal's reference at the last sample (m)."""
        return self.goal.reference.sample(self.last_sample * self.sample_time).position

    def _drop_pending(self, code: str, message: str) -> int:
        """End an accepted goal that has not had a sample yet; returns its id."""
        goal_id, values = self._pending_goal[0], self._pending_goal[2]
        self._pending_goal = None
        self.result_publisher.publish(json_message(
            {"goal_id": goal_id, "tag": values["goal_tag"], "code": code, "message": message,
             "end_time_s": self.last_sample * self.sample_time}))
        return goal_id

    def _on_cancel(self, request, response):
        self.count_answer("cancel")
        if self.goal is not None:
            self.hold_position = self._reference_now()
            if self.servo is not None:
                self.servo.set_program(ReferenceProgram.hold_at(self.hold_position))
            goal_id = self.goal.goal_id
            self._finish(interface.CANCELED, "canceled on request")
            response.success, response.message = True, f"goal {goal_id} canceled; holding position"
        elif self._pending_goal is not None:
            goal_id = self._drop_pending(interface.CANCELED, "canceled before it started")
            if self.servo is not None:
                self.servo.set_program(ReferenceProgram.hold_at(self.hold_position))
            response.success, response.message = True, f"goal {goal_id} canceled before it started"
        elif self.faulted:
            # the controller was reset with the fault: the next move starts from rest
            fault = self.guarded.clear()
            self.guarded.monitor.confine_to(self.hold_position, self._last_carriage)
            if self.servo is not None:
                self.servo.clear(self._servo_law())
                self.servo.set_program(ReferenceProgram.hold_at(self.hold_position))
            response.success, response.message = True, f"fault cleared ({fault})"
        else:
            response.success, response.message = False, "no move to cancel"
        return response

    # -- the loop --------------------------------------------------------------------------
    @property
    def controller(self):
        """The running strategy's controller (stage_control.controllers)."""
        return self.guarded.controller

    @property
    def faulted(self) -> str:
        """The fault that holds the command at 0 N until move/cancel, or an empty string."""
        return self.guarded.fault

    goal: MoveGoal | None = None
    _band_watch = None   # after SUCCEEDED: the band test until the next move (goal.BandWatch)
    _clock_runs_until = -math.inf   # lockstep: stage time to which the clock runs without a goal
    _pending_goal = None
    _pending_since = 0.0     # wall s (monotonic) at which the pending goal was accepted
    experiment: experiments.Experiment | None = None
    _carriage_stamp: tuple[int, int] = (0, 0)   # (sec, nanosec) of the latest carriage reading
    _controlled_stamp: tuple[int, int] | None = None   # realtime: stamp of the last sample controlled
    _experiment_first = 0
    _answered: tuple[float, float] | None = None  # (sample, force) of the last command
    _switch_wait: dict | None = None   # switched: what the PD phase waited for at the last feedback
    servo = None   # the servo loop running the law (hardware_bridge loop: servo), or None
    _servo_decimation = 1
    _servo_first = 0        # sample at which the pending goal's program starts
    _servo_integral = 0.0   # the loop's integral term at the newest record (N)
    _servo_faults = 0       # the loop's fault count when its faults were last taken in

    def destroy_node(self) -> None:
        """Destroy the node; a wait for a servo loop that never came ends with it."""
        in_process.forget_servo(self._attach_servo)
        super().destroy_node()

    def _attach_servo(self, port) -> None:
        """The bridge's servo loop runs the law from now on, starting with this node's settings."""
        load_block_scans()   # before the first block, which would wait for them
        self.servo = port.start(self._servo_law(), ReferenceProgram.hold_at(self.hold_position))
        self._servo_decimation = port.decimation
        self._servo_events = [0, 0]   # resets and switches in the records since the goal started
        port.readers.append(self.guard(self._on_servo_records, "servo_records"))
        self.get_logger().info("the servo loop runs the control law; this node keeps the goals")

    def _servo_law(self) -> ServoLaw:
        """The compiled law of the prepared controller, from its integral term."""
        return ServoLaw(self.guarded.config, self.sample_time, self.controller.integral)

    def _on_servo_records(self, rows, one_by_one: bool = False) -> None:
        """The servo loop's records, oldest first: each the bookkeeping of one sample, as a
        sample of :meth:`_control` (the law already ran in the loop).  The records at which
        nothing happens but the goal's sample (and the decimated state) are taken as a block
        (:meth:`_servo_block`); each of the others by :meth:`_servo_record`, every one of them
        if ``one_by_one`` (the same outcome, to compare with)."""
        strategy, fault_rows = self.guarded.config.strategy, rows[:, R_FAULT].any()
        # a fault the loop reported after the last one taken in is new; fault rows before it
        # are the tail of a fault move/cancel already cleared
        status = self.servo.status() if fault_rows else {}
        new_fault = status.get("faults", 0) > self._servo_faults
        if one_by_one:
            for row in rows.tolist():   # Python floats: a numpy scalar per field costs more
                new_fault = self._servo_record(row, strategy, status, new_fault)
            return
        columns = rows.T.copy()   # each field's values in one contiguous array
        block = (columns, *record_marks(columns[R_TIME], columns[R_SATURATED], columns[R_FAULT],
                                        columns[R_EVENT], self.sample_time, self._servo_decimation))
        first = 0
        while first < len(rows):
            first = self._servo_block(block, first)
            if first < len(rows):
                new_fault = self._servo_record(rows[first].tolist(), strategy, status, new_fault)
                first += 1

    def _servo_block(self, block, first: int) -> int:
        """The records from ``first`` on at which nothing happens but the goal's sample and the
        decimated ``command`` and ``controller/state``: their bookkeeping at once; returns the
        index of the record after them.  ``block``: the records' fields (``columns[R_...]``) and
        their :func:`~stage_control.servo.record_marks`."""
        if self.faulted or self.experiment is not None:
            return first
        columns, samples, times, saturated, marked, published = block
        stop = len(times)
        after = bisect.bisect_left(marked, first)
        if after < len(marked):
            stop = marked[after]
        if self._pending_goal is not None:   # its first sample
            stop = min(stop, bisect.bisect_left(samples, self._servo_first, first))
        if self.goal is not None:   # the next feedback
            stop = min(stop, bisect.bisect_left(times, self._next_feedback, first))
        if stop == first:
            return first
        span = slice(first, stop)
        checked = (times[span], columns[R_CARRIAGE, span], columns[R_MOTOR, span],
                   columns[R_FORCE, span], saturated[span])
        count = self.guarded.monitor.first_divergence(*checked)
        if self.goal is not None:
            count = self.goal.extend(checked[0][:count], checked[1][:count], checked[3][:count],
                                     *self._servo_events)
        elif self._band_watch is not None:
            count = self._band_watch.extend(checked[1][:count])
        if not count:
            return first
        stop = first + count
        self.guarded.monitor.passed(*(values[:count] for values in checked))
        self._last_carriage = float(checked[1][count - 1])
        self.samples_processed += count
        self.last_sample = int(samples[stop - 1])
        self._servo_integral = float(columns[R_INTEGRAL, stop - 1])
        strategy = self.guarded.config.strategy
        for index in published[bisect.bisect_left(published, first):
                               bisect.bisect_left(published, stop)]:
            row = columns[:, index].tolist()
            sample_time = float(times[index])
            output = record_output(row, strategy)
            self._carriage_stamp = interface.seconds_to_stamp_fields(row[R_TIME])
            self._publish_command(sample_time, output.force)
            phase = self.goal.phase_at(sample_time, False) if self.goal is not None else "idle"
            self._publish_state(sample_time, ReferenceSample(row[R_REFERENCE],
                                                             row[R_REFERENCE_VELOCITY]),
                                row[R_CARRIAGE], row[R_MOTOR], output, self._servo_events[0],
                                phase)
        return stop

    def _servo_record(self, row: list, strategy: str, status: dict, new_fault: bool) -> bool:
        """The bookkeeping of one record (a row of floats), as a sample of :meth:`_control`;
        ``status`` the loop's (read if the block has fault rows), ``new_fault`` whether its
        fault is still to be taken in; returns that for the next record."""
        k = round(row[R_TIME] / self.sample_time)
        time = k * self.sample_time
        self.last_sample = k
        self._servo_integral = row[R_INTEGRAL]
        carriage, motor = row[R_CARRIAGE], row[R_MOTOR]
        self._last_carriage = carriage
        if self._pending_goal is not None and k >= self._servo_first:
            # at the program's first sample, whenever the loop took it
            self._activate_pending(self._servo_first * self.sample_time)
        publish = k % self._servo_decimation == 0
        if publish:
            self._carriage_stamp = interface.seconds_to_stamp_fields(row[R_TIME])
            self._publish_command(time, row[R_FORCE])
        if self.faulted:
            self._account_faulted(time, carriage, motor, publish)
            return new_fault
        output = record_output(row, strategy)
        if output.fault and not new_fault:
            return new_fault   # 0 N of the fault cleared by move/cancel, before the loop took the clear
        if output.fault:
            output = dataclasses.replace(output, fault=status.get("fault") or output.fault)
            self._servo_faults, new_fault = status["faults"], False
        output = self.guarded.judge(Measurement(time, carriage, motor), output)
        if output.fault and not row[R_FAULT]:   # the monitor's: the loop holds 0 N too
            self.servo.trip(output.fault)
            self._servo_faults += 1
        kind = int(row[R_EVENT])
        if kind:
            self._servo_events[kind - 1] += 1
        self._account(k, ReferenceSample(row[R_REFERENCE], row[R_REFERENCE_VELOCITY]),
                      carriage, motor, output, *self._servo_events, publish=publish)
        return new_fault

    def _on_reading(self, joint: str, raw: bytes) -> None:
        if self.servo is not None:
            return   # the servo loop controls every sample; these are its decimated readings
        message = self.take(raw, cdr.read_joint_state,
                            lambda reading: self._reading_problem(joint, reading), f"{joint}_reading")
        if message is None:
            return
        k = sample_index(message.stamp, self.sample_time)
        # the sample a reading belongs to: its index in lockstep, where stamps are k·Ts; in
        # realtime its exact stamp (the plant's tick time), as two ticks can round to one index
        sample = k if self.mode == "lockstep" else message.stamp
        if self.mode == "realtime" and joint == "carriage":
            self._note_realtime_reading(message)
        repeated = self.latest.get(joint, (None,))[0] == sample  # this joint's reading of k again
        self.latest[joint] = (sample, float(message.position[0]) if message.position else math.nan)
        if joint == "carriage":
            self.last_carriage_wall = wall.monotonic()
            self._carriage_stamp = message.stamp
        if not self._ready(sample):
            return
        if self.mode == "realtime":
            if message.stamp == self._controlled_stamp:
                return  # the other encoder's reading of a sample already controlled: once per sample
            self._controlled_stamp = message.stamp
        if self.mode == "lockstep" and k <= self.last_sample:
            # only a re-sent reading means the plant is still waiting; the other encoder's
            # first reading of an answered sample does not
            if repeated and self._answered is not None and self._answered[0] == k:
                if self._pending_goal is not None:
                    # the plant still waits at k: it lost or refused our answer (no move ran
                    # when it came), so sample k + 1, the pending goal's first, only comes
                    # once the plant takes k.  Announce the goal now, from k + 1.
                    self._activate_pending((k + 1) * self.sample_time)
                sample, force = self._answered
                self._publish_command(sample * self.sample_time, force)  # our answer was lost
                return
            if not (repeated and k < self.last_sample):
                return
            # the plant still waits at k, so the readings past k were not its own (forged, or
            # from a plant before a restart): go back to the plant's sample
            self.count_drop(f"{joint}_reading", f"samples {k + 1}-{self.last_sample} were not "
                            f"the plant's: back to sample {k}")
        self.last_sample = k
        if self.mode == "lockstep" and self.goal is None and self._pending_goal is None \
                and k * self.sample_time > self._clock_runs_until:
            return  # no move (and no band_watch_time left): let time stand still
        self._control(k)

    def _reading_problem(self, joint: str, message: cdr.JointStateData) -> str:
        """Why a reading cannot be used, or an empty string (a NaN position is used: it faults)."""
        if len(message.position) != 1:
            return f"{len(message.position)} positions, expected 1"
        if len(message.name) not in (0, 1) or (message.name and message.name[0] != joint):
            return f"joint names {list(message.name)[:3]!r}, expected [{joint!r}]"
        stamp_msg = message.stamp
        if stamp_msg.sec < 0 or stamp_msg.nanosec >= 1_000_000_000:
            return f"stamp {stamp_msg.sec} s {stamp_msg.nanosec} ns is not a valid time"
        k = sample_index(stamp_msg, self.sample_time)
        if self.mode == "lockstep":
            if self.last_sample >= 0 and k > self.last_sample + MAX_SAMPLE_JUMP:
                return (f"sample {k} is more than {MAX_SAMPLE_JUMP} samples past the last one "
                        f"({self.last_sample})")
        else:
            now = self._now_ns() * 1e-9
            if k * self.sample_time > now + MAX_FUTURE_STAMP_S:
                return f"stamped {k * self.sample_time - now:.3g} s in the future"
        return ""

    def _ready(self, sample) -> bool:
        """All readings the strategy needs for ``sample`` (see :meth:`_on_reading`) are in."""
        joints = ("carriage", "motor") if self.config.needs_motor_encoder else ("carriage",)
        return all(self.latest.get(j, (None,))[0] == sample for j in joints)

    def _control(self, k: int) -> None:
        """One sample of the topic loop: readings -> law -> command, then :meth:`_account`."""
        time = k * self.sample_time
        sample, carriage = self.latest["carriage"]
        self._last_carriage = carriage
        if self._pending_goal is not None:
            self._activate_pending(time)
        motor_sample, motor = self.latest.get("motor", (None, math.nan))
        motor = motor if motor_sample == sample else math.nan
        if self.faulted:   # since an earlier sample: 0 N until move/cancel
            self._publish_command(time, 0.0)
            self._account_faulted(time, carriage, motor)
            return
        reference = (self.goal.reference.sample(time) if self.goal is not None
                     else ReferenceSample(self.hold_position, 0.0))
        shape = ((lambda output: self._experiment_output(k, output))
                 if self.experiment is not None and self.goal is not None else None)
        output = self.guarded.step(Measurement(time, carriage, motor), reference, shape)
        self._publish_command(time, output.force)
        self._account(k, reference, carriage, motor, output,
                      self.controller.reset_count - self._resets_before,
                      self.controller.switch_count - self._switches_before)

    def _account_faulted(self, time: float, carriage: float, motor: float,
                         publish: bool = True) -> None:
        """A sample while faulted (0 N): its state, and the end of a goal started after the fault."""
        if publish:
            self._publish_state(time, ReferenceSample(self.hold_position, 0.0), carriage, motor,
                                ControlOutput(0.0, math.nan, 0.0, self.controller.integral, 0.0,
                                              self.controller.mode, fault=self.faulted), 0)
        if self.goal is not None:   # accepted before the fault, started after it
            self._finish(interface.FAULT, self.faulted, end_time=time)

    def _account(self, k: int, reference: ReferenceSample, carriage: float, motor: float,
                 output: ControlOutput, resets: int, switches: int, publish: bool = True) -> None:
        """The bookkeeping of one controlled sample, whichever loop ran its law: the goal's
        phase, state (if ``publish``), events, feedback, the result.  ``resets``, ``switches``:
        the law's events since the goal started."""
        time = k * self.sample_time
        if output.fault:   # the controller's state has been reset with it
            self.get_logger().error(f"fault: {output.fault}")
        self.samples_processed += 1
        if output.fault:
            resets = self.goal.resets if self.goal is not None else 0
        code = None
        if self.goal is not None and not output.fault:
            # first the goal's phase at this sample, so that the state published shows it
            code = self.goal.update(time, carriage, output.force, resets, switches)
        if publish:
            self._publish_state(time, reference, carriage, motor, output, resets)
        goal_id = self.goal.goal_id if self.goal is not None else 0
        if output.event is not None:
            self.event_publisher.publish(json_message(
                {"goal_id": goal_id, "kind": output.event.kind, "time_s": output.event.time,
                 "error_m": output.event.error, **output.event.values}))
        if output.fault:
            if self.goal is not None:
                self._finish(interface.FAULT, output.fault, end_time=time)
            return
        if self.goal is None:
            left = self._band_watch.update(time, carriage) if self._band_watch is not None else None
            if left is not None:
                self.event_publisher.publish(json_message(left))
            return
        if self.experiment is not None:
            if self.experiment.done(k - self._experiment_first, carriage):
                self._finish_experiment(time, carriage)
                return
            code = None  # an experiment ends by its own rule, not by the in-position test
        if time >= self._next_feedback or code is not None:
            self._next_feedback = time + self.feedback_period
            # the switched controller's own wait: in the servo loop its state is the loop's
            self._switch_wait = (self.controller.switch_wait(time) if self.servo is None and
                                 isinstance(self.controller, SwitchedController) else None)
            self.feedback_publisher.publish(json_message(
                {"goal_id": goal_id, "time_s": time, "error_m": self.goal.error(),
                 "phase": self.goal.phase, "resets": resets, **(self._switch_wait or {})}))
        if code == interface.SUCCEEDED:
            self._finish(code, f"in position: within {self.goal.band:g} m for {self.goal.dwell:g} s")
        elif code == interface.TIMEOUT:
            self._finish(code, f"not in position after {self.goal.timeout:g} s")

    # -- identification experiments (stage_control/identification/experiment.py) ------------
    def _declare_experiment(self) -> None:
        """The experiment and its settings, in ``values`` (see MOVE_SETTINGS and REQUEST_ONLY)."""
        limit = self.values["output_limit"]
        for name, value in experiments.default_settings(self.sample_time, limit).items():
            unit = experiments.SETTINGS.get(name, ("",))[0]
            description = ("identification experiment: " + ", ".join(experiments.EXPERIMENTS)
                           if name == "experiment" else f"experiment setting {name} ({unit})" if unit
                           else f"experiment setting {name}")
            self.values[name] = declare(self, name, value, description)

    def _experiment_refusal(self, candidate: dict, starts_move: bool) -> str:
        """Why the experiment settings of a request are refused (planned in full when it starts one)."""
        problems = experiments.settings_problems(candidate)
        if problems:
            return "refused: " + problems[0]
        if not starts_move or candidate["experiment"] == "none":
            return ""
        if self.servo is not None:
            return (f"refused: experiment={candidate['experiment']!r}: not available with the "
                    "servo loop (hardware_bridge loop: servo); allowed there: none")
        start = self._reference_now() if self.goal is not None else self.hold_position
        try:
            self._plan_experiment(candidate, start, 0.0)
        except ValueError as error:
            return f"refused: {error}"
        return ""

    def _plan_experiment(self, values: dict, start: float, time: float):
        """The planned experiment of ``values`` (``None`` for a plain move)."""
        if values["experiment"] == "none":
            return None
        return experiments.plan(values, start, values["setpoint"], self.sample_time,
                                values["output_limit"], start_time=time)

    def _experiment_output(self, k: int, output: ControlOutput) -> ControlOutput:
        """The command with the experiment's force: ``u + d_s`` (Fig. 2.4), or the open-loop force."""
        sample = k - self._experiment_first
        limit = self.config.output_limit
        if self.experiment.kind in experiments.OPEN_LOOP:
            injected, force = 0.0, self.experiment.open_loop_force(sample)
        else:
            injected = self.experiment.excitation(sample)
            force = output.force + injected
        message = self._excitation_message
        message.header.stamp.sec, message.header.stamp.nanosec = self._answer_stamp(k * self.sample_time)
        message.wrench.force.x = float(injected)
        self.excitation_publisher.publish(message)
        saturated = abs(force) >= limit
        return dataclasses.replace(output, force=max(-limit, min(limit, force)),
                                   saturated=saturated or output.saturated)

    def _finish_experiment(self, time: float, carriage: float) -> None:
        """End the experiment with a result; the stage then holds where it is."""
        kind = self.experiment.kind
        summary = {**(self.experiment.summary or {}), **self.experiment.outcome()}
        if kind in experiments.OPEN_LOOP:
            # the open-loop force left the controller's integral meaningless: start afresh
            self.controller.reset()
        self.hold_position = carriage
        details = ", ".join(f"{key}={value:.6g}" for key, value in summary.items())
        self._finish(interface.SUCCEEDED, f"experiment {kind} done ({details})")

    def _publish_command(self, time: float, force: float) -> None:
        self._answered = (round(time / self.sample_time), force) if self.mode == "lockstep" else None
        self.command_publisher.publish(self._command_writer.bytes(
            (force, 0.0, 0.0, 0.0, 0.0, 0.0), stamp=self._answer_stamp(time)))

    def _answer_stamp(self, time: float) -> tuple[int, int]:
        """(sec, nanosec) of the sample a command answers: k·Ts (``time``) in lockstep; in
        realtime the exact stamp of the carriage reading (the plant's tick time), so that the
        plant can tell a late answer."""
        return (interface.seconds_to_stamp_fields(time) if self.mode == "lockstep"
                else self._carriage_stamp)

    def _publish_state(self, time, reference, carriage, motor, output, resets,
                       phase: str | None = None) -> None:
        """``controller/state`` of a sample; ``phase`` that of the node now unless given."""
        if phase is None:
            phase = "faulted" if self.faulted else (self.goal.phase if self.goal is not None
                                                    else "idle")
        if self.goal is not None:   # the result says how many, so a recorder can count its losses
            self.goal.states_published += 1
        # entries in STATE_FIELDS order
        self.state_publisher.publish(self._state_writer.bytes((
            time, self.goal.goal_id if self.goal else 0, reference.position, reference.velocity,
            carriage, motor, carriage - self.hold_position, output.force, output.proportional,
            output.integral, output.derivative, interface.PHASES.index(phase),
            interface.MODES.index(output.mode), resets)))

    def _now_ns(self) -> int:
        """The node's clock (ns): the system clock read directly unless the node started on sim
        time.  The realtime loop may run in the hardware bridge's receive thread, which must not
        call into rclpy (its clock takes locks the events executor holds while it waits for the
        interpreter); rclpy's Clock.now also builds objects the loop has no time for."""
        if self._sim_time:
            return self.get_clock().now().nanoseconds
        return wall.time_ns()

    def _note_realtime_reading(self, message: cdr.JointStateData) -> None:
        """Loop statistics of a carriage reading: its arrival period, missed samples, lateness.

        A gap of n sample periods between the stamps of successive readings (the
        plant's tick times) counts n - 1 missed samples; a reading older than one
        sample period when it arrives is stale.
        """
        self.loop.tick(wall.monotonic())
        stamp_ns = message.stamp.sec * 1_000_000_000 + message.stamp.nanosec
        if self._last_reading_stamp_ns is not None:
            gap = (stamp_ns - self._last_reading_stamp_ns) * 1e-9
            self.missed_samples += max(0, round(gap / self.sample_time) - 1)
        self._last_reading_stamp_ns = stamp_ns
        if self._now_ns() - stamp_ns > self.sample_time * 1e9:
            self.stale_readings += 1

    def _check_stale(self) -> None:
        """Realtime: fault to 0 N when the carriage encoder is silent for more than stale_samples Ts."""
        if self.servo is not None:
            self._check_servo()
            return
        if self.last_carriage_wall is None or self.faulted:
            return
        age = wall.monotonic() - self.last_carriage_wall
        if age > self.stale_samples * self.sample_time:
            self.guarded.trip(silence_fault("carriage encoder", age, self.sample_time,
                                            self.stale_samples))
            self._publish_command(self.last_sample * self.sample_time, 0.0)
            self.get_logger().error(self.faulted + ": commanding 0 N")
            if self.goal is not None:
                self._finish(interface.FAULT, self.faulted)

    def _check_servo(self) -> None:
        """The servo loop watches its samples itself (silence, falling behind): a fault it
        reports, or its process gone, faults this node too (no record may come to tell)."""
        status = self.servo.status()
        if self.faulted or not status.get("fault") or (
                status.get("faults", 0) <= self._servo_faults and self.servo.alive):
            return
        self._servo_faults = status.get("faults", 0)
        self.guarded.trip(status["fault"])
        self.get_logger().error(f"servo loop: {self.faulted}")
        if self.goal is not None:
            self._finish(interface.FAULT, self.faulted)

    def _on_run_config(self, raw: bytes) -> None:
        """The plant's run_config: does it run with this controller's preset, mode, sample time?"""
        payload = json.loads(cdr.string_data(raw))
        plant = f"{self.get_namespace().rstrip('/')}/{interface.PLANT_NODE}"
        if not isinstance(payload, dict) or payload.get("node") != plant:
            return
        problem = setup_check.run_config_problem(payload, {
            "preset": self.preset_name, "mode": self.mode, "sample_time": self.sample_time})
        if problem and problem != self.setup_mismatch:
            self.get_logger().error(f"{problem}: moves are refused until they agree")
        self.setup_mismatch = problem

    def _publish_diagnostics(self) -> None:
        if self.setup_mismatch:
            level, message = DiagnosticStatus.ERROR, self.setup_mismatch
        elif self.faulted:
            level, message = DiagnosticStatus.ERROR, self.faulted
        elif self.goal is not None:
            level, message = DiagnosticStatus.OK, f"goal {self.goal.goal_id}: {self.goal.phase}"
        else:
            level, message = DiagnosticStatus.OK, "idle"
        waiting = self._switch_wait if self.goal is not None else None
        if waiting and not self.faulted:
            message += (f"; switched waits in PD for {waiting['switch_wait_s']:.3g} s, missing "
                        f"{waiting['switch_missing']}")
        values = [("strategy", self.config.strategy), ("goals", self.goal_count),
                  ("samples", self.samples_processed), ("last_sample", self.last_sample),
                  ("state_subscribers", self.state_publisher.get_subscription_count())]
        if self.mode == "realtime":
            values += self.loop.values(self.missed_samples, self.stale_readings,
                                       periods=self.loop.samples + self.missed_samples)
            values.append(("stale_samples", self.stale_samples))
            values += self.scheduling_values()
            if self.scheduling_problem and level == DiagnosticStatus.OK:
                level, message = DiagnosticStatus.WARN, self.scheduling_problem
        outside = self.stage_watch.refusal()
        if outside and not self.faulted:
            level, message = DiagnosticStatus.ERROR, outside
        values += [("fault", self.faulted), ("faults", self.guarded.fault_count),
                   ("moves_refused", outside)]
        values += list((waiting or {}).items())
        self.diagnostics_publisher.publish(
            diagnostic_array(self, level, message, values, "stage_control"))


def _refuse_trigger(request, response, reason: str):
    """Answer of a Trigger request whose callback failed."""
    response.success, response.message = False, f"refused: {reason}"
    return response


def _wall_clock():
    from rclpy.clock import Clock, ClockType
    return Clock(clock_type=ClockType.STEADY_TIME)


def main(args=None) -> None:
    """Console script ``controller_node``."""
    spin_node(ControllerNode, args)


if __name__ == "__main__":
    main()
