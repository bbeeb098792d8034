"""SIGSTOP and SIGKILL of plant, encoders and recorder mid-move, under a real ``stage-bringup``.

Lockstep: a frozen encoder stalls the loop, and the plant reports the stall on
``/diagnostics`` naming the command it waits for, within its ``stall_timeout``;
the bring-up prints it and names the node that went silent.  A frozen recorder
first holds the plant (no sample lost); once it has been silent longer than
``recorder_timeout`` the plant goes on, and the recorder, thawed, writes how
many samples it missed (and where) into the bag's metadata.  A killed recorder
is named by the bring-up, and its bag stays readable.  A frozen plant cannot
report itself; the bring-up names it once its status stops.  Realtime: a frozen plant
is reported silent by the bring-up and the controller faults to 0 N; a killed
encoder is named.  Reaction times are measured against the configured limits.
"""
from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path


from ros_helpers import RosProbe, bin_path, fresh_domain, start, stop, wait_until
from stage_control import interface
from stage_control.nodes import bringup as bringup_module

NS = "/stage"
STALL_TIMEOUT = 1.0        # s, plant parameter in these tests
RECORDER_TIMEOUT = 4.0     # s, plant parameter in these tests (> stall_timeout + a starved recorder)
HEARTBEAT = 2.5            # s, the bring-up's --heartbeat-timeout in these tests (default 5 s;
                           # bench/fault_reactions.py measures with the default)
SLACK = 8.0                # s a loaded 2-core machine may add to any reaction
PROGRESS_S = 60.0          # s for the lockstep loop to make a few hundred samples of progress
THAW_REPAIR_S = 120.0      # s for a thawed recorder's reliable reader to be repaired past its hole
                           # (a bound: 30 s ran out once at load 4, then 60 s once, in slow
                           # full runs)


def _config(tmp_path: Path, name: str, plant: dict) -> Path:
    from ruamel.yaml import YAML
    yaml = YAML(typ="safe")
    data = yaml.load(bringup_module.resolve_config(name).read_text())
    data["/**/plant"]["ros__parameters"].update(plant)
    path = tmp_path / f"{name}_test.yaml"
    with path.open("w") as stream:
        yaml.dump(data, stream)
    return path


class Stage:
    """A bring-up process, its node pids, a probe with a client and the /diagnostics it saw."""

    def __init__(self, domain: int, config: Path, record_dir: Path,
                 heartbeat: float = bringup_module.HEARTBEAT_TIMEOUT_S) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from stage_control.nodes.client import StageClient
        self.heartbeat = heartbeat   # s, the bring-up's --heartbeat-timeout
        # one process per node: each is frozen and killed on its own
        self.process = start([bin_path("stage-bringup"), str(config), "--no-compose",
                              "--allow-separate-realtime", "--record-dir",
                              str(record_dir), "--heartbeat-timeout", str(heartbeat)], domain)
        self.err: list[tuple[float, str]] = []
        self.out: list[str] = []
        threading.Thread(target=self._read_err, daemon=True).start()
        threading.Thread(target=lambda: self.out.extend(self.process.stdout), daemon=True).start()
        self.probe = RosProbe(domain, "kill_freeze_probe")
        self.client = StageClient(self.probe.node, executor=self.probe.executor)
        self.status: dict[str, list] = {}    # node -> [(wall time, level, message, values)]
        self.probe.node.create_subscription(DiagnosticArray, interface.DIAGNOSTICS, self._on, 50)

    def _read_err(self) -> None:
        for line in self.process.stderr:
            self.err.append((time.monotonic(), line.rstrip()))

    def _on(self, array) -> None:
        for status in array.status:
            level = status.level[0] if isinstance(status.level, bytes) else int(status.level)
            self.status.setdefault(status.name.rsplit("/", 1)[-1], []).append(
                (time.monotonic(), level, status.message, {v.key: v.value for v in status.values}))

    def up(self) -> bool:
        """The bring-up supervises (its "up" line is out) and the controller answers."""
        return wait_until(lambda: any("up in" in line for line in self.out), 60.0) and \
            self.client.wait_for_server(30.0)

    def pid(self, module: str) -> int:
        for pid in _children(self.process.pid):
            if module in Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace"):
                return pid
        raise AssertionError(f"no process runs {module}")

    def latest(self, node: str):
        return self.status.get(node, [(0.0, 0, "", {})])[-1]

    def wait_status(self, node: str, predicate, timeout: float, after: float):
        """The first status of ``node`` received after wall time ``after`` for which
        ``predicate(level, message, values)`` holds."""
        found = []

        def check():
            found[:] = [s for s in self.status.get(node, [])
                        if s[0] >= after and predicate(*s[1:])][:1]
            return bool(found)
        self.probe.spin_until(check, timeout)
        return found[0] if found else None

    def err_line(self, text: str, after: float, timeout: float):
        """Wall time of the first bring-up stderr line containing ``text`` after ``after``."""
        hit = []
        self.probe.spin_until(lambda: hit.extend(t for t, line in self.err if t >= after
                                                 and text in line) or bool(hit), timeout)
        return hit[0] if hit else None

    def reported_silent(self, node: str, frozen_at: float, timeout: float) -> bool:
        """The bring-up names ``node`` silent: a report after ``frozen_at``, or one from the
        heartbeat before it (a starved node) that no "reports again" has taken back."""
        def silent() -> bool:
            lines = [line for t, line in self.err if t >= frozen_at - self.heartbeat
                     and (f"/{node} silent on" in line or f"/{node} reports again" in line)]
            return bool(lines) and "silent on" in lines[-1]
        return self.probe.spin_until(silent, timeout)

    def close(self) -> None:
        self.probe.close()
        children = _children(self.process.pid)
        stop(self.process, signal.SIGTERM, timeout=20.0)
        for pid in children:
            try:
                os.kill(pid, signal.SIGCONT)
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry.name))
    return out


def _sample(stage: Stage) -> int:
    return int(stage.latest("plant")[3].get("sample", -1))


def _long_move(stage: Stage) -> int:
    """A PID move that hunts (it never settles on the nano stage) until canceled."""
    answer = stage.client.request_move(1.0e-6, strategy="pid", goal_timeout=600.0)
    assert answer.accepted and answer.goal_id, answer.reason
    start_sample = _sample(stage)
    assert stage.probe.spin_until(lambda: _sample(stage) > start_sample + 200, 30.0), \
        "the move does not run"
    return answer.goal_id


def _bag_of(record_dir: Path, goal_id: int) -> Path:
    (bag,) = [p for p in record_dir.iterdir() if f"_goal{goal_id:04d}_" in p.name]
    return bag


def _true_state_samples(bag: Path) -> list[int]:
    from rosbags.highlevel import AnyReader
    with AnyReader([bag]) as reader:
        return [round(stamp_ns / 1e6) for c, stamp_ns, _ in reader.messages()
                if c.topic == f"{NS}/{interface.TRUE_STATE}"]


def test_lockstep_freeze_and_kill(tmp_path):
    record_dir = tmp_path / "bags"
    config = _config(tmp_path, "nano_stage", {"stall_timeout": STALL_TIMEOUT,
                                             "recorder_timeout": RECORDER_TIMEOUT})
    stage = Stage(fresh_domain(), config, record_dir, HEARTBEAT)
    try:
        assert stage.up(), "the stage did not come up"
        goal_id = _long_move(stage)

        # a frozen carriage encoder: the plant reports the stall, the bring-up prints it
        encoder = stage.pid("carriage_main")
        frozen_at = time.monotonic()
        os.kill(encoder, signal.SIGSTOP)
        stall = stage.wait_status("plant", lambda level, message, _: level == 2 and
                                  "waiting for the command of sample" in message,
                                  STALL_TIMEOUT + SLACK, frozen_at)
        assert stall is not None, stage.latest("plant")
        assert stall[0] - frozen_at <= STALL_TIMEOUT + SLACK
        assert stage.err_line("plant ERROR: stalled", frozen_at, SLACK), \
            [line for _, line in stage.err if "stage-bringup" in line]
        assert stage.reported_silent("carriage_encoder", frozen_at, HEARTBEAT + SLACK)
        os.kill(encoder, signal.SIGCONT)
        resumed = _sample(stage)
        assert stage.probe.spin_until(lambda: _sample(stage) > resumed + 100, PROGRESS_S), \
            "the loop did not resume"

        # a frozen plant cannot report itself: the bring-up names it once it falls silent
        plant = stage.pid("plant_node")
        frozen_at = time.monotonic()
        os.kill(plant, signal.SIGSTOP)
        assert stage.reported_silent("plant", frozen_at, HEARTBEAT + SLACK), \
            [line for _, line in stage.err if "stage-bringup" in line]
        os.kill(plant, signal.SIGCONT)
        assert stage.err_line("plant reports again", frozen_at, 10.0)
        resumed = _sample(stage)
        assert stage.probe.spin_until(lambda: _sample(stage) > resumed + 100, PROGRESS_S), \
            "the loop did not resume after the plant was thawed"

        # a frozen recorder: the plant waits, then (recorder_timeout) goes on and says so
        recorder = stage.pid("recorder_node")
        frozen_at = time.monotonic()
        os.kill(recorder, signal.SIGSTOP)
        waiting = stage.wait_status("plant", lambda level, message, _: level == 2 and
                                    "waiting for the recorder" in message, STALL_TIMEOUT + SLACK,
                                    frozen_at)
        assert waiting is not None, [(round(t - frozen_at, 2), m) for t, _, m, _ in stage.status["plant"][-12:]]
        gave_up = stage.wait_status("plant", lambda level, message, _: "recorder silent" in message,
                                    RECORDER_TIMEOUT + SLACK, frozen_at)
        assert gave_up is not None and gave_up[0] - frozen_at <= RECORDER_TIMEOUT + SLACK
        going_on = _sample(stage)
        assert stage.probe.spin_until(lambda: _sample(stage) > going_on + 500, PROGRESS_S)
        os.kill(recorder, signal.SIGCONT)
        # the thawed reader delivers no true_state past the hole until the plant's writer has
        # answered its acknack with a gap (driven by the writer's heartbeats, seconds apart, and
        # a datagram lost to the full socket buffer costs a round): the other topics flow meanwhile
        lost = stage.wait_status("recorder", lambda level, _, values:
                                 int(values.get("lost_samples", 0)) > 0, THAW_REPAIR_S, frozen_at)
        assert lost is not None and lost[1] == 2, stage.latest("recorder")

        # the move ends; the bag says what it lacks, and the rest adds up
        assert stage.client.cancel()[0]
        assert stage.client.wait_result(goal_id, 20.0) is not None
        assert wait_until(lambda: (record_dir.exists() and
                                   any(f"_goal{goal_id:04d}_" in p.name for p in record_dir.iterdir())),
                          10.0)
        bag = _bag_of(record_dir, goal_id)
        from ruamel.yaml import YAML
        from stage_control.bags.recording import LOST_KEY

        def lost_in_bag():
            info = YAML(typ="safe").load((bag / "metadata.yaml").read_text())
            custom = info["rosbag2_bagfile_information"].get("custom_data") or {}
            return json.loads(custom[LOST_KEY]) if LOST_KEY in custom else None
        assert wait_until(lambda: lost_in_bag() is not None, 10.0)

        # a killed recorder: named by the bring-up, which stops the stage; the bag still reads
        killed_at = time.monotonic()
        os.kill(recorder, signal.SIGKILL)
        assert wait_until(lambda: stage.process.poll() is not None, 20.0), "bring-up did not notice"
        assert stage.err_line("node recorder exited", killed_at, 5.0)
        assert stage.process.returncode == 1
        samples = sorted(set(_true_state_samples(bag)))
        report = lost_in_bag()
        assert report["count"] > 0 and report["gaps"]
        # every sample between the first and last recorded is either in the bag or listed lost
        missing = sorted(set(range(samples[0], samples[-1] + 1)) - set(samples))
        listed = [k for first, last in report["gaps"] for k in range(first, last + 1)]
        assert missing == listed
        assert report["count"] == len(listed)
        from stage_control.bags import analysis       # stage-analyze --json reports it too
        (run,) = analysis.load_runs([bag], true_state=False)
        assert run.summary()["lost_samples"] == report["count"]
    finally:
        stage.close()


def _realtime_move(stage: Stage):
    """A long move; a stale-encoder fault that a loaded machine raised by itself is cleared first
    (the realtime controller's own watchdog, issue #8's controller side).  Its 100 s dwell keeps
    it running: in realtime a PID move can land in the band on its first approach (0.8 s, then
    the 0.5 s default dwell), and in one full run it SUCCEEDED before the test froze the plant."""
    for _ in range(5):
        stage.client.cancel()
        answer = stage.client.request_move(1.0e-6, strategy="pid", dwell=100.0, goal_timeout=600.0)
        if answer.accepted or "faulted" not in answer.reason:
            return answer
    return answer


def test_realtime_freeze_and_kill(tmp_path):
    record_dir = tmp_path / "bags"
    stage = Stage(fresh_domain(), bringup_module.resolve_config("nano_stage_realtime"), record_dir,
                  HEARTBEAT)
    try:
        assert stage.up(), "the stage did not come up"
        # in processes of their own the encoders run on the loop's scheduling too (issue 22:
        # at normal scheduling a busy machine starved them into stale faults)
        from test_realtime_scheduling import fifo_allowed
        expected = "SCHED_FIFO 40" if fifo_allowed(40) else "SCHED_OTHER"
        for encoder in ("motor_encoder", "carriage_encoder"):
            assert stage.probe.spin_until(lambda: encoder in stage.status, 20.0), stage.status.keys()
            values = stage.latest(encoder)[3]
            assert (values["realtime_priority"], values["scheduling"]) == ("40", expected), values
        answer = _realtime_move(stage)
        assert answer.accepted, answer.reason
        # a frozen plant: the controller faults (0 N), the bring-up names the silent plant
        plant = stage.pid("plant_node")
        frozen_at = time.monotonic()
        os.kill(plant, signal.SIGSTOP)
        result = stage.client.wait_result(answer.goal_id, 10.0)
        assert result is not None and result["code"] == "FAULT", result
        assert stage.reported_silent("plant", frozen_at, HEARTBEAT + SLACK), \
            [line for _, line in stage.err if "stage-bringup" in line]
        os.kill(plant, signal.SIGCONT)
        assert stage.err_line("plant reports again", frozen_at, 10.0)
        # a killed encoder: named by the bring-up, which stops the stage
        killed_at = time.monotonic()
        os.kill(stage.pid("motor_main"), signal.SIGKILL)
        assert wait_until(lambda: stage.process.poll() is not None, 20.0), "bring-up did not notice"
        assert stage.err_line("node motor_encoder exited", killed_at, 5.0)
    finally:
        stage.close()
