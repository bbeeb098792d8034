"""Plant simulator node: a preset plant under Moreau time-stepping, driven by force commands.

Wiring only; the physics is :class:`stage_sim.integrator.MoreauStepper`.

* ``lockstep`` (default): message-driven and deterministic.  The node publishes
  the state of sample ``k`` (and ``/clock``), then waits for the command stamped
  ``k``; only that command advances the plant by one sample.  While no command
  comes (no move active) simulated time stands still.  The state is re-sent
  every 0.2 s of wall time while waiting, so late joiners catch up.
  Only commands for a running move are applied: the plant follows ``move/goal``
  and ``move/result`` (:mod:`stage_control.nodes.move_gate`: a move is its goal id and start
  time), and a command that arrives while no move runs (after the last sample of
  the last result, and its band watch) is counted as ``idle_commands`` and ignored.
  Commands with a non-finite force, a corrupt stamp or another frame than
  ``motor`` are dropped and counted.
* With ``wait_for_recorder`` (set by the bring-up when it records) a lockstep
  plant also waits while the recorder is more than ``recorder_window`` samples
  behind (``recorder/progress``), so a loaded machine slows the run down instead
  of dropping samples from the bag.  Only a recorder silent for
  ``recorder_timeout`` s (dead, or frozen) stops the wait: the plant goes on,
  reports it on ``/diagnostics`` (ERROR) and the recorder, if it comes back,
  writes the samples it missed into the bag's metadata.
* Stall watchdog (lockstep): a move that has made no progress for
  ``stall_timeout`` s of wall time is reported on ``/diagnostics`` (ERROR,
  naming what the plant waits for: the command of sample k, or the recorder),
  and so are commands re-sent for ``stall_timeout`` s that the plant refuses
  because it knows of no running move.
* Travel: hard end-stops at ``travel_min``/``travel_max`` (:mod:`stage_sim.travel`),
  in both modes; every hit is counted and reported.
* ``realtime``: a tick every Ts of wall time (an rclpy timer on the steady
  clock) advances one sample with the latest command held (zero-order hold).
  Ticks without a new command are counted (missed), so are commands that
  arrive after the plant has moved on (stale); after ``command_timeout_samples``
  silent periods the watchdog applies 0 N until commands come back.  Loop
  statistics (period p50/p99, missed, stale) go on ``/diagnostics``.

See msg_docs/ for every topic, service and parameter.
"""
from __future__ import annotations

import dataclasses
import json
import sys
import time as wall_time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import WrenchStamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import SetBool, Trigger

from stage_control import interface
from stage_control.bags import cdr
from stage_control.nodes.base import (
    StageNode, declare, publish_run_config, sample_index, spin_node)
from stage_control.nodes.loop_stats import LoopStatistics, TickSchedule
from stage_control.nodes.move_gate import MoveGate
from stage_control.nodes.stage_graph import TrustedSources
from stage_control.nodes.node_health import (
    diagnostic_array, finite_problem, stamp_problem)
from stage_sim.friction import FrictionLaw
from stage_sim.integrator import MoreauStepper
from stage_sim.plant import PlantModel
from stage_sim.presets import PRESETS, get_preset
from stage_sim.travel import clamp_to_travel

RESEND_PERIOD_S = 0.2
#: realtime: a tick later than this fraction of a period restarts the tick grid from itself
#: (TickSchedule), so that the next sample still leaves a whole period for the answer
LATE_TICK_FRACTION = 0.25
#: realtime: default watchdog time in sample periods (measured, see msg_docs/parameters.md)
DEFAULT_COMMAND_TIMEOUT_SAMPLES = 50
#: realtime: the interpreter's thread switch interval, in sample periods
SWITCH_INTERVAL_PERIODS = 0.1
#: realtime: diagnostics go to WARN above this fraction of samples without a new command
LOOP_WARN_FRACTION = 1e-3
#: period (wall s) of the lockstep stall check
STALL_CHECK_S = 0.1
#: the frame every command must carry (msg_docs/topics.md)
COMMAND_FRAME = "motor"

#: friction fields that can be overridden by parameters ``friction_<motor|carriage>.<field>``
FRICTION_FIELDS = ("static_pos", "static_neg", "coulomb_pos", "coulomb_neg", "viscous",
                   "stribeck_shape", "ripple_amplitude", "ripple_period", "ripple_phase",
                   "asperity_damping", "roughness_amplitude", "roughness_wavelength_min",
                   "roughness_wavelength_max", "roughness_harmonics", "roughness_seed",
                   "presliding_elements", "presliding_scatter", "creep_onset", "creep_viscosity")


class PlantNode(StageNode):
    """Publishes the true state; applies force commands (see module docstring)."""

    def __init__(self) -> None:
        super().__init__(interface.PLANT_NODE)
        preset_name = declare(self, "preset", "nano_stage", "preset plant: " + ", ".join(PRESETS),
                              read_only=True)
        preset = get_preset(preset_name)
        self.mode = declare(self, "mode", "lockstep", "lockstep or realtime", read_only=True,
                            choices=interface.LOOP_MODES)
        self.sample_time = declare(self, "sample_time", preset.sample_time,
                                   "controller sample time Ts (s)", low=1e-6, high=0.1, read_only=True)
        substeps = declare(self, "substeps", preset.substeps, "integration steps per sample",
                           low=1, high=1000, read_only=True)
        initial = declare(self, "initial_position", preset.start,
                          "initial position of every mass (m)", read_only=True)
        self.wait_for_recorder = declare(
            self, "wait_for_recorder", False,
            "lockstep: wait while the recorder lags more than recorder_window samples", read_only=True)
        self.recorder_window = declare(self, "recorder_window", 50,
                                       "samples the recorder may lag behind", low=1, high=10000,
                                       read_only=True)
        self.recorder_timeout = declare(
            self, "recorder_timeout", 10.0,
            "lockstep: wall s of recorder silence after which the plant stops waiting for it",
            low=0.1, high=3600.0, read_only=True)
        self.stall_timeout = declare(
            self, "stall_timeout", 2.0,
            "lockstep: wall s without progress during a move before a stall is reported",
            low=0.05, high=3600.0, read_only=True)
        self.travel = (declare(self, "travel_min", float(preset.travel[0]),
                               "lower end-stop of every mass (m)", read_only=True),
                       declare(self, "travel_max", float(preset.travel[1]),
                               "upper end-stop of every mass (m)", read_only=True))
        if not self.travel[0] < self.travel[1] or not self.travel[0] <= initial <= self.travel[1]:
            raise ValueError(f"travel_min={self.travel[0]!r}, travel_max={self.travel[1]!r}: need "
                             f"travel_min < travel_max with initial_position={initial!r} between")
        self.plant = self._plant_from_parameters(preset.plant)
        self.stepper = MoreauStepper(self.plant, self.sample_time / substeps)
        self.substeps = substeps
        self.initial_position = initial
        self.stepper.reset([initial] * self.plant.dof)
        self.sample = 0
        self._clock_warned = False
        self.force = 0.0
        self.paused = False
        self.missed_commands = 0
        self.stale_commands = 0
        self.idle_commands = 0
        self.end_stop_hits = 0
        self.recorder_timeouts = 0
        self.moves = MoveGate(self.sample_time)  # lockstep: which samples take commands
        self._idle_refusals: tuple[int, float, float] | None = None  # (sample, first, last wall s)
        self._progress_wall = wall_time.monotonic()
        self._stall = ""                    # what a stalled lockstep loop waits for
        self._recorder_given_up = False
        self._command_fresh = False
        self._pending_force: float | None = None
        self._recorded_sample = -1
        self._recorder_heard: float | None = None   # wall s of the last recorder/progress
        self._waiting_force: float | None = None
        qos = interface.stream_qos()
        # the per-sample messages are written as bytes and the command read from bytes
        # (stage_control.bags.cdr): rclpy's message objects cost more than the plant's step
        self._state_writer = cdr.joint_state_writer(interface.JOINTS, positions=2, velocities=2,
                                                    efforts=2)
        self._state_stamp = cdr.Stamp(0, 0)    # of the last state published
        self._clock_writer = cdr.clock_writer()
        self.state_publisher = self.loop_publisher(JointState, interface.TRUE_STATE, qos)
        self.clock_publisher = self.create_publisher(Clock, interface.CLOCK, qos)
        # move inputs only from the stage's controller (stage_control.nodes.stage_graph); a
        # command that comes in process is the composed controller's
        self.sources = TrustedSources(self, {interface.COMMAND: "command"} | (
            {interface.GOAL: "goal", interface.RESULT: "result"} if self.mode == "lockstep" else {}))
        from_dds = {"admit": lambda: self.sources.take(interface.COMMAND),
                    "event_callbacks": self.sources.event_callbacks(interface.COMMAND)}
        # realtime: a composed controller's command comes in process, within the tick that
        # published the state; lockstep answers a command with the next state, so its command
        # must come back through the executor (a same-thread delivery would recurse)
        command = self.guard(self._on_command, "command")
        if self.mode == "realtime":
            subscription = self.loop_subscription(WrenchStamped, interface.COMMAND, command, qos,
                                                  **from_dds)
            self.sources.local[interface.COMMAND] = lambda: subscription.subscription is None
        else:   # through DDS even when composed; subscribed anew if a due command never comes
            self.loop_subscription(WrenchStamped, interface.COMMAND, command, qos, stream=True,
                                   dds_only=True, due=self._waits_for_command, **from_dds)
        self.create_service(Trigger, interface.PLANT_RESET, self.guard(self._on_reset, "reset"))
        self.create_service(SetBool, interface.PLANT_PAUSE, self.guard(self._on_pause, "pause"))
        if self.wait_for_recorder and self.mode == "lockstep":
            self.create_subscription(Clock, interface.RECORDER_PROGRESS,
                                     self.guard(self._on_recorder_progress, "recorder_progress"), 10)
        if self.mode == "lockstep":
            latched = interface.latched_qos()
            for topic, callback in ((interface.GOAL, self._on_goal), (interface.RESULT, self._on_result)):
                self.create_subscription(
                    String, topic, self.guard(lambda m, t=topic, c=callback: self.sources.take_or_hold(
                        t, lambda: c(m)), topic), latched,
                    event_callbacks=self.sources.event_callbacks(topic))
        self._config_publisher = publish_run_config(self, {"plant": _plant_description(self.plant)})
        self.diagnostics_publisher = self.create_publisher(DiagnosticArray, interface.DIAGNOSTICS, 10)
        self.create_timer(1.0, self.guard(self._publish_diagnostics, "diagnostics"), clock=_wall_clock())
        if self.mode == "lockstep":
            self.create_timer(RESEND_PERIOD_S, self.guard(self._on_resend_timer, "resend"),
                              clock=_wall_clock())
            self.create_timer(STALL_CHECK_S, self.guard(self._check_stall, "stall_check"),
                              clock=_wall_clock())
        else:
            self._start_realtime()
        self._publish_state()
        self.get_logger().info(
            f"{preset_name} plant ({self.plant.dof} masses), {self.mode}, Ts={self.sample_time:g} s")

    def _plant_from_parameters(self, plant: PlantModel) -> PlantModel:
        """The preset plant with the overrides given as parameters."""
        masses = [declare(self, "mass_motor", plant.masses[0],
                          "motor-side mass m1 (kg; the single mass of a 1-DOF preset)", low=1e-9,
                          read_only=True)]
        if plant.dof == 2:
            masses.append(declare(self, "mass_carriage", plant.masses[1], "carriage mass m2 (kg)",
                                  low=1e-9, read_only=True))
        stiffness = declare(self, "stiffness", plant.stiffness, "coupling stiffness k (N/m)", low=0.0,
                            read_only=True)
        damping = declare(self, "damping", plant.damping, "coupling damping d (N s/m)", low=0.0,
                          read_only=True)
        names = interface.JOINTS[-plant.dof:]
        ground = [declare(self, f"ground_damping_{name}", value,
                          f"damper to the world on the {name} (N s/m)", low=0.0, read_only=True)
                  for name, value in zip(names, plant.ground_damping)]
        friction = [self._friction_from_parameters(name, law)
                    for name, law in zip(names, plant.friction)]
        return dataclasses.replace(plant, masses=tuple(masses), stiffness=stiffness, damping=damping,
                                   ground_damping=tuple(ground), friction=tuple(friction))

    def _friction_from_parameters(self, name: str, law: FrictionLaw | None) -> FrictionLaw | None:
        """The friction law of the contact on ``name`` with parameter overrides ``friction_<name>.*``."""
        if law is None:
            return None
        values = {field: declare(self, interface.friction_parameter(name, field), float(getattr(law, field)),
                                 f"{name} friction {field} (SI, see stage_sim/friction.py)",
                                 low=None if field == "ripple_phase" else 0.0, read_only=True)
                  for field in FRICTION_FIELDS}
        asperity = declare(self, interface.friction_parameter(name, "asperity_stiffness"),
                           float(law.asperity_stiffness or 0.0),
                           f"{name} micro-slip asperity stiffness (N/m), 0 = rigid contact", low=0.0,
                           read_only=True)
        return FrictionLaw(asperity_stiffness=asperity or None, **values)

    # -- publishing ------------------------------------------------------------------------
    def _publish_state(self) -> None:
        time = self.sample * self.sample_time
        state = self.stepper.state
        self._state_stamp = cdr.Stamp(*(
            interface.seconds_to_stamp_fields(time) if self.mode == "lockstep"
            else divmod(self.get_clock().now().nanoseconds, 1_000_000_000)))
        positions, velocities = state.positions, state.velocities
        if self.plant.dof == 1:
            positions, velocities = positions * 2, velocities * 2
        self.state_publisher.publish(self._state_writer.bytes(
            positions, velocities, (self.force, self._total_friction()), stamp=self._state_stamp))
        if self.mode == "lockstep":
            self.clock_publisher.publish(self._clock_writer.bytes(stamp=self._state_stamp))

    def _total_friction(self) -> float:
        """Sum of the friction forces of all contacts (N, resisting + motion), viscous included."""
        state = self.stepper.state
        return sum(force + self.plant.friction[j].viscous * state.velocities[j]
                   for j, force in zip(self.stepper.contact_indices, self.stepper.friction_forces))

    # -- callbacks -------------------------------------------------------------------------
    def _command_problem(self, message: cdr.WrenchStampedData) -> str:
        """Why a command cannot be applied, or an empty string."""
        if message.frame_id != COMMAND_FRAME:
            return f"frame_id={message.frame_id[:40]!r}: must be {COMMAND_FRAME!r}"
        return finite_problem("wrench.force.x", message.force[0]) or stamp_problem(message.stamp)

    def _on_command(self, raw: bytes) -> None:
        message = self.take(raw, cdr.read_wrench_stamped, self._command_problem, "command")
        if message is None:
            return
        force = message.force[0]
        if self.mode == "realtime":
            self._on_realtime_command(message, force)
            return
        if sample_index(message.stamp, self.sample_time) != self.sample:
            self.stale_commands += 1
            return
        if not self.moves.takes_command(self.sample):
            self.idle_commands += 1     # no move runs: nobody asked for this sample
            now = wall_time.monotonic()
            first = (self._idle_refusals[1] if self._idle_refusals is not None
                     and self._idle_refusals[0] == self.sample else now)
            self._idle_refusals = (self.sample, first, now)
            return
        if self.paused:
            self._pending_force = force
            return
        if self._recorder_lags():
            self._waiting_force = force
            return
        self._advance(force)

    def _waits_for_command(self) -> bool:
        """Lockstep: the current sample's command belongs to a move and nothing else holds the
        plant (a pause, a lagging recorder), so the controller should be sending it."""
        return (self.moves.takes_command(self.sample) and not self.paused
                and self._waiting_force is None and self._pending_force is None)

    def _recorder_lags(self) -> bool:
        """Lockstep with a recorder: it has not reported yet (it reports once it is matched with
        every publisher it records) or is too far behind, and not silent past recorder_timeout."""
        if not self.wait_for_recorder or (
                self._recorded_sample >= 0 and self.sample - self._recorded_sample <= self.recorder_window):
            return False   # the recorder has reported (it is matched with every publisher) and keeps up
        if self._recorder_heard is None:
            self._recorder_heard = wall_time.monotonic()   # never heard: the timeout runs from now
        if wall_time.monotonic() - self._recorder_heard <= self.recorder_timeout:
            return True
        if not self._recorder_given_up:
            self._recorder_given_up = True
            self.recorder_timeouts += 1
            self.get_logger().error(
                f"recorder silent for more than recorder_timeout={self.recorder_timeout:g} s: going "
                f"on without it from sample {self.sample}; the bag will miss samples")
        return False

    def _on_recorder_progress(self, message: Clock) -> None:
        if stamp_problem(message.clock):
            self.count_drop("recorder_progress", stamp_problem(message.clock))
            return
        self._recorded_sample = sample_index(message.clock, self.sample_time)
        self._recorder_heard = wall_time.monotonic()
        self._recorder_given_up = False
        self._release_waiting()

    def _on_goal(self, message: String) -> None:
        """A move starts: commands for it are applied from now on."""
        payload = _move_message(message)
        problem = payload if isinstance(payload, str) else self.moves.announced(payload, self.sample)
        if problem:
            self.count_drop("goal", problem)
            return
        self._progress_wall = wall_time.monotonic()

    def _on_result(self, message: String) -> None:
        """A move ended; its last command (the sample in ``end_time_s``) may still be on its way."""
        payload = _move_message(message)
        problem = payload if isinstance(payload, str) else self.moves.ended(payload, self.sample)
        if problem:
            self.count_drop("result", problem)

    def _check_stall(self) -> None:
        """Lockstep watchdog: a running move without progress for stall_timeout wall s."""
        stalled_s = wall_time.monotonic() - self._progress_wall
        if not self.paused and self._refused_for() > self.stall_timeout:
            stalled_s = self._refused_for()
            waits_for = (f"a move on move/goal: commands for sample {self.sample} arrive but no "
                         f"move runs (last: {self.moves.last_ended or 'none'})")
        elif self.paused or not self.moves.running or stalled_s <= self.stall_timeout:
            self._stall = ""
            return
        elif self._waiting_force is not None:
            waits_for = (f"the recorder (recorded up to sample {self._recorded_sample}, "
                         f"plant at sample {self.sample})")
        else:
            waits_for = f"the command of sample {self.sample}"
        onset = not self._stall
        self._stall = f"stalled for {stalled_s:.1f} s: waiting for {waits_for}"
        if onset:
            self.get_logger().error(self._stall)
            self._publish_diagnostics()

    def _refused_for(self) -> float:
        """Wall seconds for which commands of the current sample keep being refused as idle
        (the controller re-sends its answer while the plant waits: a move it runs is unknown here)."""
        if self._idle_refusals is None or self._idle_refusals[0] != self.sample:
            return 0.0
        now = wall_time.monotonic()
        if now - self._idle_refusals[2] > 3 * RESEND_PERIOD_S:
            return 0.0   # no longer asked: time stands still between moves
        return now - self._idle_refusals[1]

    def _release_waiting(self) -> None:
        """The command held for a lagging recorder, once it caught up (not while paused)."""
        if self._waiting_force is not None and not self.paused and not self._recorder_lags():
            force, self._waiting_force = self._waiting_force, None
            self._advance(force)

    def _on_resend_timer(self) -> None:
        """Re-send the state while the plant waits for its command or for the recorder: a
        recorder that matched late still gets this sample.  Not once a pause holds the sample's
        command: the controller would take the sample again, and a goal waiting for its first
        sample would start on one whose command is already held."""
        if self._waiting_force is not None:
            self._release_waiting()  # the recorder may have caught up, or gone silent
            if self._waiting_force is not None:
                self._publish_state()
        elif self._pending_force is None:
            self._publish_state()

    def _advance(self, force: float) -> None:
        self.force = force
        self.stepper.advance(force, self.substeps)
        self._stop_at_travel_ends()
        self.sample += 1
        self._progress_wall = wall_time.monotonic()
        self._publish_state()

    def _stop_at_travel_ends(self) -> None:
        state = self.stepper.state
        positions, velocities, hit = clamp_to_travel(state.positions, state.velocities, *self.travel)
        if hit:
            self.stepper.reset(positions, velocities)
            self.end_stop_hits += 1
            self.count_drop("end_stop", f"sample {self.sample}: a mass hit an end-stop of the "
                            f"travel [{self.travel[0]:g}, {self.travel[1]:g}] m")

    # -- realtime ------------------------------------------------------------------------
    def _start_realtime(self) -> None:
        """Realtime parameters, loop statistics and the tick timer."""
        # one source is left: a thread that woke the events executor with create_task deadlocked
        # it (nodes/in_process.py); the parameter stays so that a request for it is refused by name
        self.tick_source = declare(
            self, "tick_source", "timer",
            "realtime tick source: timer (an rclpy steady-clock timer; the thread source of "
            "earlier versions is withdrawn)", read_only=True, choices=("timer",))
        self.command_timeout_samples = declare(
            self, "command_timeout_samples", DEFAULT_COMMAND_TIMEOUT_SAMPLES,
            "realtime watchdog: after this many sample periods without a command the plant applies "
            "0 N until commands come back", low=1, high=100000, read_only=True)
        self.loop = LoopStatistics()
        self.schedule = TickSchedule(self.sample_time, LATE_TICK_FRACTION)
        self.watchdog_trips = 0
        self.skipped_periods = 0
        self.late_ticks = 0
        self._silent_ticks = 0
        self._commands_heard = False
        self.use_realtime_settings()
        # a thread waiting for the GIL gets it within a fraction of a period, not the 5 ms default
        sys.setswitchinterval(min(sys.getswitchinterval(), self.sample_time * SWITCH_INTERVAL_PERIODS))
        self._tick_timer = self.create_timer(self.sample_time, self.guard(self._realtime_tick, "realtime_tick"),
                                             clock=_wall_clock())

    def _on_realtime_command(self, message: cdr.WrenchStampedData, force: float) -> None:
        """Latest finite command, held from the next tick on; one that answers a state older than
        the last one published is stale (it is applied all the same)."""
        if force != force or abs(force) == float("inf"):
            return
        answered = message.stamp.sec * 1_000_000_000 + message.stamp.nanosec
        state = self._state_stamp
        if answered < state.sec * 1_000_000_000 + state.nanosec:
            self.stale_commands += 1  # the plant ticked again before this answer came: late
        if self._silent_ticks >= self.command_timeout_samples:
            self.get_logger().info(f"commands back after {self._silent_ticks} silent sample periods")
        if not self._commands_heard:  # the loop statistics count from the first command on
            self.loop = LoopStatistics()
            self.missed_commands = self.stale_commands = self.skipped_periods = self.late_ticks = 0
        self.force = force
        self._command_fresh = True
        self._commands_heard = True
        self._silent_ticks = 0

    def _realtime_tick(self) -> None:
        """One sample with the held command; the watchdog turns a silence into 0 N."""
        if self.paused:
            self.loop.restart_period()
            self.schedule.forget()
            return
        now = wall_time.monotonic()
        period = self.loop.tick(now)
        if period is not None:  # a tick this late stands for the ticks that did not happen
            self.skipped_periods += max(0, round(period / self.sample_time) - 1)
        if self.schedule.on_tick(now):  # late: the next tick comes a whole period after this one
            self.late_ticks += 1
            self._tick_timer.reset()
        if not self._command_fresh and self._commands_heard:
            self.missed_commands += 1
            self._silent_ticks += 1
            if self._silent_ticks == self.command_timeout_samples:
                self.watchdog_trips += 1
                self.force = 0.0
                self.get_logger().warn(
                    f"no command for {self._silent_ticks} sample periods "
                    f"(command_timeout_samples): applying 0 N until commands come back")
        self._command_fresh = False
        self._advance(self.force)

    def _publish_diagnostics(self) -> None:
        """Sample count, refused commands, end-stop hits; a stall or a lost recorder is ERROR;
        in realtime the loop statistics and the command watchdog."""
        level, message = DiagnosticStatus.OK, "paused" if self.paused else self.mode
        if self.missed_commands or self.end_stop_hits:
            level = DiagnosticStatus.WARN
        values = [("sample", self.sample), ("missed_commands", self.missed_commands),
                  ("stale_commands", self.stale_commands), ("idle_commands", self.idle_commands),
                  ("end_stop_hits", self.end_stop_hits), ("recorder_timeouts", self.recorder_timeouts)]
        if self.mode == "realtime":
            watchdog_active = self._silent_ticks >= self.command_timeout_samples
            values += self.loop.values(self.missed_commands, self.stale_commands)
            values += [("skipped_periods", self.skipped_periods), ("late_ticks", self.late_ticks),
                       ("tick_source", self.tick_source),
                       ("command_timeout_samples", self.command_timeout_samples),
                       ("watchdog_trips", self.watchdog_trips), ("watchdog_active", watchdog_active)]
            values += self.scheduling_values()
            level = DiagnosticStatus.WARN if self.end_stop_hits or self.scheduling_problem \
                else DiagnosticStatus.OK
            if self.scheduling_problem:
                message = self.scheduling_problem
            if watchdog_active:
                level = DiagnosticStatus.WARN
                message = f"no command for {self._silent_ticks} sample periods: applying 0 N"
            elif self.missed_commands > LOOP_WARN_FRACTION * max(self.loop.samples, 1):
                level = DiagnosticStatus.WARN
                message = (f"realtime: {self.missed_commands} of {self.loop.samples} "
                           "samples without a new command: the machine does not keep up")
        if self.mode == "lockstep":
            clocks = self.count_publishers(self.clock_publisher.topic_name)
            values.append(("clock_publishers", clocks))
            if clocks > 1:
                level, message = DiagnosticStatus.WARN, self._second_clock_warning(clocks)
        values += self.sources.values()
        if self.sources.problem():
            level, message = DiagnosticStatus.ERROR, (
                f"dropping move inputs not from the stage's controller: {self.sources.problem()}")
        if self._recorder_given_up:
            level, message = DiagnosticStatus.ERROR, (
                f"recorder silent for more than {self.recorder_timeout:g} s: running on without it")
        if self._stall:
            level, message = DiagnosticStatus.ERROR, self._stall
        self.diagnostics_publisher.publish(
            diagnostic_array(self, level, message, values, "stage_sim"))

    def _second_clock_warning(self, clocks: int) -> str:
        """Say once in the log (and on every status) that another plant publishes the clock."""
        text = (f"{clocks} publishers on {self.clock_publisher.topic_name}: another "
                "simulated stage in this domain; give each stage its own clock "
                "(-r /clock:=<namespace>/clock on its plant and recorder, msg_docs/ros2_cli.md)")
        if not self._clock_warned:
            self._clock_warned = True
            self.get_logger().warn(text)
        return text

    def _on_reset(self, request, response):
        self.stepper.reset([self.initial_position] * self.plant.dof)
        self.force = 0.0
        response.success = True
        response.message = f"plant reset to {self.initial_position:g} m at rest; time goes on"
        self._publish_state()
        return response

    def _on_pause(self, request, response):
        self.paused = bool(request.data)
        response.success = True
        response.message = "paused" if self.paused else "running"
        if self.paused and self.mode == "lockstep":   # the state it holds, to the sample
            response.message += f" at stage time {self.sample * self.sample_time:.9f} s"
        if not self.paused and self._pending_force is not None:
            force, self._pending_force = self._pending_force, None
            self._advance(force)
        return response


def _move_message(message: String) -> dict | str:
    """The JSON object of a goal or result message, or why not."""
    try:
        payload = json.loads(message.data)
    except (ValueError, RecursionError) as error:
        return f"not JSON: {error}"
    if not isinstance(payload, dict):
        return "not a JSON object"
    return payload


def _wall_clock():
    from rclpy.clock import Clock as RosClock, ClockType
    return RosClock(clock_type=ClockType.STEADY_TIME)


def _plant_description(plant: PlantModel) -> dict:
    """JSON-ready description of the plant for RUN_CONFIG."""
    return {"name": plant.name, "masses": list(plant.masses), "stiffness": plant.stiffness,
            "damping": plant.damping, "ground_damping": list(plant.ground_damping),
            "friction": [dataclasses.asdict(law) if law else None for law in plant.friction]}


def main(args=None) -> None:
    """Console script ``plant_node`` (localhost-only discovery unless the environment says otherwise)."""
    spin_node(PlantNode, args)


if __name__ == "__main__":
    main()
