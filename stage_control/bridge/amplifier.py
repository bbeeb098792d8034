"""Motor force <-> amplifier command voltage of the spindle drive (Sec. 2.2.1).

The controller computes a transformed motor force ``u`` (N, on the equivalent
mass m1).  The amplifier, in torque (current) mode, turns a command voltage into
a motor current ``I = g_m V``; the motor gives the torque ``K_T I`` and the spindle
turns it into the force ``u = K_T I / i``.  Hence (the thesis' conversion)

    V = u i / (g_m K_T),        u = V g_m K_T / i

with ``i`` the spindle ratio in m/rad (carriage travel per radian of spindle
rotation), ``g_m`` in A/V and ``K_T`` in N m/A.  The thesis gives no numbers; the
defaults are documented in ``msg_docs/bridge.md``:

* ``i = 0.5 mm / (2 pi rad) = 7.958e-5 m/rad``: one spindle turn moves the
  carriage by 0.5 mm (App. D.1: 8 turns cover 4 mm);
* ``K_T = 0.0235 N m/A``: the order of a Maxon RE25 winding (the motor of
  Sec. 2.1); take the value of the actual motor's data sheet;
* ``g_m = 1 A/V``: a chosen current amplifier gain;
* ``voltage_limit = 10 V``: the usual +-10 V range of an analogue command input.

With these, 1 V is about 295 N and the +-10 V range about +-2950 N: far more
than the nano stage's actuator is rated for (its ``force_limit``, 188.5 N: a motor
torque of 15 mN m through the spindle, ``stage_sim/presets.py``).  So the bridge
clamps the command to ``force_limit`` before it converts (0.64 V with these
defaults): the voltage range only narrows the ceiling further, never widens it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

DEFAULT_SPINDLE_RATIO = 0.5e-3 / (2.0 * math.pi)   # m/rad
DEFAULT_AMPLIFIER_GAIN = 1.0                       # A/V
DEFAULT_TORQUE_CONSTANT = 0.0235                   # N m/A
DEFAULT_VOLTAGE_LIMIT = 10.0                       # V


@dataclass(frozen=True)
class AmplifierGains:
    """Spindle ratio ``i`` (m/rad), amplifier gain ``g_m`` (A/V), motor gain ``K_T`` (N m/A),
    command range ``+-voltage_limit`` (V), the stage's force ceiling ``+-force_limit`` (N)."""

    spindle_ratio: float = DEFAULT_SPINDLE_RATIO
    amplifier_gain: float = DEFAULT_AMPLIFIER_GAIN
    torque_constant: float = DEFAULT_TORQUE_CONSTANT
    voltage_limit: float = DEFAULT_VOLTAGE_LIMIT
    force_limit: float = math.inf

    def __post_init__(self) -> None:
        problems = self.problems()
        if problems:
            raise ValueError("; ".join(problems))

    def problems(self) -> list[str]:
        """Every field outside its allowed range (finite, > 0; force_limit may be inf)."""
        units = {"spindle_ratio": "m/rad", "amplifier_gain": "A/V", "torque_constant": "N m/A",
                 "voltage_limit": "V", "force_limit": "N"}
        return [f"{name}={getattr(self, name)!r}: must be finite and > 0 {unit}"
                for name, unit in units.items()
                if not (isinstance(getattr(self, name), (int, float))
                        and (math.isfinite(getattr(self, name))
                             or (name == "force_limit" and getattr(self, name) == math.inf))
                        and getattr(self, name) > 0.0)]

    @cached_property
    def command_limit(self) -> float:
        """The largest command voltage sent (V): the range, narrowed to the force ceiling."""
        return min(self.voltage_limit, self.force_limit / self.newtons_per_volt)

    @cached_property
    def newtons_per_volt(self) -> float:
        """Force per command volt, g_m K_T / i (N/V)."""
        return self.amplifier_gain * self.torque_constant / self.spindle_ratio

    def voltage(self, force: float) -> tuple[float, bool]:
        """Command voltage for ``force`` (N), clamped to :attr:`command_limit`: ``(V, clamped)``.

        A non-finite force gives 0 V (the safe output) and counts as clamped.
        """
        if not math.isfinite(force):
            return 0.0, True
        volts = force / self.newtons_per_volt
        limit = self.command_limit
        limited = min(max(volts, -limit), limit)
        return limited, limited != volts

    def force(self, volts: float) -> tuple[float, bool]:
        """Force (N) the amplifier and motor make from ``volts``, clamped to the range first."""
        if not math.isfinite(volts):
            return 0.0, True
        limited = min(max(volts, -self.voltage_limit), self.voltage_limit)
        return limited * self.newtons_per_volt, limited != volts
