"""Excitation signals d_s for closed-loop identification (Sec. 2.3, Fig. 2.4, App. B).

Two kinds, both in N (the signal is added to the controller output before the plant):

* band-limited white noise for the three-point method (Sec. 2.3.1): Gaussian
  white noise, filtered in the frequency domain to a band, scaled to an rms value;
* a periodic multisine for the local polynomial method (App. B, B.13): sines on
  bins of one period's DFT grid, linear or quasi-logarithmic spacing, random or
  Schroeder phases; the crest factor (peak over rms) is reported.

Pure numpy; the controller node only samples these arrays.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

GRIDS = ("linear", "quasi_log")
PHASES = ("random", "schroeder")


def band_problems(band: tuple[float, float], sample_time: float, resolution: float) -> list[str]:
    """Why ``band`` (Hz) cannot be excited at ``sample_time`` (s) with bins ``resolution`` (Hz) apart."""
    low, high = band
    nyquist = 0.5 / sample_time
    out = []
    if not (math.isfinite(low) and math.isfinite(high) and 0.0 < low < high):
        out.append(f"band=({low!r}, {high!r}): need 0 < low < high (Hz)")
    elif high >= nyquist:
        out.append(f"band high={high!r} Hz: must be below the Nyquist frequency {nyquist:g} Hz")
    elif high - low < resolution:
        out.append(f"band=({low:g}, {high:g}) Hz: narrower than one frequency bin ({resolution:g} Hz)")
    return out


def band_limited_noise(samples: int, sample_time: float, rms: float, band: tuple[float, float],
                       seed: int = 0) -> np.ndarray:
    """Gaussian noise with all power in ``band`` (Hz) and the given ``rms`` (N).

    The spectrum of a white sequence is zeroed outside the band (an ideal
    band-pass over the whole record), then the signal is scaled to ``rms``.
    """
    if samples < 2:
        raise ValueError(f"samples={samples!r}: need at least 2")
    if not (math.isfinite(rms) and rms > 0.0):
        raise ValueError(f"rms={rms!r}: must be > 0 N")
    problems = band_problems(band, sample_time, 1.0 / (samples * sample_time))
    if problems:
        raise ValueError(problems[0])
    rng = np.random.default_rng(seed)
    spectrum = np.fft.rfft(rng.standard_normal(samples))
    frequencies = np.fft.rfftfreq(samples, sample_time)
    spectrum[(frequencies < band[0]) | (frequencies > band[1])] = 0.0
    signal = np.fft.irfft(spectrum, samples)
    return signal * (rms / np.sqrt(np.mean(signal ** 2)))


@dataclass(frozen=True)
class Multisine:
    """One period of a multisine (B.13) on the DFT grid of ``period_samples`` samples.

    ``bins`` are the excited DFT bins of one period (frequency ``bins / (period_samples Ts)``),
    ``amplitudes`` their sine amplitudes (N) and ``phases`` (rad).
    """

    sample_time: float
    period_samples: int
    bins: np.ndarray
    amplitudes: np.ndarray
    phases: np.ndarray

    @property
    def frequencies(self) -> np.ndarray:
        """Excited frequencies (Hz)."""
        return self.bins / (self.period_samples * self.sample_time)

    def period(self) -> np.ndarray:
        """One period of the signal (N), ``period_samples`` values."""
        time = np.arange(self.period_samples) * self.sample_time
        angle = 2.0 * np.pi * np.outer(time, self.frequencies) + self.phases
        return np.sin(angle) @ self.amplitudes

    def signal(self, periods: int) -> np.ndarray:
        """``periods`` repetitions of :meth:`period` (N)."""
        if periods < 1:
            raise ValueError(f"periods={periods!r}: need at least 1")
        return np.tile(self.period(), periods)

    def crest_factor(self) -> float:
        """Peak over rms of one period (sqrt(2) for a single sine)."""
        one = self.period()
        return float(np.max(np.abs(one)) / np.sqrt(np.mean(one ** 2)))


def multisine(sample_time: float, period_samples: int, band: tuple[float, float], rms: float,
              grid: str = "linear", phases: str = "random", seed: int = 0,
              log_ratio: float = 1.05) -> Multisine:
    """A flat-amplitude multisine over ``band`` (Hz) with the given ``rms`` (N).

    ``grid='linear'`` excites every bin in the band; ``'quasi_log'`` keeps bins
    whose frequencies grow by at least ``log_ratio`` (and at least one bin).
    ``phases='random'`` draws uniform phases (App. B); ``'schroeder'`` uses
    ``-pi k (k - 1) / F`` for a low crest factor.  The amplitude of each of the
    ``F`` sines is ``rms sqrt(2 / F)``, so the rms of the sum is ``rms``.
    """
    if grid not in GRIDS:
        raise ValueError(f"grid={grid!r}: allowed values are {', '.join(GRIDS)}")
    if phases not in PHASES:
        raise ValueError(f"phases={phases!r}: allowed values are {', '.join(PHASES)}")
    if period_samples < 4:
        raise ValueError(f"period_samples={period_samples!r}: need at least 4")
    if not (math.isfinite(rms) and rms > 0.0):
        raise ValueError(f"rms={rms!r}: must be > 0 N")
    if not (math.isfinite(log_ratio) and log_ratio > 1.0):
        raise ValueError(f"log_ratio={log_ratio!r}: must be > 1")
    resolution = 1.0 / (period_samples * sample_time)
    problems = band_problems(band, sample_time, resolution)
    if problems:
        raise ValueError(problems[0])
    first = max(1, math.ceil(band[0] / resolution))
    last = min(period_samples // 2 - 1, math.floor(band[1] / resolution))
    bins = np.arange(first, last + 1)
    if grid == "quasi_log":
        kept = [int(bins[0])]
        for candidate in bins[1:]:
            if candidate >= kept[-1] * log_ratio:
                kept.append(int(candidate))
        bins = np.asarray(kept)
    count = len(bins)
    if phases == "random":
        angle = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi, count)
    else:
        index = np.arange(1, count + 1)
        angle = -np.pi * index * (index - 1) / count
    amplitudes = np.full(count, rms * math.sqrt(2.0 / count))
    return Multisine(sample_time, int(period_samples), bins.astype(float), amplitudes, angle)


def detect_multisine(values, sample_time: float, tolerance: float = 1e-9) -> Multisine | None:
    """The multisine a recorded excitation repeats, or ``None`` if it is not periodic.

    The period is the smallest shift ``N`` (at most half the record) with
    ``|x[n + N] - x[n]| <= tolerance max|x|`` for every ``n``; bins, amplitudes
    and phases (relative to the first sample) come from the DFT of the first period.
    """
    values = np.asarray(values, dtype=float)
    scale = np.max(np.abs(values)) if len(values) else 0.0
    if scale == 0.0 or len(values) < 8:
        return None
    limit = tolerance * scale
    for shift in np.flatnonzero(np.abs(values[1:len(values) // 2 + 1] - values[0]) <= limit) + 1:
        if np.max(np.abs(values[shift:] - values[:-shift])) <= limit:
            break
    else:
        return None
    period = int(shift)
    one = values[:period]
    spectrum = np.fft.rfft(one)
    bins = np.flatnonzero(np.abs(spectrum) > 1e-6 * np.max(np.abs(spectrum)))
    bins = bins[(bins > 0) & (bins < period / 2)]
    if len(bins) == 0:
        return None
    amplitudes = 2.0 * np.abs(spectrum[bins]) / period
    phases = np.angle(spectrum[bins]) + np.pi / 2.0
    return Multisine(sample_time, period, bins.astype(float), amplitudes, phases)
