"""The controller's bookkeeping of the servo loop's records: per record, one by one and as blocks.

A :class:`~stage_control.nodes.controller_node.ControllerNode` in servo mode
(10 kHz, ``--decimation`` 10 as shipped, no target: the loop is a stand-in that takes
what the node sends it) is fed records by hand, as the bridge's drain hands them over:

* ``move``: a goal that runs on, outside its band after a step reference (its
  samples, the feedback every ``feedback_period``, the decimated states);
* ``idle``: no goal, the band watch of the last one inside its band.

For each case and block size (10 and 100 records) the two paths of
``_on_servo_records`` (``one_by_one=True``: every record through the per-record
code, as before the block path; the default: the block path) take turns on the
same node for ``--rounds`` rounds, so that both see the same load.  Printed per
case: the CPU time (of the executor's thread) and the wall time per record of each
path, their CPU ratio and the load average (``os.getloadavg``); the last line the
ratios with the load averages before and after.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from stage_control.servo import (
    R_CARRIAGE, R_INTEGRAL, R_MOTOR, R_REFERENCE, R_SEQUENCE, R_TIME, RECORD_FIELDS)

TS = 1.0e-4
SETPOINT = 1.0e-6
BAND = 1.0e-8


class Loop:
    """What the node sends the servo loop; it reports no fault."""

    def set_law(self, law):
        pass

    def set_program(self, program):
        pass

    def trip(self, reason):
        pass

    def clear(self, law):
        pass

    def status(self):
        return {"faults": 0, "fault": ""}


def records(first: int, count: int, carriage: float, reference: float) -> np.ndarray:
    """``count`` quiet records from sample ``first``: no event, no fault, not saturated."""
    rows = np.zeros((count, len(RECORD_FIELDS)))
    k = np.arange(first, first + count)
    rows[:, R_SEQUENCE] = k
    rows[:, R_TIME] = k * TS
    rows[:, R_CARRIAGE] = rows[:, R_MOTOR] = carriage + 1.0e-10 * np.sin(k)
    rows[:, R_REFERENCE] = reference
    rows[:, R_INTEGRAL] = 1.0e-3 * np.cos(k)
    return rows


class Feed:
    """Records for one node, sample after sample."""

    def __init__(self, node, first: int) -> None:
        self.node, self.next = node, first

    def run(self, count: int, carriage: float, reference: float,
            one_by_one: bool = False) -> tuple[float, float]:
        """Wall s and CPU s (this thread's) the node takes for ``count`` records."""
        rows = records(self.next, count, carriage, reference)
        self.next += count
        wall, cpu = time.perf_counter(), time.thread_time()
        self.node._on_servo_records(rows, one_by_one)
        return time.perf_counter() - wall, time.thread_time() - cpu


def measure(feed: Feed, size: int, blocks: int, rounds: int, carriage: float,
            reference: float) -> dict:
    """Wall s and CPU s per record of each path, one pair per round."""
    per_record = {"one_by_one": [], "block": []}
    for _ in range(rounds):
        for name in per_record:
            spent = np.sum([feed.run(size, carriage, reference, one_by_one=name == "one_by_one")
                            for _ in range(blocks)], axis=0)
            per_record[name].append(spent / (size * blocks))
    return {name: np.median(values, axis=0) for name, values in per_record.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=15, help="turns of each path per case")
    parser.add_argument("--records", type=int, default=2000,
                        help="records per turn (in blocks of the case's size)")
    parser.add_argument("--decimation", type=int, default=10,
                        help="command and controller/state every this many samples")
    args = parser.parse_args()
    import rclpy
    from rclpy.parameter import Parameter
    from stage_control import interface
    from stage_control.nodes import in_process
    from stage_control.nodes.controller_node import ControllerNode
    rclpy.init(args=["bench", "--ros-args", "-p", "mode:=realtime", "-p", f"sample_time:={TS}",
                     "-p", "use_sim_time:=false", "-p", "strategy:=reset_pid"])
    port = in_process.ServoPort(lambda law, program: Loop(), args.decimation)
    in_process.offer_servo(port)
    node = ControllerNode()
    before = os.getloadavg()
    try:
        feed = Feed(node, round(3.0 / TS))
        feed.run(100, 0.0, 0.0)
        results = {}
        for case in ("move", "idle"):
            if case == "move":
                answer = node.set_parameters_atomically([
                    Parameter("setpoint", value=SETPOINT), Parameter("reference", value="step"),
                    Parameter("band", value=BAND), Parameter("goal_timeout", value=3600.0)])
                assert answer.successful, answer.reason
                feed.run(node._servo_first - feed.next + 1, 0.0, SETPOINT)   # the goal starts
                assert node.goal is not None
                carriage = SETPOINT + 10 * BAND     # outside the band: the goal runs on
            else:
                node._finish(interface.SUCCEEDED, "benchmark: the band watch from here")
                carriage = SETPOINT
            for size in (10, 100):
                per_record = measure(feed, size, max(1, args.records // size), args.rounds,
                                     carriage, SETPOINT)
                results[(case, size)] = per_record
                (old_wall, old_cpu), (new_wall, new_cpu) = per_record["one_by_one"], per_record["block"]
                print(f"{case}, blocks of {size}: one by one {old_cpu * 1e6:.1f} us CPU/record "
                      f"({old_wall * 1e6:.1f} wall), block {new_cpu * 1e6:.1f} us CPU/record "
                      f"({new_wall * 1e6:.1f} wall), CPU ratio {old_cpu / new_cpu:.1f} "
                      f"(load {os.getloadavg()[0]:.2f})", flush=True)
        assert node.goal is None and node.faulted == ""
    finally:
        in_process.withdraw_servo(port)
        node.destroy_node()
        rclpy.shutdown()
    after = os.getloadavg()
    print(" ".join(f"{case}_{size}_cpu_ratio={r['one_by_one'][1] / r['block'][1]:.1f}"
                   for (case, size), r in results.items())
          + f" loadavg={before[0]:.2f}/{after[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
