"""Round trip of the hardware bridge on loopback: at 1 kHz composed, two processes, bare UDP echo;
with ``--rate`` above 1 kHz the servo loop as a thread beside rclpy, as a process, and the echo.

All run in this one invocation, one after the other (or in turn, ``--slices``); this script is
the target:

* **composed** (the shipped setup, ``stage-bringup nano_stage_bridge``): ``hardware_bridge``
  and ``controller`` (nano_stage, realtime mode) in one ``stage_container`` process, on a
  private ``ROS_DOMAIN_ID``.  Every millisecond (absolute deadlines) the script sends a
  SAMPLE; the bridge's receive thread hands the readings to the controller in process
  (``stage_control/nodes/in_process.py``), which computes the force, and the bridge sends
  it back as a COMMAND echoing the sequence.  The round trip of a sample is the time from
  sending it to receiving the first COMMAND that echoes it.
* **two processes**: the same two nodes one process each (``--no-compose``): readings and
  command cross DDS.
* **echo**: a bare Python process that answers each SAMPLE at once with a COMMAND: the same
  packets over the same loopback, without ROS, the transport floor.

With ``--with-servo`` at 1 kHz a third setup runs after the two: the composed nodes with the
bridge in ``loop: servo`` (``stage-bringup nano_stage_servo_1khz``: the law in the servo loop's
process at this rate, its SCHED_FIFO 10 above the nodes', every ``--decimation``-th sample on
the topics); its line ``servo_nodes: ...`` comes before the last.  With ``--servo-cpu C`` the same
setup runs once more with the loop on core C (``servo_cpu``), line ``servo_nodes_pinned``.
``--slices K`` runs the 1 kHz setups (and the
echo) in turn K times for ``--seconds / K`` each, so that a stall of the host falls on each of
them alike rather than on whichever ran in that minute.

With ``--rate R`` (Hz, above 1000) the peers are the servo loop
(``stage_control/bridge/servo_loop.py``: per SAMPLE the gate, one compiled law step of
nano_stage's reset PID sampled at R, one COMMAND, one record in the ring):

* **servo_process** (the design kept): the loop in a process of its own
  (``stage_control/bridge/servo_process.py``, no rclpy in it, SCHED_FIFO at ``--priority``),
  its records in a shared-memory ring that an rclpy node of the parent process drains every
  millisecond and publishes decimated: every ``--decimation``-th record on the two encoder
  topics, the command and the controller state, every record kept;
* **servo_thread**: the same loop as a thread (SCHED_FIFO) of the process whose rclpy node
  does the same draining and publishing, sharing its interpreter lock.

The last line is then that of ``servo_process``, the others before it.

A sample without an answer within ``--timeout`` counts as lost.  ``--hog`` runs a busy loop
per core beside each run.  Lines before the last: the two-process and the echo figures and
the ratios to the echo's median; last line (the shipped, composed setup):
``rtt_median_us=<float> rtt_p99_us=<float> lost=<int> samples=<int>``.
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

PERIOD_S = 1.0e-3   # replaced by 1 / --rate


def _fifo(priority: int) -> str:
    """Put this process on SCHED_FIFO at ``priority`` (0: leave it); what it got, in words."""
    if priority <= 0:
        return "normal scheduling"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as error:
        return f"normal scheduling (SCHED_FIFO refused: {error})"
    return f"SCHED_FIFO {priority}"


def _echo(port: int, priority: int) -> None:
    """The echo role (``bridge.py --echo PORT``): answer every SAMPLE with a COMMAND."""
    _fifo(priority)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", port))
        signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
        while True:
            data, source = sock.recvfrom(2048)
            sample = protocol.decode(data)
            if isinstance(sample, protocol.Sample):
                sock.sendto(protocol.encode_command(protocol.Command(
                    sample.session, sample.sequence, protocol.MODE_VOLTAGE, 0.0)), source)


def _servo(port: int, variant: str, rate: float, decimation: int, priority: int) -> None:
    """The servo role (``bridge.py --servo PORT``): the servo loop answers every SAMPLE, an rclpy
    node drains its records every millisecond and publishes them decimated."""
    import threading

    # this process was started by the target at SCHED_FIFO and inherited it: the node's threads
    # (executor, DDS) run at normal scheduling, as a node without realtime_priority does; only
    # the loop's thread is put on SCHED_FIFO
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))

    import rclpy
    from geometry_msgs.msg import WrenchStamped
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from stage_control import interface
    from stage_control.bags import cdr
    from stage_control.bridge.amplifier import AmplifierGains
    from stage_control.bridge.link import SampleGate
    from stage_control.bridge.servo_loop import ServoLoop
    from stage_control.bridge.servo_process import ServoProcess, ServoSettings
    from stage_control.servo import (
        R_CARRIAGE, R_FORCE, R_MOTOR, R_TIME, RECORD_FIELDS, RecordRing, ReferenceProgram, ServoLaw)
    from stage_control.simulation import build_scenario
    from stage_sim.presets import at_rate, get_preset

    preset = at_rate(get_preset("nano_stage"), rate)
    scenario = build_scenario(preset, "reset_pid")
    law = ServoLaw(scenario.controller, preset.sample_time)
    gains = AmplifierGains(force_limit=preset.force_limit)
    program = ReferenceProgram.hold_at(0.0)
    capacity = int(rate)   # one second of records
    if variant == "process":
        servo = ServoProcess(ServoSettings(
            "127.0.0.1", port, gains, preset.motor_encoder.resolution,
            preset.load_encoder.resolution, preset.sample_time, 2.0 / rate, 10**6, capacity,
            realtime_priority=priority), law, program)
        servo.start()
        drain = servo.drain
    else:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", port))
        ring = RecordRing(capacity)
        loop = ServoLoop(sock, SampleGate(2.0 / rate), gains,
                         (preset.motor_encoder.resolution, preset.load_encoder.resolution),
                         preset.sample_time, ring, law, program, stale_samples=10**6)
        sys.setswitchinterval(min(sys.getswitchinterval(), 0.1 / rate))
        drain = ring.drain

        def serve():   # only the servo thread on SCHED_FIFO: the executor and DDS keep theirs
            _fifo(priority)
            loop.run()
        threading.Thread(target=serve, daemon=True).start()
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    rclpy.init()
    node = rclpy.create_node("servo_bench")
    qos = interface.stream_qos()
    publishers = {name: node.create_publisher(kind, name, qos) for name, kind in (
        ("motor", JointState), ("carriage", JointState), ("command", WrenchStamped),
        ("state", Float64MultiArray))}
    writers = {"motor": cdr.joint_state_writer(["motor"], positions=1),
               "carriage": cdr.joint_state_writer(["carriage"], positions=1)}
    command_writer = cdr.wrench_stamped_writer("motor")
    fields = len(RECORD_FIELDS)
    state_writer = cdr.float64_array_writer([(",".join(RECORD_FIELDS), fields, fields)], fields)
    kept = []

    def publish():
        records = drain()
        kept.append(records)   # every record kept, as a recorder would
        for row in records[::decimation]:
            stamp = divmod(round(row[R_TIME] * 1e9), 1_000_000_000)
            publishers["motor"].publish(writers["motor"].bytes((row[R_MOTOR],), stamp=stamp))
            publishers["carriage"].publish(writers["carriage"].bytes((row[R_CARRIAGE],), stamp=stamp))
            publishers["command"].publish(command_writer.bytes(
                (row[R_FORCE], 0.0, 0.0, 0.0, 0.0, 0.0), stamp=stamp))
            publishers["state"].publish(state_writer.bytes(tuple(row)))
    node.create_timer(1e-3, publish)
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        if variant == "process":
            servo.stop()
        rclpy.try_shutdown()


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _run_target(peer_port: int, seconds: float, timeout: float, warmup_s: float):
    """Send SAMPLEs every ``PERIOD_S`` to ``peer_port``; ``(round trips in us, samples sent, answered)``."""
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


def _normal_scheduling() -> None:
    """In a child before it runs: SCHED_OTHER, not the target's inherited SCHED_FIFO.  A node
    sets its own priority (realtime_priority); a hog left at the target's FIFO priority never
    yields and starves every node below it, so the runs beside --hog never ended."""
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def _start(command, env):
    return subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True, preexec_fn=_normal_scheduling)


def _hogs() -> list[subprocess.Popen]:
    """A busy loop on every core, at normal scheduling (as other users' work would be)."""
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"], start_new_session=True,
                             stderr=subprocess.DEVNULL, preexec_fn=_normal_scheduling)
            for _ in range(os.cpu_count() or 1)]


def _bridge_run(composed: bool, seconds: float, timeout: float, hog: bool, priority: int,
                servo_decimation: int = 0, servo_cpu: int = -1):
    """Bridge and controller (composed or one process each; with ``servo_decimation``: composed,
    the bridge's servo loop at this script's rate, SCHED_FIFO 10 above the nodes as shipped, on
    core ``servo_cpu`` if not -1) against this script as target."""
    bin_dir = Path(sys.executable).parent
    env = dict(os.environ, ROS_DOMAIN_ID=str(random.randint(150, 229)),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env.pop("ROS_LOCALHOST_ONLY", None)
    common = ["--ros-args", "-r", "__ns:=/bench", "-p", "use_sim_time:=false"]
    port = _free_port()
    scheduling = ["-p", f"realtime_priority:={priority}", "-p", "cpu_wakeup_latency_us:=0"] \
        if priority > 0 else []
    bridge = ["-p", f"bind_port:={port}", *scheduling]
    if servo_decimation:
        bridge += ["-p", "loop:=servo", "-p", f"sample_time:={PERIOD_S!r}",
                   "-p", f"decimation:={servo_decimation}", "-p", f"servo_cpu:={servo_cpu}"]
        if priority > 0:
            bridge += ["-p", f"servo_priority:={priority + 10}"]
    controller = ["-p", "mode:=realtime", "-p", "stale_samples:=5000", *scheduling]
    if composed:
        processes = [_start([str(bin_dir / "stage_container"), "--nodes", "controller", "--component",
                             "stage_control.bridge.bridge_node:HardwareBridge", *common, *bridge,
                             *controller], env)]
    else:
        processes = [_start([str(bin_dir / "hardware_bridge"), *common, *bridge], env),
                     _start([str(bin_dir / "controller_node"), *common, *controller], env)]
    hogs = _hogs() if hog else []
    try:
        return _run_target(port, seconds, timeout, 3.0)
    finally:
        stop_all(processes + hogs)


def _servo_run(variant: str, args):
    port = _free_port()
    env = dict(os.environ, ROS_DOMAIN_ID=str(random.randint(150, 229)),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env.pop("ROS_LOCALHOST_ONLY", None)
    processes = [_start([sys.executable, __file__, "--servo", str(port), "--variant", variant,
                         "--rate", str(args.rate), "--decimation", str(args.decimation),
                         "--priority", str(args.priority)], env)]
    hogs = _hogs() if args.hog else []
    try:
        return _run_target(port, args.seconds, args.timeout, 3.0)
    finally:
        stop_all(processes + hogs)


def _line(trips, sent, answered) -> str:
    return (f"rtt_median_us={percentile(trips, 50.0):.1f} rtt_p99_us={percentile(trips, 99.0):.1f} "
            f"lost={sent - answered} samples={sent}")


def _echo_trips(args, seconds: float):
    """The bare UDP echo for ``seconds``: ``(round trips in us, samples sent, answered)``."""
    echo_port = _free_port()
    echo_process = _start([sys.executable, __file__, "--echo", str(echo_port),
                           "--priority", str(args.priority), "--rate", str(args.rate)], os.environ)
    hogs = _hogs() if args.hog else []
    try:
        return _run_target(echo_port, seconds, args.timeout, 0.5)
    finally:
        stop_all([echo_process] + hogs)


def _print_echo(echo) -> tuple[float, float]:
    echo_median, echo_p99 = percentile(echo, 50.0), percentile(echo, 99.0)
    print(f"echo: {len(echo)} answered; rtt_median_us={echo_median:.1f} rtt_p99_us={echo_p99:.1f} "
          f"(load average {_load()})")
    return echo_median, echo_p99


def _echo_run(args) -> tuple[float, float]:
    """The bare UDP echo beside the runs above (median, p99 round trip in us); prints it."""
    return _print_echo(_echo_trips(args, args.seconds)[0])


def _sliced(runs: dict, seconds: float, slices: int) -> dict:
    """Each of ``runs`` (name -> ``run(seconds)`` giving round trips, sent, answered) for
    ``seconds`` in all, as ``slices`` slices taken in turn, so that every setup meets the same
    minutes of the host's stalls; the slices' round trips together (sorted), sent, answered."""
    results = {name: ([], 0, 0) for name in runs}
    for index in range(slices):
        for name, run in runs.items():
            trips, sent, answered = run(seconds / slices)
            before = results[name]
            results[name] = (before[0] + trips, before[1] + sent, before[2] + answered)
        print(f"slice {index + 1} of {slices} done (load average {_load()})", flush=True)
    return {name: (sorted(trips), sent, answered) for name, (trips, sent, answered) in results.items()}


def _servo_main(args) -> None:
    results = {}
    for variant in ("thread", "process"):
        results[variant] = _servo_run(variant, args)
        print(f"servo_{variant} done (load average {_load()})", flush=True)
    echo_median, echo_p99 = _echo_run(args)
    for variant in ("thread", "process"):
        trips, sent, answered = results[variant]
        print(f"servo_{variant}: {_line(trips, sent, answered)} max_us={trips[-1]:.1f} "
              f"lost_fraction={(sent - answered) / sent:.5f} "
              f"median_ratio_to_echo={percentile(trips, 50.0) / echo_median:.2f} "
              f"p99_ratio_to_echo={percentile(trips, 99.0) / echo_p99:.2f}")
    print(_line(*results["process"]))


def _load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="measured time of each run (s)")
    parser.add_argument("--timeout", type=float, default=0.1, help="an answer later than this is lost (s)")
    parser.add_argument("--hog", action="store_true", help="a busy loop per core beside each run")
    parser.add_argument("--priority", type=int, default=40,
                        help="SCHED_FIFO priority of the nodes (realtime_priority, as the shipped "
                             "nano_stage_bridge.yaml) and, 5 above, of this target and the echo; 0: "
                             "normal scheduling")
    parser.add_argument("--rate", type=float, default=1000.0,
                        help="sample rate of this target (Hz); above 1000 the servo loop is measured")
    parser.add_argument("--decimation", type=int, default=10,
                        help="servo: every this many records is published on the topics")
    parser.add_argument("--with-servo", action="store_true",
                        help="at 1 kHz, also the composed nodes with the bridge in loop: servo")
    parser.add_argument("--servo-cpu", type=int, default=-1,
                        help="with --with-servo: also the servo setup with its loop on this core "
                             "(servo_cpu), line servo_nodes_pinned")
    parser.add_argument("--slices", type=int, default=1,
                        help="at 1 kHz: run the setups in turn this many times, --seconds / slices "
                             "each, so that all of them meet the same minutes of the host")
    parser.add_argument("--echo", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--servo", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--variant", choices=("thread", "process"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if not (args.rate >= 1.0 and args.decimation >= 1 and args.slices >= 1):
        parser.error("--rate: at least 1 Hz; --decimation: at least 1; --slices: at least 1")
    global PERIOD_S
    PERIOD_S = 1.0 / args.rate
    if args.echo is not None:
        _echo(args.echo, args.priority + 5 if args.priority > 0 else 0)
        return
    if args.servo is not None:
        _servo(args.servo, args.variant, args.rate, args.decimation, args.priority)
        return
    target = _fifo(args.priority + 5 if args.priority > 0 else 0)
    print(f"load average before: {_load()}; target: {target}; rate {args.rate:g} Hz", flush=True)
    if args.rate > 1000.0:
        _servo_main(args)
        return
    runs = {name: (lambda seconds, composed=composed: _bridge_run(
        composed, seconds, args.timeout, args.hog, args.priority))
        for name, composed in (("composed", True), ("two_processes", False))}
    if args.with_servo:
        runs["servo_nodes"] = lambda seconds: _bridge_run(
            True, seconds, args.timeout, args.hog, args.priority, servo_decimation=args.decimation)
        if args.servo_cpu >= 0:
            runs["servo_nodes_pinned"] = lambda seconds: _bridge_run(
                True, seconds, args.timeout, args.hog, args.priority,
                servo_decimation=args.decimation, servo_cpu=args.servo_cpu)
    runs["echo"] = lambda seconds: _echo_trips(args, seconds)
    results = _sliced(runs, args.seconds, args.slices)
    echo_median, echo_p99 = _print_echo(results["echo"][0])
    for name in ("servo_nodes", "servo_nodes_pinned"):
        if name not in results:
            continue
        trips, sent, answered = results[name]
        print(f"{name} (decimation {args.decimation}): {_line(trips, sent, answered)} "
              f"max_us={trips[-1]:.1f} median_ratio_to_echo={percentile(trips, 50.0) / echo_median:.2f} "
              f"p99_ratio_to_echo={percentile(trips, 99.0) / echo_p99:.2f} "
              f"p99_ratio_to_composed={percentile(trips, 99.0) / percentile(results['composed'][0], 99.0):.3f}")
    for name in ("two_processes", "composed"):
        trips, sent, answered = results[name]
        median, p99 = percentile(trips, 50.0), percentile(trips, 99.0)
        line = (f"rtt_median_us={median:.1f} rtt_p99_us={p99:.1f} lost={sent - answered} "
                f"samples={sent}")
        if name == "two_processes":
            print(f"two_processes: {line} max_us={trips[-1]:.1f} "
                  f"median_ratio_to_echo={median / echo_median:.2f}")
        else:
            print(f"composed: max_us={trips[-1]:.1f} median_ratio_to_echo={median / echo_median:.2f} "
                  f"p99_ratio_to_two_processes={p99 / percentile(results['two_processes'][0], 99.0):.3f}")
            print(line)


if __name__ == "__main__":
    main()
