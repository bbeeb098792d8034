"""Controller configuration: every gain and switch, with its unit and allowed range.

Gains are kept in the 1-DOF form of (3.7): ``u = -kp e - kd e' + i`` with the
integral term ``i`` (N) integrating ``-ki e``.  The 2-DOF chapter writes the
same controller with an overall gain (4.3); :func:`gains_from_overall` converts
``Kc, Td, Ti`` to ``kp = Kc``, ``kd = Kc Td``, ``ki = Kc / Ti`` (with
``Ti = 1/15 s`` the integral gain is ``15 Kc``, which is what reproduces the
stability ranges of App. F).

:meth:`ControllerConfig.problems` names every field outside its range, so a
node can refuse a request and a CLI can exit with a clear message before any
controller is built.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

STRATEGIES = ("pd", "pid", "reset_pid", "switched", "damped_reset", "ic_pid", "presliding_reset")
ANTIWINDUP = ("none", "clamping", "back_calculation", "conditional_integration")
INTERNAL_FORCE_SOURCES = ("acceleration", "model")


def gains_from_overall(kc: float, td: float, ti: float) -> tuple[float, float, float]:
    """``(kp, ki, kd)`` from the overall gain form (4.3): ``Kc``, ``Td`` (s), ``Ti`` (s)."""
    return kc, kc / ti, kc * td


@dataclass(frozen=True)
class FieldRange:
    """Allowed values of a numeric field: ``low`` (exclusive if ``open_low``) to ``high`` (unit).

    Every bound is finite.  ``unlimited`` fields also accept ``inf`` for "no limit".
    The upper bounds keep every product a controller forms finite: with errors
    below the travel (metres) and velocities below 1e7 m/s, the terms stay far
    below the largest float.
    """

    low: float
    high: float
    unit: str
    open_low: bool = False
    unlimited: bool = False
    integer: bool = False

    def contains(self, value) -> bool:
        """True if ``value`` is allowed."""
        if isinstance(value, bool) or not isinstance(value, int if self.integer else (int, float)):
            return False
        if self.unlimited and value == math.inf:
            return True
        above = value > self.low if self.open_low else value >= self.low
        return math.isfinite(value) and above and value <= self.high

    def text(self) -> str:
        """The range as a refusal states it, e.g. ``(0, 1e+12] N/m``."""
        kind = "integer in " if self.integer else ""
        extra = " (or inf for no limit)" if self.unlimited else ""
        return (f"{kind}{'(' if self.open_low else '['}{self.low:g}, {self.high:g}] "
                f"{self.unit}{extra}").replace(" ]", "]").strip()


#: the numeric fields of :class:`ControllerConfig` and their allowed ranges
RANGES = {
    "kp": FieldRange(0.0, 1.0e12, "N/m", open_low=True),
    "ki": FieldRange(0.0, 1.0e15, "N/(m s)"),
    "kd": FieldRange(0.0, 1.0e9, "N s/m"),
    "kd_motor": FieldRange(0.0, 1.0e9, "N s/m"),
    "alpha": FieldRange(0.0, 1.0, ""),
    "eta1": FieldRange(0.0, 1.0e15, "N/s"),
    "eta2": FieldRange(0.0, 1.0e9, "N"),
    "pd_kp": FieldRange(0.0, 1.0e12, "N/m"),
    "pd_kd": FieldRange(0.0, 1.0e9, "N s/m"),
    "friction_level": FieldRange(0.0, 1.0e9, "N"),
    "basin_error": FieldRange(0.0, 1.0e3, "m"),
    "basin_gain": FieldRange(1.0, 1.0e3, ""),
    "presliding_stiffness": FieldRange(0.0, 1.0e13, "N/m"),
    "presliding_elements": FieldRange(1, 8, "elements", integer=True),
    "presliding_level_pos": FieldRange(0.0, 1.0e9, "N"),
    "presliding_level_neg": FieldRange(0.0, 1.0e9, "N"),
    "presliding_damping_ratio": FieldRange(0.0, 10.0, ""),
    "switch_hold_time": FieldRange(0.0, 10.0, "s", open_low=True),
    "switch_force_tolerance": FieldRange(0.0, 1.0e9, "N"),
    "motor_mass": FieldRange(0.0, 1.0e6, "kg"),
    "coupling_stiffness": FieldRange(0.0, 1.0e12, "N/m"),
    "coupling_damping": FieldRange(0.0, 1.0e9, "N s/m"),
    "output_limit": FieldRange(0.0, 1.0e9, "N", open_low=True, unlimited=True),
    "integral_limit": FieldRange(0.0, 1.0e9, "N", open_low=True, unlimited=True),
    "tracking_time": FieldRange(0.0, 1.0e3, "s", open_low=True),
    "velocity_window": FieldRange(1, 1000, "samples", integer=True),
    "stick_time": FieldRange(0.0, 10.0, "s"),
    "derivative_filter_time": FieldRange(0.0, 10.0, "s"),
    "plant_mass": FieldRange(0.0, 1.0e6, "kg"),
}


@dataclass(frozen=True)
class ControllerConfig:
    """All controller settings; SI units (N, m, s).

    Strategy gains:
      kp (N/m), ki (N/(m s)), kd (N s/m) act on the load error ``e = x_load - r``;
      kd_motor (N s/m) is the extra motor-velocity damping of damped reset (4.21),
      ``Td1 Kc`` in the thesis.
    Reset (3.10e, 3.13b): alpha in [0, 1], eta1 (N/s) bounds ``|zeta| = |ki e|``,
      eta2 (N) bounds ``|phi|``.
    Switched (4.20): the PD phase uses pd_kp, pd_kd; the switch needs
      friction_level (N, the ``F_s`` of 4.20c) and the internal force from the
      motor acceleration (``u - m1 x1''``, needs motor_mass) or from the
      coupling model (``k (x2 - x1) + d (x2' - x1')``); d/dt F_int = 0 (4.20b) also
      holds on a plateau, |F_int| within switch_force_tolerance (N) for
      switch_hold_time (s) in stick with the reference at rest.
    Initial-condition-aware PID (ic_pid, Sec. 5.2): PID with kp, ki, kd until the
      carriage is stuck with |e| <= basin_error (m, the switching surface from a basin
      sweep of the high gain), then basin_gain times kp, ki, kd.
    Presliding feedforward (presliding_reset, Sec. 5.2): reset PID whose jump adds
      the force a Maxwell-slip model of the contact needs to move the stuck carriage
      onto the target; the model is presliding_stiffness (N/m, total), presliding_elements
      (1-8, Iwan shares) and the levels presliding_level_pos / presliding_level_neg (N),
      as stage-identify presliding fits them; presliding_damping_ratio (of the motor side
      on the contact; 1 or more: no ringing) keeps the jump small enough that the
      contact's ringing after it stays within the level the other way.
    Output: output_limit (N) with an anti-windup strategy; integral_limit (N)
      clamps the integral term separately; tracking_time (s) for back-calculation.
    Signals: velocity_window (samples) of the encoder difference; the D term
      may be low-pass filtered with derivative_filter_time (s); the stick test
      of the reset strategies reads zero velocity once the carriage encoder has
      not counted for stick_time (s, at least one sample).
    plant_mass (kg, 0 = unknown) enables the check of Assumption 1.
    """

    strategy: str = "pid"
    kp: float = 18.0
    ki: float = 40.0
    kd: float = 2.5
    kd_motor: float = 0.0
    alpha: float = 1.0
    eta1: float = 1.0e-8
    eta2: float = 0.1
    pd_kp: float = 0.0
    pd_kd: float = 0.0
    friction_level: float = 0.0
    basin_error: float = 0.0
    basin_gain: float = 1.0
    presliding_stiffness: float = 0.0
    presliding_elements: int = 1
    presliding_level_pos: float = 0.0
    presliding_level_neg: float = 0.0
    presliding_damping_ratio: float = 1.0
    switch_hold_time: float = 0.02
    switch_force_tolerance: float = 1.0e-3
    internal_force_source: str = "acceleration"
    motor_mass: float = 0.0
    coupling_stiffness: float = 0.0
    coupling_damping: float = 0.0
    output_limit: float = math.inf
    antiwindup: str = "none"
    integral_limit: float = math.inf
    tracking_time: float = 0.1
    velocity_window: int = 1
    stick_time: float = 1.0e-3
    derivative_filter_time: float = 0.0
    plant_mass: float = 0.0

    def with_changes(self, **changes) -> "ControllerConfig":
        """A copy with some fields changed (unknown names raise ``TypeError``)."""
        return replace(self, **changes)

    def as_dict(self) -> dict:
        """Plain dictionary of all fields."""
        return asdict(self)

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """Names of all configuration fields."""
        return tuple(f.name for f in fields(cls))

    @property
    def has_integrator(self) -> bool:
        """False only for plain PD."""
        return self.strategy != "pd"

    @property
    def needs_motor_encoder(self) -> bool:
        """Strategies that read the motor-side encoder."""
        return self.strategy == "damped_reset" or self.strategy == "switched"

    def problems(self) -> list[str]:
        """Every field outside its allowed range (:data:`RANGES`), each naming field and range."""
        out: list[str] = []

        def check(name: str, ok: bool, allowed: str) -> None:
            if not ok:
                out.append(f"{name}={getattr(self, name)!r} is outside the allowed range: {allowed}")

        check("strategy", self.strategy in STRATEGIES, "one of " + ", ".join(STRATEGIES))
        check("antiwindup", self.antiwindup in ANTIWINDUP, "one of " + ", ".join(ANTIWINDUP))
        check("internal_force_source", self.internal_force_source in INTERNAL_FORCE_SOURCES,
              "one of " + ", ".join(INTERNAL_FORCE_SOURCES))
        for name, field_range in RANGES.items():
            value = getattr(self, name)
            check(name, field_range.contains(value), field_range.text())
        if out:
            return out  # the rules below compare fields that must be in range first
        if self.strategy != "pd":
            check("ki", self.ki > 0.0, f"> 0 N/(m s) for strategy {self.strategy}")
        if self.strategy == "switched":
            check("pd_kp", self.pd_kp > 0.0, "> 0 N/m for strategy switched")
            check("friction_level", self.friction_level > 0.0,
                  "> 0 N for strategy switched (the F_s of switching condition 4.20c)")
            if self.internal_force_source == "acceleration":
                check("motor_mass", self.motor_mass > 0.0,
                      "> 0 kg when internal_force_source is acceleration")
            else:
                check("coupling_stiffness", self.coupling_stiffness > 0.0,
                      "> 0 N/m when internal_force_source is model")
        if self.strategy == "ic_pid":
            check("basin_error", self.basin_error > 0.0,
                  "> 0 m for strategy ic_pid (the switching surface |e| <= basin_error)")
        if self.strategy == "presliding_reset":
            for name, unit in (("presliding_stiffness", "N/m"), ("presliding_level_pos", "N"),
                               ("presliding_level_neg", "N")):
                check(name, getattr(self, name) > 0.0,
                      f"> 0 {unit} for strategy presliding_reset (the identified presliding model)")
        if not out and self.plant_mass > 0.0 and self.has_integrator:
            # scaling kp, ki, kd by basin_gain (ic_pid) scales kp kd / m by its square: the low gain decides
            bound = self.kp * self.kd / self.plant_mass
            if not bound > self.ki:
                out.append(
                    f"ki={self.ki!r} violates Assumption 1 (kp kd / m > ki): with kp={self.kp!r}, "
                    f"kd={self.kd!r}, plant_mass={self.plant_mass!r} ki must be < {bound:.6g} N/(m s)")
        return out

    def warnings(self) -> list[str]:
        """Settings that are allowed but probably not what the user wants."""
        out = []
        resets = self.strategy in ("reset_pid", "damped_reset", "presliding_reset")
        if resets and self.friction_level > 0.0 and self.eta2 >= self.friction_level:
            out.append(
                f"eta2={self.eta2!r} N is not below friction_level={self.friction_level!r} N: "
                "in stick |phi| <= F_s, so the jump set condition |phi| >= eta2 can never hold "
                "and no reset will fire")
        return out
