"""Identification experiments as the controller node runs them (Sec. 2.3, 2.5), pure numerics.

An experiment is started like a move: the request sets ``setpoint`` together
with ``experiment`` and its settings.  The stage then goes from where it is
(``start``) towards the setpoint:

* ``constant_velocity``: the reference moves at ``experiment_velocity`` (m/s)
  and stops at the setpoint; the controller tracks it (Sec. 2.5.2, and the
  0.1 mm/s carrier of Sec. 2.3.1);
* ``noise`` / ``multisine``: the same reference with the excitation ``d_s``
  (N) added to the controller output (Fig. 2.4), band-limited noise or a
  multisine of period ``multisine_period`` (s) (:mod:`.excitation`);
* ``force_ramp``: open loop, the force rises at ``ramp_rate`` (N/s) towards
  the setpoint's side until the carriage has covered the distance to the
  setpoint or the force reaches ``ramp_force_max`` (N) (breakaway, Sec. 2.5.1);
* ``force_reset``: the same ramp, and once the carriage has covered the
  distance (a gross slip, which leaves every presliding element at its bound
  whatever came before) the force falls to ``reset_held_fraction`` of the
  force it slid at, is held for ``reset_dwell`` (s), and is then reset to
  ``-reset_alpha`` times the held force for another ``reset_dwell``: the
  elastic jump upon a reset of (3.10) (Fig. 3.10) in open loop; ``reset_alpha``
  -1 keeps the held force for both dwells, a hold whose creep
  ``stage-identify creep`` measures.  If the
  carriage moves the distance once more after the slip (a reset beyond the
  other direction's level), the experiment ends there (``broke_loose``).

:func:`plan` checks the settings against the sample time, the force limit and
the travel and raises ``ValueError`` naming the field; the node only samples
the returned :class:`Experiment`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stage_control.controllers.pid import ReferenceSample
from stage_control.identification import excitation

EXPERIMENTS = ("none", "noise", "multisine", "constant_velocity", "force_ramp", "force_reset")
#: the experiments that command the force open loop (the controller only watches)
OPEN_LOOP = ("force_ramp", "force_reset")
#: settings of an experiment with their units and (low, high] ranges, checked by :func:`settings_problems`;
#: a fourth entry True closes the range at low: [low, high]
SETTINGS = {
    "excitation_rms": ("N", 0.0, 1.0e4),
    "excitation_band_low": ("Hz", 0.0, 1.0e6),
    "excitation_band_high": ("Hz", 0.0, 1.0e6),
    "multisine_period": ("s", 1.0e-3, 600.0),
    "experiment_velocity": ("m/s", 1.0e-9, 1.0),
    "ramp_rate": ("N/s", 1.0e-6, 1.0e6),
    "ramp_force_max": ("N", 1.0e-6, 1.0e6),
    "reset_held_fraction": ("of the slip force", 0.0, 0.999),
    "reset_alpha": ("", -1.0, 2.0, True),
    "reset_dwell": ("s", 0.0, 60.0),
}
TEXT_SETTINGS = {"multisine_grid": excitation.GRIDS, "multisine_phases": excitation.PHASES}
#: longest experiment (s of stage time)
MAX_DURATION_S = 3600.0


def default_settings(sample_time: float, force_limit: float) -> dict:
    """Defaults: 1 N rms over 1 Hz to 0.4 f_s, 1 s multisine period, 0.1 mm/s (Sec. 2.3.1), 1 N/s
    ramp; a reset to -1 times 0.9 of the slip force after 0.2 s, watched for 0.2 s."""
    return {"experiment": "none", "excitation_rms": 1.0, "excitation_band_low": 1.0,
            "excitation_band_high": 0.4 / sample_time, "excitation_seed": 0,
            "multisine_period": 1.0, "multisine_grid": "linear", "multisine_phases": "random",
            "experiment_velocity": 1.0e-4, "ramp_rate": 1.0, "ramp_force_max": float(force_limit),
            "reset_held_fraction": 0.9, "reset_alpha": 1.0, "reset_dwell": 0.2}


def settings_problems(settings: dict) -> list[str]:
    """Values of the wrong type or outside their ranges (before any plan)."""
    out = []
    if settings["experiment"] not in EXPERIMENTS:
        out.append(f"experiment={settings['experiment']!r}: allowed values are {', '.join(EXPERIMENTS)}")
    for name, (unit, low, high, *closed) in SETTINGS.items():
        value = settings[name]
        inclusive = bool(closed and closed[0])
        if not (isinstance(value, float) and math.isfinite(value) and (value >= low if inclusive else value > low)
                and value <= high):
            left = "[" if inclusive else "("
            out.append(f"{name}={value!r} is outside the allowed range: {left}{low:g}, {high:g}] {unit}".rstrip())
    for name, allowed in TEXT_SETTINGS.items():
        if settings[name] not in allowed:
            out.append(f"{name}={settings[name]!r}: allowed values are {', '.join(allowed)}")
    seed = settings["excitation_seed"]
    if not (isinstance(seed, int) and 0 <= seed < 2 ** 32):
        out.append(f"excitation_seed={seed!r}: an integer in [0, 2^32)")
    return out


class RampReference:
    """``start`` to ``end`` (m) at constant speed ``speed`` (m/s) from ``start_time`` (s)."""

    def __init__(self, start: float, end: float, speed: float, start_time: float) -> None:
        self.start, self.end, self.start_time = start, end, start_time
        self.direction = 1.0 if end >= start else -1.0
        self.speed = speed
        self.end_time = start_time + abs(end - start) / speed

    def sample(self, time: float) -> ReferenceSample:
        """Position (m) and velocity (m/s) at ``time``."""
        if time <= self.start_time:
            return ReferenceSample(self.start, 0.0)
        if time >= self.end_time:
            return ReferenceSample(self.end, 0.0)
        return ReferenceSample(self.start + self.direction * self.speed * (time - self.start_time),
                               self.direction * self.speed)


@dataclass
class Experiment:
    """A planned experiment: ``kind``, samples from its start, reference, injected or open-loop force."""

    kind: str
    start: float
    setpoint: float
    sample_time: float
    samples: int
    reference: RampReference | None
    injected: np.ndarray | None
    ramp_rate: float = 0.0
    ramp_force_max: float = 0.0
    summary: dict | None = None
    reset_held_fraction: float = 0.0
    reset_alpha: float = 0.0
    dwell_samples: int = 0
    #: force_reset: the sample at which the ramp's slip covered the distance, and its force (N)
    slid_at: int | None = None
    slip_force: float = 0.0
    slid_from: float = 0.0        # carriage (m) at that sample
    #: force_reset: the carriage moved the distance once more after the slip (it slid again)
    broke_loose: bool = False

    @property
    def direction(self) -> float:
        """+1 towards a higher setpoint, -1 otherwise."""
        return 1.0 if self.setpoint >= self.start else -1.0

    def excitation(self, sample: int) -> float:
        """``d_s`` (N) at ``sample`` counted from the experiment's first one (0 outside)."""
        if self.injected is None or not 0 <= sample < len(self.injected):
            return 0.0
        return float(self.injected[sample])

    @property
    def held_force(self) -> float:
        """force_reset: the force (N, signed) held after the slip, before the reset."""
        return self.reset_held_fraction * self.slip_force

    def open_loop_force(self, sample: int) -> float:
        """The open-loop force (N) at ``sample``: the ramp, capped at ``ramp_force_max``; for
        ``force_reset`` after its slip the held force, then the reset one."""
        if self.slid_at is None:
            return self.direction * min(self.ramp_rate * sample * self.sample_time, self.ramp_force_max)
        if sample <= self.slid_at + self.dwell_samples:
            return self.held_force
        return -self.reset_alpha * self.held_force

    def done(self, sample: int, carriage: float) -> bool:
        """True at the sample that ends the experiment (a ``force_reset`` notes its slip here)."""
        if self.kind in OPEN_LOOP:
            distance = abs(self.setpoint - self.start)
            if self.slid_at is not None:
                if abs(carriage - self.slid_from) >= distance:   # the reset broke the contact loose
                    self.broke_loose = True
                return self.broke_loose or sample >= self.slid_at + 2 * self.dwell_samples
            covered = self.direction * (carriage - self.start) >= distance
            if covered and self.kind == "force_reset":
                self.slid_at, self.slip_force = sample, self.open_loop_force(sample)
                self.slid_from = carriage
                return False
            return covered or self.ramp_rate * sample * self.sample_time >= self.ramp_force_max
        return sample >= self.samples - 1

    def outcome(self) -> dict:
        """What the result reports besides the settings: a force_reset's slip and held forces (N)."""
        if self.kind != "force_reset":
            return {}
        if self.slid_at is None:
            return {"slid": 0}
        return {"slid": 1, "slip_force_n": self.slip_force, "held_force_n": self.held_force,
                "reset_force_n": -self.reset_alpha * self.held_force, "broke_loose": int(self.broke_loose)}

    def description(self) -> dict:
        """JSON-ready: the kind and its settings (what the goal message carries)."""
        return {"kind": self.kind, **(self.summary or {})}


def plan(settings: dict, start: float, setpoint: float, sample_time: float, force_limit: float,
         start_time: float = 0.0) -> Experiment:
    """The experiment a request asks for, or ``ValueError`` naming the setting at fault.

    ``start`` is where the stage holds now and ``setpoint`` the end of the run
    (already inside the travel), so the run never leaves the travel.
    """
    problems = settings_problems(settings)
    if problems:
        raise ValueError(problems[0])
    kind = settings["experiment"]
    distance = abs(setpoint - start)
    if distance == 0.0:
        raise ValueError(f"setpoint={setpoint!r}: an experiment runs towards the setpoint, "
                         f"which must differ from the position held ({start!r} m)")
    if kind in OPEN_LOOP:
        if settings["ramp_force_max"] > force_limit:
            raise ValueError(f"ramp_force_max={settings['ramp_force_max']!r} exceeds the force "
                             f"limit output_limit={force_limit!r} N")
        samples = int(math.ceil(settings["ramp_force_max"] / settings["ramp_rate"] / sample_time)) + 1
        dwell = int(round(settings["reset_dwell"] / sample_time)) if kind == "force_reset" else 0
        if (samples + 2 * dwell) * sample_time > MAX_DURATION_S:
            raise ValueError(f"ramp_rate={settings['ramp_rate']!r}: reaching ramp_force_max (and "
                             f"2 reset_dwell for force_reset) takes longer than {MAX_DURATION_S:g} s")
        summary = {"ramp_rate_n_per_s": settings["ramp_rate"]}
        if kind == "force_ramp":
            return Experiment(kind, start, setpoint, sample_time, samples, None, None,
                              settings["ramp_rate"], settings["ramp_force_max"], summary)
        if settings["reset_dwell"] < 2.0 * sample_time * (1.0 - 1e-9):
            raise ValueError(f"reset_dwell={settings['reset_dwell']!r}: shorter than 2 sample periods "
                             f"({2.0 * sample_time:g} s)")
        reset_most = abs(settings["reset_alpha"]) * settings["reset_held_fraction"] * settings["ramp_force_max"]
        if reset_most > force_limit:
            raise ValueError(f"reset_alpha={settings['reset_alpha']!r}: the reset force may reach "
                             f"|reset_alpha| reset_held_fraction ramp_force_max = {reset_most:.4g} N, above "
                             f"the force limit output_limit={force_limit!r} N")
        summary.update(reset_held_fraction=settings["reset_held_fraction"],
                       reset_alpha=settings["reset_alpha"], reset_dwell_s=dwell * sample_time)
        return Experiment(kind, start, setpoint, sample_time, samples + 2 * dwell, None, None,
                          settings["ramp_rate"], settings["ramp_force_max"], summary,
                          settings["reset_held_fraction"], settings["reset_alpha"], dwell)
    speed = settings["experiment_velocity"]
    duration = distance / speed
    if duration > MAX_DURATION_S:
        raise ValueError(f"experiment_velocity={speed!r}: covering {distance:g} m takes {duration:g} s, "
                         f"longer than {MAX_DURATION_S:g} s")
    samples = int(round(duration / sample_time)) + 1
    reference = RampReference(start, setpoint, speed, start_time)
    injected, summary = None, {"velocity_m_per_s": speed, "duration_s": duration}
    band = (settings["excitation_band_low"], settings["excitation_band_high"])
    if kind in ("noise", "multisine"):
        resolution = 1.0 / (min(samples, round(settings["multisine_period"] / sample_time)
                                if kind == "multisine" else samples) * sample_time)
        band_problem = excitation.band_problems(band, sample_time, resolution)
        if band_problem:
            raise ValueError(f"excitation_band_low/excitation_band_high: {band_problem[0]}")
    if kind == "noise":
        injected = excitation.band_limited_noise(samples, sample_time, settings["excitation_rms"], band,
                                                 seed=settings["excitation_seed"])
    elif kind == "multisine":
        period = int(round(settings["multisine_period"] / sample_time))
        if samples < 2 * period:
            raise ValueError(f"multisine_period={settings['multisine_period']!r}: the run of "
                             f"{duration:g} s holds fewer than 2 periods; move further or slower")
        design = excitation.multisine(sample_time, period, band, settings["excitation_rms"],
                                      grid=settings["multisine_grid"], phases=settings["multisine_phases"],
                                      seed=settings["excitation_seed"])
        injected = design.signal(int(math.ceil(samples / period)))[:samples]
        summary.update(crest_factor=design.crest_factor(), lines=len(design.bins),
                       period_samples=period)
    if injected is not None:
        peak = float(np.max(np.abs(injected)))
        if peak >= force_limit:
            raise ValueError(f"excitation_rms={settings['excitation_rms']!r}: the peak |d_s| = "
                             f"{peak:.4g} N reaches the force limit output_limit={force_limit!r} N")
        summary["peak_excitation_n"] = peak
    return Experiment(kind, start, setpoint, sample_time, samples, reference, injected, summary=summary)
