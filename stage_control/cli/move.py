"""``stage-move TARGET``: command a move through the setpoint service and report it.

Prints the immediate answer (accepted with its goal id, or refused with the
reason).  With ``--wait`` it then prints feedback and the result; the exit
status is 0 only when the move SUCCEEDED, by a result the client believes (see
:mod:`stage_control.nodes.client`: a result that looks forged is ignored and reported
on stderr).  Without ``--wait`` it is 0 when the
move was accepted.  A refused move exits with 1, a bad argument with 2.

Two waits, each with its own time-out: ``--answer-timeout`` for the controller's
answer (accepted or refused) once the request is sent, and ``--timeout`` from the
start to the result.  Finding the controller's service (discovery) counts against
``--timeout`` with ``--wait``, against ``--answer-timeout`` without.  An accepted goal
is announced (and gets its id) with its first sample, which a paused or starved
plant can hold back for as long as it stands still; with ``--wait`` the
announcement is waited for within ``--timeout``, so a goal that starts late but
ends SUCCEEDED is reported as such.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import rclpy

from stage_control import interface
from stage_control.cli.common import finite_float
from stage_control.controllers import STRATEGIES
from stage_control.nodes.client import StageClient


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="stage-move", description=__doc__.splitlines()[0])
    parser.add_argument("target", type=finite_float(unit="m"), help="setpoint of the carriage (m)")
    parser.add_argument("--strategy", choices=STRATEGIES)
    parser.add_argument("--alpha", type=finite_float(0.0, 1.0))
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="any other controller parameter for this move (repeatable)")
    parser.add_argument("--wait", action="store_true", help="wait for the result")
    parser.add_argument("--timeout", type=finite_float(0.0, strict_low=True, unit="s"), default=300.0,
                        help="with --wait: wall seconds from the start to the result (finding the "
                        "controller included)")
    parser.add_argument("--answer-timeout", type=finite_float(0.0, strict_low=True, unit="s"),
                        default=10.0, help="wall seconds to wait for the controller's answer once the "
                        "request is sent (and without --wait for finding the controller and for "
                        "the announcement)")
    parser.add_argument("--namespace", default="/stage")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    args = parser.parse_args(argv)
    settings = {}
    if args.strategy:
        settings["strategy"] = args.strategy
    if args.alpha is not None:
        settings["alpha"] = args.alpha
    for item in args.set:
        name, _, text = item.partition("=")
        if not name or not text:
            parser.error(f"--set {item!r}: expected NAME=VALUE")
        try:
            settings[name] = int(text) if text.lstrip("-").isdigit() and name == "velocity_window" \
                else float(text)
        except ValueError:
            settings[name] = text
    rclpy.init(args=["--ros-args"])
    node = rclpy.create_node("stage_move")
    try:
        client = StageClient(node, args.namespace)
        started = time.monotonic()
        answer = client.request_move(
            args.target, timeout=args.answer_timeout,
            announcement_timeout=args.timeout if args.wait else args.answer_timeout,
            reach_timeout=args.timeout if args.wait else args.answer_timeout, **settings)
        print(answer.reason, flush=True)
        if not answer.accepted:
            return 1
        if not args.wait:
            return 0

        def show(feedback):
            if feedback["goal_id"] == client.goal_of(answer.tag):
                print(f"  t={feedback['time_s']:9.3f} s  error={_nm(feedback['error_m'])} nm  "
                      f"{feedback['phase']:<9} resets={feedback['resets']}", flush=True)

        remaining = max(0.0, args.timeout - (time.monotonic() - started))
        result = client.wait_result(answer.goal_id, remaining, None if args.json else show,
                                    tag=answer.tag)
        for topic, reason, _ in client.rejected:
            print(f"warning: ignored a {topic} message: {reason}", file=sys.stderr)
        goal_id = client.goal_of(answer.tag)
        if goal_id in client.conflicts:
            print(f"goal {goal_id}: two different results arrived; someone else publishes "
                  "move/result, trust neither", file=sys.stderr)
            return 1
        if result is None:
            print(f"no result within {args.timeout:g} s", file=sys.stderr)
            return 1
        if args.json:
            print(json.dumps(result))
        else:
            settle = result.get("settling_time_s")
            print(f"goal {result['goal_id']}: {result['code']} - {result['message']}; "
                  f"settling time {settle if not isinstance(settle, (int, float)) else round(settle, 4)} s, "
                  f"final error {_nm(result.get('final_error_m'))} nm, "
                  f"resets {result.get('resets')}")
        return 0 if result["code"] == interface.SUCCEEDED else 1
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def _nm(metres) -> str:
    """A length in m as nm for the summary lines (``nan`` when unknown)."""
    value = metres * 1e9 if isinstance(metres, (int, float)) else float("nan")
    return f"{value:10.1f}"


if __name__ == "__main__":
    sys.exit(main())
