"""Soak: N random moves through a brought-up, recording stage; every bag must read back.

Starts ``stage-bringup`` (nano stage, lockstep, recorder on) as a user would, on
its own ``ROS_DOMAIN_ID`` with localhost discovery, then commands ``--moves``
random moves one after the other through ``StageClient`` (random step of
0.5-3 um up or down inside the travel, reset PID with a random alpha in
[0.8, 1], ``goal_timeout`` 10 s of stage time) and waits for each result.  At
the end the stage is stopped (SIGINT) and every bag is opened with the rosbags
reader; a bag is readable when it opens, holds its goal message and at least
one ``true_state``.  The resident memory (VmRSS) of every process of the
bring-up is sampled after each move, by node (``--no-compose``: one process per
node; composed, the loop's nodes share ``stage_container``): the report gives each
one's RSS after the first and the last move and its growth over the second half
of the moves, after the warm-up.  ``rss_growth_mb`` is the recorder's growth from
the first to the last move.

With ``--mix`` the moves are long ones of every strategy that integrates, as a
user mixes them: a random step of 1-10 mm up or down inside the travel, on the
fourth-order reference of the preset's motion limits (1 mm/s), with PID, reset
PID, damped reset or switched in random order, each with the preset's gains and
``goal_timeout`` 120 s of stage time (the preset's run length).

Last line: ``moves= succeeded= bags_readable= rss_growth_mb=`` (plus the RSS
after the first move and the wall time, for the record); before it one line per
process: ``rss <node>: first= last= last_half_growth= MB``.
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
from stage_sim.presets import PRESETS  # noqa: E402
from processes import stop_all  # noqa: E402


#: targets keep this far from either end of the travel (m)
END_MARGIN_M = 5.0e-6
#: --mix: the strategies drawn from, the range of the step (m) and the goal timeout (s of stage time)
MIX_STRATEGIES = ("pid", "reset_pid", "damped_reset", "switched")
MIX_STEP_M = (1.0e-3, 1.0e-2)
MIX_TIMEOUT_S = 120.0


def mix_moves(seed: int, count: int, start: float, travel: tuple[float, float]) -> list[tuple[str, float]]:
    """The ``(strategy, target m)`` of the ``--mix`` soak's moves, in order, from ``start``."""
    rng = random.Random(seed)
    low, high = travel
    moves, position = [], start
    for _ in range(count):
        strategy = rng.choice(MIX_STRATEGIES)
        step = rng.choice((-1, 1)) * rng.uniform(*MIX_STEP_M)
        if not low + END_MARGIN_M <= position + step <= high - END_MARGIN_M:
            step = -step   # turn back from the end of the travel
        position += step
        moves.append((strategy, position))
    return moves


def _preset_gains(strategy: str) -> dict:
    """The controller fields of ``strategy`` on nano_stage, as the in-process runs take them."""
    from stage_control.simulation import build_scenario
    return build_scenario("nano_stage", strategy).controller.as_dict()


def _rss_mb(pid: int) -> float:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:   # the process has just ended
        return float("nan")
    for line in status.splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


#: what names a bring-up's child process: a piece of its command line -> the node(s) in it
PROCESS_NAMES = (("stage_control.nodes.container", "stage_container"),
                 ("recorder_node", "recorder"), ("controller_node", "controller"),
                 ("plant_node", "plant"), ("motor_main", "motor_encoder"),
                 ("carriage_main", "carriage_encoder"))


def _node_pids(bringup_pid: int) -> dict[str, int]:
    """The bring-up's child processes by the node (or container) each runs."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            parent = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            command = (entry / "cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        if parent == bringup_pid:
            name = next((node for piece, node in PROCESS_NAMES if piece in command), None)
            if name is not None:
                found[name] = int(entry.name)
    return found


def _recorder_pid(bringup_pid: int) -> int | None:
    """The process the recorder runs in: its own, or the stage container it is composed into."""
    pids = _node_pids(bringup_pid)
    return pids.get("recorder", pids.get("stage_container"))


def _bag_readable(bag: Path) -> bool:
    from rosbags.highlevel import AnyReader
    try:
        with AnyReader([bag]) as reader:
            topics = {connection.topic for connection, *_ in reader.messages()}
    except Exception:  # noqa: BLE001 - any failure to read is "not readable"
        return False
    return f"/stage/{interface.GOAL}" in topics and f"/stage/{interface.TRUE_STATE}" in topics


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--moves", type=int, default=100)
    parser.add_argument("--record-dir", default="soak_bags", help="folder for the bags")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--domain", type=int, default=None, help="ROS_DOMAIN_ID (default: random)")
    parser.add_argument("--mix", action="store_true",
                        help="1-10 mm moves of pid, reset_pid, damped_reset and switched (see above)")
    parser.add_argument("--no-compose", action="store_true", help="one process per node")
    args = parser.parse_args(argv)
    if args.moves < 1:
        parser.error(f"--moves {args.moves}: must be >= 1")
    rng = random.Random(args.seed)
    domain = args.domain if args.domain is not None else random.Random(os.getpid()).randrange(100, 230)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1")
    env.pop("ROS_LOCALHOST_ONLY", None)
    os.environ.update(env)
    bringup = subprocess.Popen([str(Path(sys.executable).parent / "stage-bringup"), "nano_stage",
                                "--record-dir", args.record_dir]
                               + (["--no-compose"] if args.no_compose else []),
                               env=env, start_new_session=True)
    import rclpy
    from stage_control.nodes.client import StageClient
    rclpy.init(args=["--ros-args"])
    node = rclpy.create_node("soak_client")
    client = StageClient(node)
    started = time.monotonic()
    succeeded, rss, per_node = 0, [], []
    low, high = PRESETS["nano_stage"].travel
    position = PRESETS["nano_stage"].start
    mixed = mix_moves(args.seed, args.moves, position, (low, high)) if args.mix else []
    try:
        if not client.wait_for_server(60.0):
            print("error: the stage did not come up within 60 s", file=sys.stderr)
            return 1
        for move in range(args.moves):
            # away from the end-stops (the nano stage starts on its lower one): a move that
            # overshoots into a stop is a different experiment
            if args.mix:
                strategy, target = mixed[move]
                answer = client.request_move(target, **_preset_gains(strategy),
                                             reference="fourth_order", goal_timeout=MIX_TIMEOUT_S)
            else:
                strategy = "reset_pid"
                step = rng.choice((-1, 1)) * rng.uniform(0.5e-6, 3e-6)
                target = min(max(position + step, low + END_MARGIN_M), high - END_MARGIN_M)
                answer = client.request_move(target, strategy=strategy,
                                             alpha=rng.uniform(0.8, 1.0), goal_timeout=10.0)
            result = (client.wait_result(answer.goal_id, 600.0 if args.mix else 120.0, tag=answer.tag)
                      if answer.accepted else None)
            code = result["code"] if result else (
                "NO RESULT" if answer.accepted else f"REFUSED ({answer.reason})")
            succeeded += code == interface.SUCCEEDED
            position = target
            recorder = _recorder_pid(bringup.pid)
            rss.append(_rss_mb(recorder) if recorder else float("nan"))
            per_node.append({name: _rss_mb(pid) for name, pid in _node_pids(bringup.pid).items()})
            print(f"move {move + 1}: {strategy} target {target:.9f} m -> {code}; "
                  f"recorder RSS {rss[-1]:.1f} MB", flush=True)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        stop_all([bringup], timeout=30.0)
    bags = sorted(p for p in Path(args.record_dir).iterdir() if not p.name.startswith("."))
    readable = sum(_bag_readable(bag) for bag in bags)
    print(f"bags: {len(bags)} in {args.record_dir}/, wall time {time.monotonic() - started:.1f} s")
    half = per_node[len(per_node) // 2] if per_node else {}
    for name in sorted(per_node[-1] if per_node else {}):
        first, last = per_node[0].get(name, float("nan")), per_node[-1][name]
        print(f"rss {name}: first={first:.1f} last={last:.1f} "
              f"last_half_growth={last - half.get(name, float('nan')):.1f} MB")
    print(f"moves={args.moves} succeeded={succeeded} bags_readable={readable} "
          f"rss_growth_mb={rss[-1] - rss[0]:.1f} rss_first_mb={rss[0]:.1f} bags={len(bags)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
