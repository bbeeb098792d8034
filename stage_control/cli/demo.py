"""``stage-demo``: the simulated nano stage settling under PID and reset PID, recorded and analysed.

For each controller (PID, then reset PID for every ``--alphas`` value) it brings
the simulated ``nano_stage`` up from rest (plant, encoders, controller and
recorder as separate processes, lockstep), commands the same 1 um move through
the setpoint service, waits for the result and shuts the stage down, which
closes that run's bag.  Then it analyses the bags alone, prints the comparison
table (Sec. 3.5.2) next to the in-process simulation of the same setup, and
writes the plots.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from stage_control import interface
from stage_control.cli.common import finite_float

TARGET_M = 1.0e-6


def _alphas(text: str) -> list[float]:
    try:
        values = [float(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated numbers") from None
    bad = [v for v in values if not 0.0 <= v <= 1.0]
    if not values or bad:
        raise argparse.ArgumentTypeError(f"{text!r}: every alpha must lie in [0, 1]")
    return values


def _environment() -> dict:
    """Localhost-only discovery on the user's domain, or a random private one."""
    env = dict(os.environ)
    env.setdefault("ROS_DOMAIN_ID", str(random.randint(100, 199)))
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.pop("ROS_LOCALHOST_ONLY", None)
    return env


def run_one(strategy: str, alpha: float | None, bags: Path, timeout: float, env: dict) -> dict | None:
    """Bring the stage up, make the move, shut down; returns the result message."""
    import rclpy
    from rclpy.context import Context
    from stage_control.client import StageClient
    bringup = subprocess.Popen(
        [str(Path(sys.executable).parent / "stage-bringup"), "nano_stage", "--record-dir", str(bags)],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    context = Context()
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    rclpy.init(context=context, args=["--ros-args"])
    node = rclpy.create_node("stage_demo", context=context)
    try:
        client = StageClient(node)
        state_topic = f"/stage/{interface.CONTROLLER_STATE}"
        ready = client.wait_for_server(60.0) and client.spin_until(
            lambda: node.count_subscribers(state_topic) >= 1, 30.0)
        if not ready or bringup.poll() is not None:
            print(f"  bring-up failed: {bringup.stderr.read() if bringup.poll() is not None else 'timeout'}")
            return None
        settings = {"strategy": strategy, "goal_timeout": timeout}
        if alpha is not None:
            settings["alpha"] = alpha
        answer = client.request_move(TARGET_M, **settings)
        if not answer.accepted:
            print(f"  refused: {answer.reason}")
            return None
        started = time.monotonic()
        result = client.wait_result(answer.goal_id, timeout * 20.0 + 60.0)
        if result is not None:
            result["wall_s"] = time.monotonic() - started
        return result
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        bringup.send_signal(signal.SIGINT)
        try:
            bringup.wait(30.0)
        except subprocess.TimeoutExpired:
            os.killpg(bringup.pid, signal.SIGKILL)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="stage-demo", description=__doc__.splitlines()[0])
    parser.add_argument("--output", default="demo_output", help="folder for bags/ and plots/")
    parser.add_argument("--alphas", type=_alphas, default=[0.0, 0.3, 0.8, 1.0],
                        help="reset scaling factors to run (default 0,0.3,0.8,1)")
    parser.add_argument("--timeout", type=finite_float(0.0, 3600.0, strict_low=True, unit="s"),
                        default=30.0, help="goal timeout in stage seconds (default 30)")
    args = parser.parse_args(argv)
    output = Path(args.output).resolve()
    bags = output / "bags"
    if bags.is_dir():
        shutil.rmtree(bags)  # the demo's own folder: each run of the demo starts afresh
    bags.mkdir(parents=True)
    env = _environment()
    runs = [("pid", None)] + [("reset_pid", alpha) for alpha in args.alphas]
    print(f"stage-demo: nano_stage, {TARGET_M * 1e6:g} um move, band 10 nm, "
          f"timeout {args.timeout:g} s; ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}", flush=True)
    results = []
    for strategy, alpha in runs:
        label = strategy + ("" if alpha is None else f" alpha={alpha:g}")
        print(f"- {label}: ", end="", flush=True)
        result = run_one(strategy, alpha, bags, args.timeout, env)
        if result is None:
            print("no result")
            return 1
        settle = result.get("settling_time_s")
        print(f"{result['code']} (settling {'-' if settle is None else f'{settle:.3f} s'}, "
              f"{result.get('resets', 0)} resets; {result['wall_s']:.1f} s wall)", flush=True)
        results.append((strategy, alpha, result))
    return report(results, bags, output / "plots", args.timeout)


def report(results, bags: Path, plots: Path, timeout: float) -> int:
    """Analyse the bags, compare with the in-process simulation, write the plots."""
    from stage_control import analysis
    from stage_control.plotting import require_matplotlib
    from stage_control.simulation import build_scenario, simulate
    runs = analysis.load_runs(sorted(analysis.bag_folders([bags])),
                              true_state=not require_matplotlib())
    if len(runs) != len(results):
        print(f"stage-demo: {len(runs)} recorded runs for {len(results)} moves", file=sys.stderr)
        return 1
    print("\nfrom the bags (stage-analyze) and from the in-process simulation of the same setup:")
    header = (f"{'controller':<20} {'code':<10} {'t_s bag [s]':>11} {'t_s sim [s]':>11} "
              f"{'resets':>6} {'e_final [nm]':>12} {'overshoot [nm]':>14}")
    print(header)
    print("-" * len(header))
    for (strategy, alpha, result), run in zip(results, runs):
        metrics = run.metrics()
        scenario = build_scenario("nano_stage", strategy, alpha=alpha)
        trace = simulate(dataclasses.replace(scenario, duration=result["end_time_s"]))
        simulated = trace.metrics().settling_time_s
        label = strategy + ("" if alpha is None else f" alpha={alpha:g}")
        print(f"{label:<20} {result['code']:<10} {_seconds(metrics.settling_time_s):>11} "
              f"{_seconds(simulated):>11} {metrics.resets:6d} {metrics.final_error_m * 1e9:12.1f} "
              f"{metrics.overshoot_m * 1e9:14.1f}")
    print(f"\n('-' = not in the 10 nm band for 0.5 s within {timeout:g} s)")
    problem = require_matplotlib()
    if problem:
        print(f"plots skipped: {problem}")
    else:
        written = analysis.write_plots(runs, plots)
        print(f"plots: {len(written)} PNG files in {plots}/")
    print(f"bags:  {bags}/ (analyse again with: stage-analyze {bags} --plot {plots})")
    return 0


def _seconds(value) -> str:
    return "-" if value is None else f"{value:.3f}"


if __name__ == "__main__":
    sys.exit(main())
