"""Position encoders: quantisation to a resolution, optional offset and white noise.

The nano stage has a rotary motor encoder with a transformed resolution of
100 nm and a linear carriage encoder of 1 nm (Sec. 2.1).  A reading is

    y = resolution . round((x + offset + n) / resolution),   n ~ N(0, noise_std^2)

The noise is added before quantisation, as analogue interpolation noise is, so
a still stage with noise makes the count dither by one or more increments.
Each encoder owns a seeded random generator, so a run is reproducible and two
processes that create the same encoder produce the same readings.
"""
from __future__ import annotations

import math
import random
from dataclasses import dataclass


@dataclass(frozen=True)
class EncoderSpec:
    """Resolution, offset and noise standard deviation in m; ``seed`` for the noise."""

    resolution: float
    noise_std: float = 0.0
    offset: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        problems = self.problems()
        if problems:
            raise ValueError("; ".join(problems))

    def problems(self) -> list[str]:
        """Every field outside its allowed range."""
        out = []
        if not (math.isfinite(self.resolution) and self.resolution > 0.0):
            out.append(f"resolution={self.resolution!r}: must be > 0 m")
        if not (math.isfinite(self.noise_std) and self.noise_std >= 0.0):
            out.append(f"noise_std={self.noise_std!r}: must be >= 0 m")
        if not math.isfinite(self.offset):
            out.append(f"offset={self.offset!r}: must be finite")
        return out


class Encoder:
    """Quantising position sensor; :meth:`measure` returns metres."""

    def __init__(self, spec: EncoderSpec) -> None:
        self.spec = spec
        self._rng = random.Random(spec.seed)

    def counts(self, position: float) -> int:
        """Integer count for a true position in m."""
        noise = self._rng.gauss(0.0, self.spec.noise_std) if self.spec.noise_std > 0.0 else 0.0
        return round((position + self.spec.offset + noise) / self.spec.resolution)

    def measure(self, position: float) -> float:
        """Quantised reading in m."""
        return self.counts(position) * self.spec.resolution
