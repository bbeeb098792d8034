"""Variations of a preset's friction: the drift of a tuning run and the uncertainty of a design chart.

:func:`varied_friction` is the one place where a friction law is changed; each
factor is relative to the preset's law ``(F_s, F_c, k_a)``:

* ``level``: both static levels and the Coulomb levels scaled by it (wear,
  temperature, lubrication: the static friction level of Sec. 5.2);
* ``drop``: the Stribeck drop ``F_s - F_c`` scaled by it (3.3);
* ``asymmetry`` ``s`` in (-1, 1): the positive direction's levels times ``1 + s``,
  the negative's times ``1 - s``;
* ``ripple_phase`` (rad): the phase of the position-dependent level (App. D), if given;
* ``asperity``: the asperity stiffness of a micro-slip contact scaled by it (Sec. 3.5.3).
"""
from __future__ import annotations

import dataclasses
import math

from stage_sim.friction import FrictionLaw
from stage_sim.presets import Preset


def varied_law(law: FrictionLaw, level: float = 1.0, drop: float = 1.0, asymmetry: float = 0.0,
               ripple_phase: float | None = None, asperity: float = 1.0) -> FrictionLaw:
    """``law`` with the factors of the module docstring (raises ``ValueError`` naming a bad one)."""
    for name, value in (("level", level), ("drop", drop), ("asperity", asperity)):
        if not (math.isfinite(value) and value > 0.0):
            raise ValueError(f"{name}={value!r} is outside the allowed range (0, inf)")
    if not (math.isfinite(asymmetry) and -1.0 < asymmetry < 1.0):
        raise ValueError(f"asymmetry={asymmetry!r} is outside the allowed range (-1, 1)")
    if ripple_phase is not None and not math.isfinite(ripple_phase):
        raise ValueError(f"ripple_phase={ripple_phase!r}: must be finite rad")
    positive, negative = level * (1.0 + asymmetry), level * (1.0 - asymmetry)
    static_pos, static_neg = law.static_pos * positive, law.static_neg * negative
    coulomb_pos = static_pos - drop * positive * (law.static_pos - law.coulomb_pos)
    coulomb_neg = static_neg - drop * negative * (law.static_neg - law.coulomb_neg)
    return dataclasses.replace(
        law, static_pos=static_pos, static_neg=static_neg,
        coulomb_pos=max(coulomb_pos, 0.0), coulomb_neg=max(coulomb_neg, 0.0),
        ripple_phase=law.ripple_phase if ripple_phase is None else ripple_phase % (2.0 * math.pi),
        asperity_stiffness=None if law.asperity_stiffness is None else law.asperity_stiffness * asperity)


def varied_friction(preset: Preset, **factors) -> Preset:
    """``preset`` with every friction contact changed by :func:`varied_law`."""
    laws = tuple(None if law is None else varied_law(law, **factors) for law in preset.plant.friction)
    return dataclasses.replace(preset, plant=dataclasses.replace(preset.plant, friction=laws))
