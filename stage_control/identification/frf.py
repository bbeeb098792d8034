"""Closed-loop frequency response functions from one experiment (Sec. 2.3, App. B).

The excitation ``d`` (N) is added to the controller output (Fig. 2.4); the
plant input ``u`` (N, controller output plus ``d``) and the load position ``y``
(m) are recorded.  Two estimators of the plant ``G = y / u``:

* :func:`three_point`: the indirect three-point method (2.4-2.6, B.10-B.12).
  Welch averages (Hann window, overlapping frames, linear detrend per frame)
  give ``S = S_ud / S_dd`` and ``PS = S_yd / S_dd``, and ``G = PS / S``.  The
  position is used directly, so ``PS`` carries no minus sign (the thesis
  measures the error ``e = r - y`` and writes ``G = -PS / S``).
* :func:`local_polynomial`: the local polynomial method on a multisine (App. B,
  B.15-B.17).  In the DFT of a whole number of periods only the excited bins
  carry the periodic response; every other bin holds transient and noise.
  Around each excited bin a polynomial of order 2 in the bin offset is fitted
  by least squares to the nearest non-excited bins, its value at the excited
  bin (the transient estimate, B.16) is subtracted, and the corrected spectra
  give ``S``, ``PS`` and ``G``.  The residuals of the same fits give the noise
  variance at that frequency and so the variance of ``G``.

Frequencies in Hz, FRFs of positions in m/N.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import signal

from stage_control.identification.excitation import Multisine

#: Table 2.2: a 40 s record in frames of a tenth of it (4 s), half of each frame overlapping
FRAME_FRACTION = 0.1
OVERLAP_FRACTION = 0.5


@dataclass
class FrfEstimate:
    """A measured FRF: ``frequency`` (Hz) and complex ``plant`` (m/N), with S, PS and quality.

    ``variance`` is the variance of ``plant`` per frequency ((m/N)^2);
    ``coherence_s`` and ``coherence_ps`` are those of ``d -> u`` and ``d -> y``
    (three-point method only, ones for LPM).
    """

    method: str
    frequency: np.ndarray
    plant: np.ndarray
    sensitivity: np.ndarray
    process_sensitivity: np.ndarray
    variance: np.ndarray
    coherence_s: np.ndarray
    coherence_ps: np.ndarray
    settings: dict = field(default_factory=dict)

    def band(self, low: float, high: float) -> np.ndarray:
        """Boolean mask of the frequencies in ``[low, high]`` Hz."""
        return (self.frequency >= low) & (self.frequency <= high)

    def weights(self) -> np.ndarray:
        """Least-squares weights of relative FRF residuals: ``|G| / std(G)`` per frequency."""
        std = np.sqrt(np.maximum(self.variance, 1e-300))
        return np.abs(self.plant) / std


def _check_record(names_values: dict, sample_time: float, shortest: int) -> int:
    lengths = {len(v) for v in names_values.values()}
    if len(lengths) != 1:
        raise ValueError("excitation, force and position need the same number of samples: "
                         + ", ".join(f"{k}={len(v)}" for k, v in names_values.items()))
    length = lengths.pop()
    if length < shortest:
        raise ValueError(f"record of {length} samples is too short: need at least {shortest}")
    if not (math.isfinite(sample_time) and sample_time > 0.0):
        raise ValueError(f"sample_time={sample_time!r}: must be > 0 s")
    for name, values in names_values.items():
        if not np.all(np.isfinite(values)):
            raise ValueError(f"{name}: contains non-finite samples")
    if np.std(names_values["excitation"]) == 0.0:
        raise ValueError("excitation: constant, nothing was injected")
    return length


def default_frame_length(samples: int) -> int:
    """Frame length scaled from Table 2.2: a tenth of the record."""
    return max(16, int(round(FRAME_FRACTION * samples)))


def three_point(excitation, force, position, sample_time: float, frame_length: int | None = None,
                overlap: int | None = None) -> FrfEstimate:
    """Three-point estimate of ``G`` from ``d`` (N), ``u`` (N) and ``y`` (m), see the module doc.

    ``frame_length`` (samples) defaults to a tenth of the record and ``overlap``
    to half a frame (the ratios of Table 2.2).  The variance of ``G`` is the
    first-order one from both coherences, ``|G|^2 sum (1 - g^2) / (M g^2)``
    over ``S`` and ``PS`` with ``M`` frames (correlation between them ignored).
    """
    d, u, y = (np.asarray(a, dtype=float) for a in (excitation, force, position))
    length = _check_record({"excitation": d, "force": u, "position": y}, sample_time, 32)
    frame = default_frame_length(length) if frame_length is None else int(frame_length)
    if not (16 <= frame <= length):
        raise ValueError(f"frame_length={frame!r}: allowed range is [16, {length}] samples")
    hop_overlap = frame // 2 if overlap is None else int(overlap)
    if not (0 <= hop_overlap < frame):
        raise ValueError(f"overlap={hop_overlap!r}: allowed range is [0, {frame - 1}] samples")
    options = dict(fs=1.0 / sample_time, window="hann", nperseg=frame, noverlap=hop_overlap,
                   detrend="linear")
    frequency, p_dd = signal.welch(d, **options)
    _, p_du = signal.csd(d, u, **options)
    _, p_dy = signal.csd(d, y, **options)
    _, coherence_s = signal.coherence(d, u, **options)
    _, coherence_ps = signal.coherence(d, y, **options)
    keep = (frequency > 0.0) & (p_dd > 1e-12 * np.max(p_dd))
    sensitivity = p_du[keep] / p_dd[keep]
    process = p_dy[keep] / p_dd[keep]
    plant = process / sensitivity
    frames = 1 + (length - frame) // (frame - hop_overlap)
    relative = sum((1.0 - np.clip(c[keep], 1e-12, 1.0)) / (frames * np.clip(c[keep], 1e-12, 1.0))
                   for c in (coherence_s, coherence_ps))
    return FrfEstimate(
        method="three_point", frequency=frequency[keep], plant=plant, sensitivity=sensitivity,
        process_sensitivity=process, variance=np.abs(plant) ** 2 * relative,
        coherence_s=coherence_s[keep], coherence_ps=coherence_ps[keep],
        settings={"frame_length": frame, "overlap": hop_overlap, "frames": frames,
                  "resolution_hz": 1.0 / (frame * sample_time)})


def remove_ramp(values: np.ndarray, period_samples: int) -> np.ndarray:
    """``values`` minus the straight line that a periodic signal riding on a ramp carries.

    The slope per sample is the mean of ``x[n + N] - x[n]`` over the record
    divided by the period ``N``; the periodic part cancels in that difference.
    """
    slope = np.mean(values[period_samples:] - values[:-period_samples]) / period_samples
    return values - slope * np.arange(len(values))


def _transient_fit(spectrum: np.ndarray, centre: int, offsets: np.ndarray, basis_inverse: np.ndarray,
                   design: np.ndarray):
    """Polynomial coefficients through ``spectrum[centre + offsets]`` and the residuals."""
    values = spectrum[centre + offsets]
    coefficients = basis_inverse @ values
    return coefficients, values - design @ coefficients


def local_polynomial(excitation, force, position, sample_time: float, design: Multisine,
                     order: int = 2, half_width: int = 3) -> FrfEstimate:
    """LPM estimate of ``G`` on the excited bins of ``design`` (App. B), see the module doc.

    The record must hold at least two whole periods of ``design``; the whole
    periods at its end are used.  Around each excited bin the ``2 half_width``
    nearest non-excited bins (``half_width`` on each side) carry a polynomial of
    degree ``order`` (2 in App. B) in the bin offset.  The variance of ``G``
    combines the residual variances and covariance of ``y`` and ``u`` with the
    variance of the interpolated transient (first order).
    """
    d, u, y = (np.asarray(a, dtype=float) for a in (excitation, force, position))
    period = design.period_samples
    length = _check_record({"excitation": d, "force": u, "position": y}, sample_time, 2 * period)
    if not (0 <= order <= 4):
        raise ValueError(f"order={order!r}: allowed range is [0, 4]")
    if half_width < 1 or 2 * half_width < order + 2:
        raise ValueError(f"half_width={half_width!r}: need 2 half_width >= order + 2 "
                         f"(at least one residual degree of freedom)")
    periods = length // period
    start = length - periods * period
    d, u, y = (remove_ramp(a[start:], period) for a in (d, u, y))
    total = periods * period
    spectra = {name: np.fft.rfft(a) for name, a in (("d", d), ("u", u), ("y", y))}
    excited = (design.bins * periods).astype(int)
    is_excited = np.zeros(total // 2 + 1, dtype=bool)
    is_excited[excited] = True
    is_excited[0] = True
    free = np.flatnonzero(~is_excited)
    frequency, plant, sens, proc, variance = [], [], [], [], []
    for centre in excited:
        below = free[free < centre][-half_width:]
        above = free[free > centre][:half_width]
        if len(below) < half_width or len(above) < half_width:
            continue
        offsets = np.concatenate([below, above]) - centre
        basis = np.vander(offsets.astype(float), order + 1, increasing=True)
        basis_inverse = np.linalg.pinv(basis)
        gram_inverse = np.linalg.inv(basis.T @ basis)
        dof = len(offsets) - (order + 1)
        t_u, r_u = _transient_fit(spectra["u"], centre, offsets, basis_inverse, basis)
        t_y, r_y = _transient_fit(spectra["y"], centre, offsets, basis_inverse, basis)
        u_hat = spectra["u"][centre] - t_u[0]
        y_hat = spectra["y"][centre] - t_y[0]
        d_k = spectra["d"][centre]
        g = y_hat / u_hat
        inflation = 1.0 + gram_inverse[0, 0].real
        var_u = np.sum(np.abs(r_u) ** 2) / dof * inflation
        var_y = np.sum(np.abs(r_y) ** 2) / dof * inflation
        cov_yu = np.sum(r_y * np.conj(r_u)) / dof * inflation
        var_g = (var_y + abs(g) ** 2 * var_u - 2.0 * np.real(np.conj(g) * cov_yu)) / abs(u_hat) ** 2
        frequency.append(centre / (total * sample_time))
        plant.append(g)
        sens.append(u_hat / d_k)
        proc.append(y_hat / d_k)
        variance.append(max(var_g, 0.0))
    if not frequency:
        raise ValueError("no excited bin has enough non-excited neighbours: lower half_width "
                         "or record more periods")
    ones = np.ones(len(frequency))
    return FrfEstimate(
        method="lpm", frequency=np.asarray(frequency), plant=np.asarray(plant),
        sensitivity=np.asarray(sens), process_sensitivity=np.asarray(proc),
        variance=np.asarray(variance), coherence_s=ones, coherence_ps=ones.copy(),
        settings={"order": order, "half_width": half_width, "periods": periods,
                  "period_samples": period})
