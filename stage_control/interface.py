"""The ROS contract of the stage in one place: topic and service names, message layouts, QoS.

Nodes, the recorder, the client and the bag analysis all import their names
and layouts from here, so they cannot drift apart; ``msg_docs/`` describes the
same contract for users.  Only standard message types are used.

Names are relative, so every node started in the namespace ``/stage`` (the
default of the bring-up) gets ``/stage/true_state`` and so on; ``/clock`` and
``/diagnostics`` are absolute as ROS expects them.
"""
from __future__ import annotations

import json
import math

# -- topics -------------------------------------------------------------------------------
TRUE_STATE = "true_state"                 # sensor_msgs/JointState, plant -> encoders, recorder
MOTOR_ENCODER = "motor_encoder/position"  # sensor_msgs/JointState, one joint "motor"
CARRIAGE_ENCODER = "carriage_encoder/position"  # sensor_msgs/JointState, one joint "carriage"
COMMAND = "command"                       # geometry_msgs/WrenchStamped, force.x in N
EXCITATION = "excitation"                 # geometry_msgs/WrenchStamped, force.x = injected d_s in N
CONTROLLER_STATE = "controller/state"     # std_msgs/Float64MultiArray, layout STATE_FIELDS
SERVO_RECORDS = "servo/records"           # std_msgs/Float64MultiArray, servo loop: every sample's record
CONTROLLER_EVENTS = "controller/events"   # std_msgs/String, one JSON object per reset/switch/left_band
FEEDBACK = "move/feedback"                # std_msgs/String, JSON, >= 10 Hz of stage time
RESULT = "move/result"                    # std_msgs/String, JSON, latched (action-status QoS)
GOAL = "move/goal"                        # std_msgs/String, JSON, latched: every accepted goal
CLOCK = "/clock"                          # rosgraph_msgs/Clock, plant in simulation
DIAGNOSTICS = "/diagnostics"              # diagnostic_msgs/DiagnosticArray
RUN_CONFIG = "run_config"                 # std_msgs/String, JSON, latched: parameters of every node
RECORDER_PROGRESS = "recorder/progress"   # rosgraph_msgs/Clock: stamp of the last true_state recorded

# -- services -----------------------------------------------------------------------------
CANCEL = "move/cancel"                    # std_srvs/Trigger on the controller
PLANT_RESET = "plant/reset"               # std_srvs/Trigger: back to the initial state
PLANT_PAUSE = "plant/pause"               # std_srvs/SetBool: data=True pauses, False resumes

# -- node names (in the namespace) ---------------------------------------------------------
PLANT_NODE = "plant"
MOTOR_ENCODER_NODE = "motor_encoder"
CARRIAGE_ENCODER_NODE = "carriage_encoder"
CONTROLLER_NODE = "controller"
RECORDER_NODE = "recorder"
BRIDGE_NODE = "hardware_bridge"

#: joint names of TRUE_STATE; effort = [applied force on the motor, total friction force of all contacts]
JOINTS = ("motor", "carriage")


def friction_parameter(joint: str, field: str) -> str:
    """The plant node's parameter of friction ``field`` on the contact at ``joint`` (one of
    ``JOINTS[-dof:]``; msg_docs/parameters.md), e.g. ``friction_motor.ripple_phase``."""
    return f"friction_{joint}.{field}"

#: entries of CONTROLLER_STATE, in order (units in msg_docs/topics.md)
STATE_FIELDS = (
    "time",                 # s, sample time
    "goal_id",              # current goal (0 = none yet)
    "reference",            # m
    "reference_velocity",   # m/s
    "measured_carriage",    # m, the carriage encoder reading used
    "measured_motor",       # m, the motor encoder reading of this sample (NaN if none arrived)
    "error",                # m, measured carriage - position held (the goal's setpoint)
    "force",                # N, command
    "proportional",         # N
    "integral",             # N
    "derivative",           # N
    "phase",                # PHASES code
    "mode",                 # MODES code
    "resets",               # resets in this goal
)
PHASES = ("idle", "moving", "settling", "settled", "faulted")
MODES = ("pd", "pid", "reset_pid", "damped_reset")
#: how the plant and the controller run: message-driven on stage time, or on the wall clock
LOOP_MODES = ("lockstep", "realtime")

#: result codes, as an action's terminal states
SUCCEEDED, TIMEOUT, PREEMPTED, CANCELED, FAULT = "SUCCEEDED", "TIMEOUT", "PREEMPTED", "CANCELED", "FAULT"
RESULT_CODES = (SUCCEEDED, TIMEOUT, PREEMPTED, CANCELED, FAULT)


#: columns of one SERVO_RECORDS record (stage_control.servo writes them): the law's output
#: (N; mode and event by number, closed_loop.MODES / EVENT_KINDS; saturated and fault 0 or 1;
#: the event's values), then the sample: its sequence, target time (s), readings (m), reference
#: (m, m/s) and the loop's turnaround (wall s from the SAMPLE's arrival to its COMMAND sent)
SERVO_RECORD_FIELDS = (
    "force", "proportional", "integral", "derivative", "mode", "event", "saturated", "fault",
    "event_value_0", "event_value_1", "event_value_2", "event_value_3", "sequence", "time",
    "measured_motor", "measured_carriage", "reference", "reference_velocity", "turnaround")


def state_index(name: str) -> int:
    """Position of ``name`` in a CONTROLLER_STATE message."""
    return STATE_FIELDS.index(name)


def json_safe(value):
    """``value`` with non-finite floats replaced by ``None`` (strict JSON has no inf/NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def encode_json(payload: dict) -> str:
    """Compact JSON for the String topics (non-finite floats become null)."""
    return json.dumps(json_safe(payload), separators=(",", ":"), allow_nan=False)


def stamp_to_seconds(stamp) -> float:
    """builtin_interfaces/Time -> s."""
    return stamp.sec + stamp.nanosec * 1e-9


def seconds_to_stamp_fields(seconds: float) -> tuple[int, int]:
    """s -> (sec, nanosec) with the nanoseconds rounded, for exact round trips of k * Ts."""
    total = round(seconds * 1e9)
    return total // 1_000_000_000, total % 1_000_000_000


def stream_qos():
    """QoS of the per-sample topics: reliable, keep last 100, volatile."""
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(depth=100, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)


def records_qos():
    """QoS of SERVO_RECORDS: as :func:`stream_qos`, but 1000 deep (40 s at 10 kHz: a message
    holds up to 400 samples, or 0.04 s of them), so that a recorder held up for seconds still
    gets every record."""
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(depth=1000, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)


def latched_qos():
    """QoS of RESULT, GOAL and RUN_CONFIG: the one ROS actions use for their status."""
    from rclpy.qos import qos_profile_action_status_default
    return qos_profile_action_status_default
