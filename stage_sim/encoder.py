"""Position encoders: quantisation to a resolution, optional offset and white noise.

The nano stage has a rotary motor encoder with a transformed resolution of
100 nm and a linear carriage encoder of 1 nm (Sec. 2.1).  A reading is

    y = resolution . round((x + offset + n) / resolution),   n ~ N(0, noise_std^2)

The noise is added before quantisation, as analogue interpolation noise is, so
a still stage with noise makes the count dither by one or more increments.
Each encoder owns a seeded numpy generator (``numpy.random.default_rng(seed)``),
so a run is reproducible and two processes that create the same encoder produce
the same readings; :func:`noise_sequence` draws the same numbers in bulk for the
compiled closed loop.  The quantiser itself is :func:`stage_sim.kernel.encoder_count`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stage_sim.kernel import encoder_count_from_python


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
        if not (isinstance(self.seed, int) and self.seed >= 0):
            out.append(f"seed={self.seed!r}: must be an integer >= 0")
        return out


class Encoder:
    """Quantising position sensor; :meth:`measure` returns metres."""

    def __init__(self, spec: EncoderSpec) -> None:
        self.spec = spec
        self._rng = np.random.default_rng(spec.seed)

    def _count(self, position: float) -> float:
        noise = float(self._rng.normal(0.0, self.spec.noise_std)) if self.spec.noise_std > 0.0 else 0.0
        return encoder_count_from_python(float(position), self.spec.offset, noise, self.spec.resolution)

    def counts(self, position: float) -> int:
        """Integer count for a true position in m."""
        return int(self._count(position))

    def measure(self, position: float) -> float:
        """Quantised reading in m."""
        return self._count(position) * self.spec.resolution


def noise_sequence(spec: EncoderSpec, readings: int) -> np.ndarray:
    """The noise (m) an :class:`Encoder` of ``spec`` adds to its first ``readings`` readings.

    Empty when the encoder has no noise.
    """
    if spec.noise_std == 0.0:
        return np.zeros(0)
    return np.random.default_rng(spec.seed).normal(0.0, spec.noise_std, readings)
