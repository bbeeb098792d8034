"""Realtime loop at 1 kHz: missed and stale commands and the tick period, as the plant reports them.

Starts the realtime nano stage (``config/nano_stage_realtime.yaml``) the way
``stage-bringup`` does (composed by default, ``--no-compose`` for one process
per node, no recorder) on a private ``ROS_DOMAIN_ID``, waits until the loop runs,
commands a 1 um move (reset PID, held afterwards) and lets it run for
``--duration`` s of wall time.  The numbers are the plant's own loop statistics
from its last ``/diagnostics`` status (counted from the first command on):
missed = ticks without a new command, stale = commands that arrived after the
plant had moved on, period = wall time between ticks (its ``skipped_periods``,
ticks that never happened because one came late, are printed on stderr).  ``--hog`` runs a busy
loop pinned to the last core meanwhile (the degraded case); ``--realtime-priority 0`` runs the
loop with normal scheduling instead of the config's SCHED_FIFO 40, ``--cpu-wakeup-latency-us -1``
without the config's PM QoS request.

Last line: ``missed_fraction=<float> stale_fraction=<float> period_p99_ms=<float>``.
"""
from __future__ import annotations

import argparse
import os
import random
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from stage_control import interface  # noqa: E402

from processes import ros_env, stop_all  # noqa: E402

NS = "/stage"


def _hog() -> subprocess.Popen:
    """A busy loop on the last core."""
    code = ("import os; os.sched_setaffinity(0, {os.cpu_count() - 1})\n"
            "while True: pass")
    return subprocess.Popen([sys.executable, "-c", code], start_new_session=True)


def run(duration: float, composed: bool, hog: bool,
        realtime_priority: int | None = None,
        cpu_wakeup_latency_us: int | None = None) -> dict[str, dict[str, str]]:
    """Last diagnostic values of plant and controller after ``duration`` s of realtime control."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from stage_control.nodes import bringup
    from stage_control.nodes.client import StageClient
    domain = random.Random(os.getpid() ^ time.time_ns()).randrange(100, 150)  # tests draw 150-229
    env = ros_env(domain)
    params = bringup.resolve_config("nano_stage_realtime")
    extra = []
    if realtime_priority is not None:
        extra += ["-p", f"realtime_priority:={realtime_priority}"]
    if cpu_wakeup_latency_us is not None:
        extra += ["-p", f"cpu_wakeup_latency_us:={cpu_wakeup_latency_us}"]
    if composed:
        commands = [bringup.container_command([n for n, _ in bringup.NODES], NS, params, extra,
                                              Path(os.devnull))]
    else:
        commands = [bringup.node_command(target, NS, params, extra if name in ("plant", "controller")
                                         else []) for name, target in bringup.NODES]
    processes = [subprocess.Popen(command, env=env, start_new_session=True) for command in commands]
    helpers = []
    os.environ.update(env)
    context = Context()
    rclpy.init(context=context, args=["--ros-args"])
    node = rclpy.create_node("realtime_bench", context=context)
    latest: dict[str, dict[str, str]] = {}

    def on_diagnostics(message):
        for status in message.status:
            latest[status.name] = {value.key: value.value for value in status.values}

    node.create_subscription(DiagnosticArray, interface.DIAGNOSTICS, on_diagnostics, 10)
    try:
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        client = StageClient(node, executor=executor)
        if not client.wait_for_server(60.0):
            raise RuntimeError("controller not reachable")
        plant, controller = f"{NS}/{interface.PLANT_NODE}", f"{NS}/{interface.CONTROLLER_NODE}"
        if not client.spin_until(lambda: int(latest.get(plant, {}).get("loop_samples", 0)) > 100, 60.0):
            raise RuntimeError("the realtime loop does not run")
        answer = client.request_move(1.0e-6, strategy="reset_pid", alpha=1.0, goal_timeout=duration + 60)
        if not answer.accepted:
            raise RuntimeError(answer.reason)
        if hog:
            helpers.append(_hog())
        started = time.monotonic()
        client.spin_until(lambda: time.monotonic() - started >= duration, duration + 5.0)
        seen = len(latest)  # one more report of each, covering the whole run
        latest.clear()
        client.spin_until(lambda: plant in latest and controller in latest, 5.0)
        if controller not in latest and seen:
            raise RuntimeError("no controller diagnostics after the run")
        return {"plant": latest[plant], "controller": latest[controller]}
    finally:
        stop_all(helpers)
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        stop_all(processes)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0, help="wall seconds of control")
    parser.add_argument("--compose", action=argparse.BooleanOptionalAction, default=True,
                        help="one stage_container process (default) or one process per node")
    parser.add_argument("--hog", action="store_true", help="busy loop on the last core meanwhile")
    parser.add_argument("--realtime-priority", type=int, metavar="N",
                        help="SCHED_FIFO priority of the loop, 0 = normal scheduling (default: the "
                             "config's, 40)")
    parser.add_argument("--cpu-wakeup-latency-us", type=int, metavar="US",
                        help="PM QoS wake-up latency held by the loop, -1 = none (default: the "
                             "config's, 0)")
    args = parser.parse_args(argv)
    report = run(args.duration, args.compose, args.hog, args.realtime_priority,
                 args.cpu_wakeup_latency_us)
    for name, values in report.items():
        print(f"{name}: " + " ".join(f"{k}={v}" for k, v in values.items()), file=sys.stderr)
    plant = report["plant"]
    print(f"missed_fraction={float(plant['missed_fraction']):.6f} "
          f"stale_fraction={float(plant['stale_fraction']):.6f} "
          f"period_p99_ms={float(plant['run_period_p99_ms']):.3f}")


if __name__ == "__main__":
    main()
