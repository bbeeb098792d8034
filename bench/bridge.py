"""Round trip of the hardware bridge at 1 kHz on loopback, against a bare UDP echo.

Both run in this one invocation, one after the other; this script is the target:

* **bridge**: ``hardware_bridge`` and ``controller_node`` (nano_stage, realtime mode), each
  in its own process on a private ``ROS_DOMAIN_ID``.  Every millisecond (absolute
  deadlines) the script sends a SAMPLE; the bridge publishes the readings, the controller
  computes its force, the bridge sends it back as a COMMAND echoing the sequence.  The round
  trip of a sample is the time from sending it to receiving the first COMMAND that echoes it.
* **echo**: a bare Python process that answers each SAMPLE at once with a COMMAND: the same
  packets over the same loopback, without ROS, the transport floor.

A sample without an answer within ``--timeout`` counts as lost.  Jitter is p99 - median.
Penultimate line: ``echo_rtt_median_us=<float> echo_rtt_p99_us=<float> ratio=<float>``
(ratio = bridge median / echo median).  Last line:
``rtt_median_us=<float> rtt_p99_us=<float> lost=<int>`` (the bridge).
"""
from __future__ import annotations

import argparse
import os
import random
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from stage_control.bridge import protocol  # noqa: E402
from stage_control.bridge.link import percentile  # noqa: E402
from processes import stop_all  # noqa: E402

PERIOD_S = 1.0e-3


def _echo(port: int) -> None:
    """The echo role (``bridge.py --echo PORT``): answer every SAMPLE with a COMMAND."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", port))
        signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
        while True:
            data, source = sock.recvfrom(2048)
            sample = protocol.decode(data)
            if isinstance(sample, protocol.Sample):
                sock.sendto(protocol.encode_command(protocol.Command(
                    sample.session, sample.sequence, protocol.MODE_VOLTAGE, 0.0)), source)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _run_target(peer_port: int, seconds: float, timeout: float, warmup_s: float):
    """Send SAMPLEs at 1 kHz to ``peer_port``; ``(round trips in us, samples sent, answered)``."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        sock.setblocking(False)
        session = random.getrandbits(32)
        sent_at: dict[int, float] = {}
        answered: dict[int, float] = {}
        start = time.monotonic()
        measuring_from = None
        deadline_total = None
        k = 0
        while True:
            deadline = start + k * PERIOD_S
            now = time.monotonic()
            while now < deadline:
                if select.select([sock], [], [], deadline - now)[0]:
                    _take(sock, session, sent_at, answered)
                now = time.monotonic()
            if measuring_from is None and answered and now - start >= warmup_s:
                measuring_from = k  # the peer answers: measure from here on
                deadline_total = now + seconds
            if deadline_total is not None and now >= deadline_total:
                break
            if measuring_from is None and now - start > 60.0:
                raise SystemExit("error: no answer from the peer within 60 s")
            sock.sendto(protocol.encode_sample(protocol.Sample(
                session, k, round(k * PERIOD_S * 1e9), 0, 0)), ("127.0.0.1", peer_port))
            sent_at[k] = time.monotonic()
            k += 1
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if select.select([sock], [], [], 0.01)[0]:
                _take(sock, session, sent_at, answered)
    measured = [s for s in sent_at if s >= measuring_from]
    trips = [(answered[s] - sent_at[s]) * 1e6 for s in measured
             if s in answered and answered[s] - sent_at[s] <= timeout]
    return sorted(trips), len(measured), len(trips)


def _take(sock, session, sent_at, answered) -> None:
    while True:
        try:
            data = sock.recv(2048)
        except BlockingIOError:
            return
        command = protocol.decode(data)
        if isinstance(command, protocol.Command) and command.session == session and \
                command.sequence in sent_at and command.sequence not in answered:
            answered[command.sequence] = time.monotonic()


def _start(command, env):
    return subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="measured time of each run (s)")
    parser.add_argument("--timeout", type=float, default=0.1, help="an answer later than this is lost (s)")
    parser.add_argument("--echo", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.echo is not None:
        _echo(args.echo)
        return
    bin_dir = Path(sys.executable).parent
    env = dict(os.environ, ROS_DOMAIN_ID=str(random.randint(150, 229)),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", FASTDDS_BUILTIN_TRANSPORTS="UDPv4")
    env.pop("ROS_LOCALHOST_ONLY", None)
    common = ["--ros-args", "-r", "__ns:=/bench", "-p", "use_sim_time:=false"]
    port = _free_port()
    processes = [
        _start([str(bin_dir / "hardware_bridge"), *common, "-p", f"bind_port:={port}"], env),
        _start([str(bin_dir / "controller_node"), *common, "-p", "mode:=realtime",
                "-p", "stale_timeout:=5.0"], env)]
    try:
        bridge, bridge_sent, bridge_answered = _run_target(port, args.seconds, args.timeout, 3.0)
    finally:
        for process in processes:
            stop_all([process])
    echo_port = _free_port()
    echo_process = _start([sys.executable, __file__, "--echo", str(echo_port)], env)
    try:
        echo, _, _ = _run_target(echo_port, args.seconds, args.timeout, 0.5)
    finally:
        echo_process.terminate()
        echo_process.wait(10.0)
    median, p99 = percentile(bridge, 50.0), percentile(bridge, 99.0)
    echo_median, echo_p99 = percentile(echo, 50.0), percentile(echo, 99.0)
    print(f"bridge: {bridge_sent} samples at 1 kHz, {bridge_answered} answered; "
          f"max {bridge[-1]:.1f} us, jitter (p99 - median) {p99 - median:.1f} us")
    print(f"echo: {len(echo)} answered; jitter {echo_p99 - echo_median:.1f} us")
    print(f"echo_rtt_median_us={echo_median:.1f} echo_rtt_p99_us={echo_p99:.1f} "
          f"ratio={median / echo_median:.3f}")
    print(f"rtt_median_us={median:.1f} rtt_p99_us={p99:.1f} lost={bridge_sent - bridge_answered}")


if __name__ == "__main__":
    main()
