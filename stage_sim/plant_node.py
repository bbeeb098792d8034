"""Plant simulator node: a preset plant under Moreau time-stepping, driven by force commands.

Wiring only; the physics is :class:`stage_sim.integrator.MoreauStepper`.

* ``lockstep`` (default): message-driven and deterministic.  The node publishes
  the state of sample ``k`` (and ``/clock``), then waits for the command stamped
  ``k``; only that command advances the plant by one sample.  While no command
  comes (no move active) simulated time stands still.  The state is re-sent
  every 0.2 s of wall time while waiting, so late joiners catch up.
* With ``wait_for_recorder`` (set by the bring-up when it records) a lockstep
  plant also waits while the recorder is more than ``recorder_window`` samples
  behind (``recorder/progress``), so a loaded machine slows the run down instead
  of dropping samples from the bag; after 2 s of recorder silence it goes on.
* ``realtime``: a wall-clock timer advances one sample per tick with the latest
  command held (zero-order hold); ticks without a new command are counted.

See msg_docs/ for every topic, service and parameter.
"""
from __future__ import annotations

import dataclasses
import time as wall_time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import WrenchStamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool, Trigger

from stage_control import interface
from stage_control.ros_common import (
    StageNode, declare, publish_run_config, sample_index, spin_node, stamp)
from stage_sim.friction import FrictionLaw
from stage_sim.integrator import MoreauStepper
from stage_sim.plant import PlantModel
from stage_sim.presets import PRESETS, get_preset

RESEND_PERIOD_S = 0.2
RECORDER_SILENCE_S = 2.0

#: friction fields that can be overridden by parameters ``friction_<motor|carriage>.<field>``
FRICTION_FIELDS = ("static_pos", "static_neg", "coulomb_pos", "coulomb_neg", "viscous",
                   "stribeck_shape", "ripple_amplitude", "ripple_period", "ripple_phase",
                   "asperity_damping")


class PlantNode(StageNode):
    """Publishes the true state; applies force commands (see module docstring)."""

    def __init__(self) -> None:
        super().__init__(interface.PLANT_NODE)
        preset_name = declare(self, "preset", "nano_stage", "preset plant: " + ", ".join(PRESETS),
                              read_only=True)
        preset = get_preset(preset_name)
        self.mode = declare(self, "mode", "lockstep", "lockstep or realtime", read_only=True)
        if self.mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode={self.mode!r}: allowed values are lockstep, realtime")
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
        self.plant = self._plant_from_parameters(preset.plant)
        self.stepper = MoreauStepper(self.plant, self.sample_time / substeps)
        self.substeps = substeps
        self.initial_position = initial
        self.stepper.reset([initial] * self.plant.dof)
        self.sample = 0
        self.force = 0.0
        self.paused = False
        self.missed_commands = 0
        self.stale_commands = 0
        self._command_fresh = False
        self._pending_force: float | None = None
        self._recorded_sample = -1
        self._recorder_heard = wall_time.monotonic()
        self._waiting_force: float | None = None
        qos = interface.stream_qos()
        self._state_message = JointState(name=list(interface.JOINTS))
        self._clock_message = Clock()
        self.state_publisher = self.create_publisher(JointState, interface.TRUE_STATE, qos)
        self.clock_publisher = self.create_publisher(Clock, interface.CLOCK, qos)
        self.create_subscription(WrenchStamped, interface.COMMAND, self._on_command, qos)
        self.create_service(Trigger, interface.PLANT_RESET, self._on_reset)
        self.create_service(SetBool, interface.PLANT_PAUSE, self._on_pause)
        if self.wait_for_recorder and self.mode == "lockstep":
            self.create_subscription(Clock, interface.RECORDER_PROGRESS, self._on_recorder_progress, 10)
        self._config_publisher = publish_run_config(self, {"plant": _plant_description(self.plant)})
        self.diagnostics_publisher = self.create_publisher(DiagnosticArray, interface.DIAGNOSTICS, 10)
        self.create_timer(1.0, self._publish_diagnostics, clock=_wall_clock())
        if self.mode == "lockstep":
            self.create_timer(RESEND_PERIOD_S, self._on_resend_timer, clock=_wall_clock())
        else:
            self.create_timer(self.sample_time, self._realtime_tick)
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
        prefix = f"friction_{name}."
        values = {field: declare(self, prefix + field, float(getattr(law, field)),
                                 f"{name} friction {field} (SI, see stage_sim/friction.py)",
                                 low=None if field == "ripple_phase" else 0.0, read_only=True)
                  for field in FRICTION_FIELDS}
        asperity = declare(self, prefix + "asperity_stiffness", float(law.asperity_stiffness or 0.0),
                           f"{name} micro-slip asperity stiffness (N/m), 0 = rigid contact", low=0.0,
                           read_only=True)
        return FrictionLaw(asperity_stiffness=asperity or None, **values)

    # -- publishing ------------------------------------------------------------------------
    def _publish_state(self) -> None:
        time = self.sample * self.sample_time
        state = self.stepper.state
        header_stamp = stamp(time) if self.mode == "lockstep" else self.get_clock().now().to_msg()
        message = self._state_message  # reused: publish() serialises it at once
        message.header.stamp = header_stamp
        positions, velocities = state.positions, state.velocities
        if self.plant.dof == 1:
            positions, velocities = positions * 2, velocities * 2
        message.position = [float(x) for x in positions]
        message.velocity = [float(v) for v in velocities]
        message.effort = [float(self.force), float(self._total_friction())]
        self.state_publisher.publish(message)
        if self.mode == "lockstep":
            self._clock_message.clock = header_stamp
            self.clock_publisher.publish(self._clock_message)

    def _total_friction(self) -> float:
        """Sum of the friction forces of all contacts (N, resisting + motion), viscous included."""
        state = self.stepper.state
        return sum(force + self.plant.friction[j].viscous * state.velocities[j]
                   for j, force in zip(self.stepper.contact_indices, self.stepper.friction_forces))

    # -- callbacks -------------------------------------------------------------------------
    def _on_command(self, message: WrenchStamped) -> None:
        force = float(message.wrench.force.x)
        if self.mode == "realtime":
            if force == force and abs(force) != float("inf"):
                self.force = force
                self._command_fresh = True
            return
        if sample_index(message.header.stamp, self.sample_time) != self.sample:
            self.stale_commands += 1
            return
        if force != force or abs(force) == float("inf"):
            force = 0.0  # a non-finite command is never applied: the safe force is zero
        if self.paused:
            self._pending_force = force
            return
        if self._recorder_lags():
            self._waiting_force = force
            return
        self._advance(force)

    def _recorder_lags(self) -> bool:
        """Lockstep with a recorder: it is too far behind and was heard from recently."""
        if not self.wait_for_recorder:
            return False
        silent = wall_time.monotonic() - self._recorder_heard > RECORDER_SILENCE_S
        return not silent and self.sample - self._recorded_sample > self.recorder_window

    def _on_recorder_progress(self, message: Clock) -> None:
        self._recorded_sample = sample_index(message.clock, self.sample_time)
        self._recorder_heard = wall_time.monotonic()
        self._release_waiting()

    def _release_waiting(self) -> None:
        if self._waiting_force is not None and not self._recorder_lags():
            force, self._waiting_force = self._waiting_force, None
            self._advance(force)

    def _on_resend_timer(self) -> None:
        if self._waiting_force is not None:
            self._release_waiting()  # the recorder may have gone silent
        else:
            self._publish_state()

    def _advance(self, force: float) -> None:
        self.force = force
        self.stepper.advance(force, self.substeps)
        self.sample += 1
        self._publish_state()

    def _realtime_tick(self) -> None:
        if self.paused:
            return
        if not self._command_fresh:
            self.missed_commands += 1
        self._command_fresh = False
        self._advance(self.force)

    def _publish_diagnostics(self) -> None:
        """Sample count and the commands that were missing (realtime) or stale (lockstep)."""
        status = DiagnosticStatus(name=self.get_fully_qualified_name(), hardware_id="stage_sim",
                                  level=DiagnosticStatus.OK,
                                  message="paused" if self.paused else self.mode)
        if self.missed_commands:
            status.level = DiagnosticStatus.WARN
        status.values = [KeyValue(key=k, value=str(v)) for k, v in (
            ("sample", self.sample), ("missed_commands", self.missed_commands),
            ("stale_commands", self.stale_commands))]
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self.diagnostics_publisher.publish(array)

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
        if not self.paused and self._pending_force is not None:
            force, self._pending_force = self._pending_force, None
            self._advance(force)
        return response


def _wall_clock():
    from rclpy.clock import Clock as RosClock, ClockType
    return RosClock(clock_type=ClockType.STEADY_TIME)


def _plant_description(plant: PlantModel) -> dict:
    """JSON-ready description of the plant for RUN_CONFIG."""
    return {"name": plant.name, "masses": list(plant.masses), "stiffness": plant.stiffness,
            "damping": plant.damping, "ground_damping": list(plant.ground_damping),
            "friction": [dataclasses.asdict(law) if law else None for law in plant.friction]}


def main(args=None) -> None:
    """Console script ``plant_node``."""
    spin_node(PlantNode, args)


if __name__ == "__main__":
    main()
