"""The creep junction of a Maxwell-slip contact fitted to held forces (Fig. 2.9, Sec. 3.6), pure numerics.

The model is the one of :mod:`stage_sim.friction` (``creep_viscosity`` eta,
``creep_onset``): the stuck contact creeps at ``(|F| - F_y) / eta`` in the
direction of F while |F| exceeds ``F_y = onset x level``, and holds below.  A
force held after a slide (a ``force_reset`` experiment whose ``reset_alpha``
is -1, so the "reset" keeps the held force) shows it: once the ringing of the
release has died out, the carriage moves at a constant rate.  Per direction
the rates of holds at several forces lie on a line, ``rate = (|F| - F_y) /
eta``: its slope gives eta, where it crosses zero F_y, and F_y over the
direction's level (the contact's, from ``stage-identify presliding``) the
onset.  A hold that does not creep only says that F_y lies above its force.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: a hold's carriage must move by this many encoder counts over its measured part to count as creeping
CREEP_COUNTS = 3.0
#: fewest samples of a hold's measured part
MIN_HOLD_SAMPLES = 20


@dataclass(frozen=True)
class CreepHold:
    """One held force after a slide: its force (N, signed) and the carriage's rate under it (m/s, signed)."""

    label: str
    direction: int
    force_n: float
    rate_m_per_s: float
    travel_m: float            # how far the carriage moved over the measured part (m, signed)
    seconds: float             # length of the measured part (s)

    def creeps(self, resolution: float) -> bool:
        """Whether the carriage moved by :data:`CREEP_COUNTS` counts or more towards the force."""
        return self.direction * self.travel_m >= CREEP_COUNTS * resolution


def creep_hold(label: str, force, carriage, sample_time: float, settle: float) -> CreepHold | None:
    """The hold of a record whose force ends constant after a last change: the carriage's rate under it
    (a least-squares line through the samples after the first ``settle`` s), or ``None`` if the held
    part has fewer than :data:`MIN_HOLD_SAMPLES` samples after ``settle``."""
    force, carriage = np.asarray(force, dtype=float), np.asarray(carriage, dtype=float)
    if len(force) < 2:
        return None
    scale = max(1.0, float(np.max(np.abs(force))))
    changes = np.flatnonzero(np.abs(np.diff(force)) > 1e-9 * scale) + 1
    held_from = int(changes[-1]) if len(changes) else 0
    first = held_from + int(round(settle / sample_time))
    if len(force) - first < MIN_HOLD_SAMPLES or force[held_from] == 0.0:
        return None
    time = np.arange(len(force) - first) * sample_time
    rate = float(np.polyfit(time, carriage[first:], 1)[0])
    return CreepHold(label, 1 if force[held_from] > 0.0 else -1, float(force[held_from]), rate,
                     float(carriage[-1] - carriage[first]), float(time[-1]))


@dataclass(frozen=True)
class CreepFit:
    """The junction of one contact: ``viscosity`` (N s/m, 0: no creep seen) and ``onset`` (fraction of
    the levels), with the per-direction threshold forces (N) and the fit's rms residual (m/s)."""

    viscosity: float
    onset: float
    threshold_n: dict
    rms_residual_m_per_s: float
    creeping: int
    held_still: int

    def as_dict(self) -> dict:
        return {"creep_viscosity_ns_per_m": self.viscosity, "creep_onset": self.onset,
                "creep_threshold_n": self.threshold_n, "creep_rms_residual_m_per_s": self.rms_residual_m_per_s,
                "creeping_holds": self.creeping, "still_holds": self.held_still}


def fit_creep(holds: list[CreepHold], levels: dict, resolution: float) -> CreepFit:
    """Fit ``rate = (|F| - F_y,d) / eta`` to the creeping holds (one eta, one F_y per direction d).

    ``levels`` maps each direction (+1, -1) to the contact's level (N); the onset is the mean of
    ``F_y,d / level_d`` weighted by the creeping holds of each direction.  Without a creeping hold
    the result is no creep (``viscosity`` 0, ``onset`` 1).  Raises ``ValueError`` when the creeping
    holds cannot give the line (no direction that creeps at two forces: the viscosity, the slope, is
    shared, so one hold suffices in the other direction), when the rate does not grow with the
    force, when a threshold lies outside ``(0, level)`` (an onset outside ``(0, 1)``), or when a hold
    that held still lies above the fitted threshold.
    """
    if set(levels) != {1, -1} or not all(level > 0.0 for level in levels.values()):
        raise ValueError(f"levels={levels!r}: need a level > 0 N for each direction, +1 and -1")
    creeping = [h for h in holds if h.creeps(resolution)]
    still = [h for h in holds if not h.creeps(resolution)]
    if not creeping:
        return CreepFit(0.0, 1.0, {}, 0.0, 0, len(still))
    directions = sorted({h.direction for h in creeping}, reverse=True)
    forces = {d: {round(abs(h.force_n), 9) for h in creeping if h.direction == d} for d in directions}
    if max(len(found) for found in forces.values()) < 2:
        raise ValueError("the holds creep at one force per direction: a line through the rates needs two forces "
                         "in one direction at least; hold at more forces between the onset and the level")
    # unknowns: 1 / eta and F_y,d / eta per direction; |rate| = |F| / eta - F_y,d / eta
    rows = np.array([[abs(h.force_n)] + [-1.0 if h.direction == d else 0.0 for d in directions] for h in creeping])
    rates = np.array([h.direction * h.rate_m_per_s for h in creeping])
    solution, *_ = np.linalg.lstsq(rows, rates, rcond=None)
    if not solution[0] > 0.0:
        raise ValueError("the creep rate does not grow with the held force; the holds show no creep junction")
    viscosity = 1.0 / float(solution[0])
    thresholds = {d: float(solution[1 + i]) * viscosity for i, d in enumerate(directions)}
    for direction, threshold in thresholds.items():
        if not 0.0 < threshold < levels[direction]:
            raise ValueError(f"creep_onset={threshold / levels[direction]!r} towards {direction:+d} (threshold "
                             f"{threshold:.4g} N of the {levels[direction]:.4g} N level) is outside the allowed "
                             "range (0, 1); the holds' rates do not fit one creep junction")
    for hold in still:
        threshold = thresholds.get(hold.direction)
        # held still: it moved less than CREEP_COUNTS counts, so its force lies at most that rate's
        # worth of force above the threshold
        allowance = viscosity * CREEP_COUNTS * resolution / hold.seconds
        if threshold is not None and abs(hold.force_n) > threshold + allowance:
            raise ValueError(f"{hold.label}: held {abs(hold.force_n):.4g} N still, above the fitted onset "
                             f"{threshold:.4g} N of its direction; the holds are not one creep junction")
    counts = {d: sum(1 for h in creeping if h.direction == d) for d in directions}
    onset = sum(counts[d] * thresholds[d] / levels[d] for d in directions) / len(creeping)
    residual = float(np.sqrt(np.mean((rows @ solution - rates) ** 2)))
    return CreepFit(viscosity, float(onset), {str(d): thresholds[d] for d in directions}, residual,
                    len(creeping), len(still))
