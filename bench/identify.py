"""Time to identify from a 40 s bag at the stage's sample rate (1 kHz, nano_stage) with both methods.

The bag is synthesised from an in-process experiment: the nano_stage plant with
friction (Moreau stepper and encoder of the preset) under PD at 0.1 mm/s with a
multisine of 1 s period added to the controller output, recorded as the
controller would publish it (``move/goal``, ``controller/state``, ``excitation``)
and written with rosbags as one MCAP bag.  Timed: ``stage-identify frf BAG
--json`` in process, which reads the bag and runs the local polynomial method
and the three-point method on the same record, then fits the 2-mass model.
Last line: ``identify_s=<float> samples=<int>``.
"""
from __future__ import annotations

import contextlib
import io
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT)]

DURATION_S = 40.0


def synthesise(bag: Path, duration: float) -> int:
    """Run the experiment in process and write its bag; returns the number of samples."""
    import numpy as np
    from geometry_msgs.msg import WrenchStamped
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    from std_msgs.msg import Float64MultiArray, String

    from stage_control import interface
    from stage_control.identification import excitation
    from stage_sim.encoder import Encoder
    from stage_sim.integrator import MoreauStepper
    from stage_sim.presets import get_preset

    preset = get_preset("nano_stage")
    ts = preset.sample_time
    samples = int(round(duration / ts))
    design = excitation.multisine(ts, 1000, (1.0, 450.0), 2.0, seed=3)
    injected = design.signal(samples // 1000)
    stepper = MoreauStepper(preset.plant, ts / preset.substeps)
    encoder = Encoder(preset.load_encoder)
    kp, kd, velocity, previous = 1.0e7, 2.0e3, 1.0e-4, 0.0
    fields = interface.STATE_FIELDS
    rows = np.zeros((samples, len(fields)))
    for k in range(samples):
        carriage = encoder.measure(stepper.state.positions[1])
        error = velocity * k * ts - carriage
        force = kp * error + kd * (error - previous) / ts + injected[k]
        previous = error
        stepper.advance(force, preset.substeps)
        rows[k, [fields.index("time"), fields.index("goal_id"), fields.index("measured_carriage"),
                 fields.index("force")]] = (k * ts, 1.0, carriage, force)
    typestore = get_typestore(Stores.ROS2_JAZZY)
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        def connection(topic, msgtype):
            return writer.add_connection(f"/stage/{topic}", msgtype, typestore=typestore)
        goal = connection(interface.GOAL, "std_msgs/msg/String")
        state = connection(interface.CONTROLLER_STATE, "std_msgs/msg/Float64MultiArray")
        excited = connection(interface.EXCITATION, "geometry_msgs/msg/WrenchStamped")
        payload = {"goal_id": 1, "sample_time_s": ts, "start_time_s": 0.0, "strategy": "pd",
                   "setpoint_m": velocity * duration, "start_m": 0.0, "reference_end_s": duration}
        writer.write(goal, 0, serialize_message(String(data=json.dumps(payload))))
        message, wrench = Float64MultiArray(), WrenchStamped()
        wrench.header.frame_id = "motor"
        for k in range(samples):
            stamp = round(k * ts * 1e9)
            message.data = rows[k].tolist()
            writer.write(state, stamp, serialize_message(message))
            wrench.header.stamp.sec, wrench.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
            wrench.wrench.force.x = float(injected[k])
            writer.write(excited, stamp, serialize_message(wrench))
    return samples


def main() -> int:
    from stage_control.cli import identify

    with tempfile.TemporaryDirectory() as folder:
        bag = Path(folder) / "experiment"
        start = time.perf_counter()
        samples = synthesise(bag, DURATION_S)
        print(f"synthesised a {DURATION_S:g} s bag ({samples} samples) in {time.perf_counter() - start:.1f} s")
        out = io.StringIO()
        start = time.perf_counter()
        with contextlib.redirect_stdout(out):
            status = identify.main(["frf", str(bag), "--json"])
        identify_s = time.perf_counter() - start
        if status != 0:
            print(f"stage-identify failed with status {status}")
            return 1
        summary = json.loads(out.getvalue())
        print(f"methods {summary['methods']}: resonance {summary['resonance_hz']:.2f} Hz, "
              f"k {summary['k_fit']:.4g} N/m, d {summary['d_fit']:.4g} N s/m, "
              f"LPM/Welch variance near the resonance {summary.get('lpm_over_welch_variance', float('nan')):.3f}")
    print(f"identify_s={identify_s:.4f} samples={samples}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
