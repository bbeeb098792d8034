"""``stage-target-emulator``: a preset plant in real time, speaking the target side of the bridge.

A separate process without ROS: it sends one SAMPLE datagram per sample period
to the host (the ``hardware_bridge`` node) and applies the COMMAND datagrams it
gets back (``msg_docs/bridge_protocol.md``).  It prints one JSON object per line:
``started`` (address, session), a ``report`` every ``--report-period`` seconds
and ``stopped`` (with the sequences it dropped on purpose) when SIGINT or SIGTERM
ends it.  Bad arguments exit with status 2 naming the argument and its range.
"""
from __future__ import annotations

import argparse
import ipaddress
import json
import signal
import socket
import sys

from stage_control.bridge.amplifier import (
    DEFAULT_AMPLIFIER_GAIN, DEFAULT_SPINDLE_RATIO, DEFAULT_TORQUE_CONSTANT, DEFAULT_VOLTAGE_LIMIT,
    AmplifierGains)
from stage_control.bridge.target import DEFAULT_WATCHDOG_PERIODS, EmulatedTarget, run_realtime
from stage_control.cli.common import finite_float, integer_in
from stage_control.interface import json_safe
from stage_control.nodes.realtime_scheduling import MAX_PRIORITY, pin_to_cpu, use_fifo
from stage_sim.presets import PRESETS

DEFAULT_TARGET_PORT = 47811
DEFAULT_HOST_PORT = 47810
#: --lockstep: a sample waits this long (s) for its command before the next is taken anyway
DEFAULT_ANSWER_TIMEOUT_S = 0.5

_port = integer_in(0, 65535)
_positive_int = integer_in(1)
_priority = integer_in(0, MAX_PRIORITY)
_cpu = integer_in(-1, 4095, " (-1 = any core)")


def _address(text: str) -> str:
    try:
        return str(ipaddress.IPv4Address(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an IPv4 address") from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stage-target-emulator",
                                     description=__doc__.splitlines()[0].split(": ", 1)[1])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="nano_stage")
    parser.add_argument("--rate", type=finite_float(0.0, strict_low=True, unit="Hz"), default=None,
                        help="sample rate (Hz); default: the preset's. The plant keeps the preset's "
                             "integration step, so the rate must divide into it (nano_stage: "
                             "10000 Hz divided by a whole number)")
    net = parser.add_argument_group("network (UDP, IPv4)")
    net.add_argument("--bind", type=_address, default="127.0.0.1",
                     help="address the target listens on (default loopback)")
    net.add_argument("--port", type=_port, default=DEFAULT_TARGET_PORT,
                     help=f"port the target listens on and sends from (0 = any; default "
                          f"{DEFAULT_TARGET_PORT})")
    net.add_argument("--host", type=_address, default="127.0.0.1", help="address of the bridge")
    net.add_argument("--host-port", type=_port, default=DEFAULT_HOST_PORT,
                     help=f"port of the bridge (default {DEFAULT_HOST_PORT})")
    net.add_argument("--allow-non-loopback", action="store_true",
                     help="required to bind a non-loopback address")
    amp = parser.add_argument_group("amplifier and motor (Sec. 2.2.1): u = V g_m K_T / i")
    amp.add_argument("--spindle-ratio", type=finite_float(0.0, strict_low=True, unit="m/rad"),
                     default=DEFAULT_SPINDLE_RATIO, help="i in m/rad (default 0.5 mm per turn)")
    amp.add_argument("--amplifier-gain", type=finite_float(0.0, strict_low=True, unit="A/V"),
                     default=DEFAULT_AMPLIFIER_GAIN, help="g_m in A/V")
    amp.add_argument("--torque-constant", type=finite_float(0.0, strict_low=True, unit="N m/A"),
                     default=DEFAULT_TORQUE_CONSTANT, help="K_T in N m/A")
    amp.add_argument("--voltage-limit", type=finite_float(0.0, strict_low=True, unit="V"),
                     default=DEFAULT_VOLTAGE_LIMIT, help="command range +-V")
    run = parser.add_argument_group("run")
    run.add_argument("--watchdog-periods", type=_positive_int, default=DEFAULT_WATCHDOG_PERIODS,
                     help="a command is held for at most this many sample periods, then 0 N")
    run.add_argument("--loss-rate", type=finite_float(0.0, 0.99), default=0.0,
                     help="fraction of samples dropped on purpose (tests)")
    run.add_argument("--seed", type=int, default=0, help="seed of the injected loss")
    run.add_argument("--session", type=int, default=None,
                     help="session value of the samples (default random)")
    run.add_argument("--report-period", type=finite_float(0.01, 3600.0, unit="s"), default=1.0,
                     help="seconds between report lines")
    run.add_argument("--lockstep", action="store_true",
                     help="take the next sample only once the command answering the newest one has "
                          "come (or --answer-timeout has passed): every command acts from the next "
                          "sample, so a run equals the lockstep simulation whatever the host's "
                          "delays. Not a real target's timing: for tests of the whole chain")
    run.add_argument("--answer-timeout", type=finite_float(1e-3, 10.0, unit="s"),
                     default=DEFAULT_ANSWER_TIMEOUT_S,
                     help="with --lockstep: how long a sample waits for its command")
    run.add_argument("--realtime-priority", type=_priority, default=0,
                     help=f"SCHED_FIFO priority 1-{MAX_PRIORITY} of the emulator, as a real target "
                          "runs; 0 = normal scheduling (default). Refused: a warning, and it runs on")
    run.add_argument("--cpu", type=_cpu, default=-1,
                     help="the core the emulator runs on (default -1: any), e.g. one apart from the "
                          "host's nodes. Refused: a warning, and it runs on the cores it had")
    return parser


def _print(payload: dict) -> None:
    print(json.dumps(json_safe(payload), separators=(",", ":")), flush=True)


def main(argv=None) -> int:
    """Console script ``stage-target-emulator``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not ipaddress.IPv4Address(args.bind).is_loopback and not args.allow_non_loopback:
        parser.error(f"--bind {args.bind}: not a loopback address; add --allow-non-loopback "
                     "to listen on a network")
    if args.session is not None and not 0 <= args.session <= 2**32 - 1:
        parser.error(f"--session {args.session}: outside the allowed range [0, 4294967295]")
    gains = AmplifierGains(args.spindle_ratio, args.amplifier_gain, args.torque_constant,
                           args.voltage_limit)
    try:
        target = EmulatedTarget(args.preset, gains, args.watchdog_periods, args.loss_rate,
                                args.seed, args.session, rate=args.rate)
    except ValueError as error:
        parser.error(f"--rate: {error}")
    if args.cpu >= 0:
        problem = pin_to_cpu(args.cpu)
        if problem:
            print(f"warning: --cpu {args.cpu}: {problem}", file=sys.stderr)
    if args.realtime_priority:
        problem = use_fifo(args.realtime_priority)
        if problem:
            print(f"warning: --realtime-priority {args.realtime_priority}: {problem}", file=sys.stderr)
    stop = []
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.append(True))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        try:
            sock.bind((args.bind, args.port))
        except OSError as error:
            print(f"error: --bind {args.bind} --port {args.port}: {error}", file=sys.stderr)
            return 2
        sock.setblocking(False)
        bound = sock.getsockname()
        _print({"event": "started", "address": bound[0], "port": bound[1],
                "host": f"{args.host}:{args.host_port}", "session": target.session,
                "preset": args.preset, "sample_time_s": target.sample_time,
                "watchdog_periods": target.watchdog_periods, "loss_rate": target.loss_rate,
                "lockstep": args.lockstep})
        loop = run_realtime(target, sock, (args.host, args.host_port), lambda: bool(stop),
                            on_report=lambda report: _print({"event": "report", **report}),
                            report_period_s=args.report_period,
                            answer_timeout_s=args.answer_timeout if args.lockstep else None)
    _print({"event": "stopped", **target.report(), **loop,
            "dropped_sequences": target.dropped_sequences})
    return 0


if __name__ == "__main__":
    sys.exit(main())
