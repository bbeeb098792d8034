"""Figures of the identification (Figs 2.8, 2.9, 2.12): Bode with coherence, breakaway traces, friction.

Each function writes PNG files into a folder and returns their paths.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from stage_control.identification.fit import model_frf


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_frf(estimates, result, folder, sample_time: float) -> list[str]:
    """Bode magnitude and phase of every estimate with the fitted model, and the coherences."""
    plt = _pyplot()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    figure, (magnitude, phase, coherence) = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    for estimate in estimates:
        magnitude.loglog(estimate.frequency, np.abs(estimate.plant), ".", ms=2, label=estimate.method)
        phase.semilogx(estimate.frequency, np.degrees(np.unwrap(np.angle(estimate.plant))), ".", ms=2)
        if estimate.method == "three_point":
            coherence.semilogx(estimate.frequency, estimate.coherence_s, label="d -> u (S)")
            coherence.semilogx(estimate.frequency, estimate.coherence_ps, label="d -> y (PS)")
    frequency = np.geomspace(estimates[0].frequency.min(), estimates[0].frequency.max(), 800)
    model = model_frf(result.plant, frequency, sample_time)
    magnitude.loglog(frequency, np.abs(model), "k-", label="fitted 2-mass model")
    phase.semilogx(frequency, np.degrees(np.unwrap(np.angle(model))), "k-")
    magnitude.set_ylabel("|G| (m/N)")
    phase.set_ylabel("phase (deg)")
    coherence.set_ylabel("coherence")
    coherence.set_xlabel("frequency (Hz)")
    magnitude.legend()
    coherence.legend()
    magnitude.set_title(f"force to carriage position; resonance {result.resonance_hz:.1f} Hz")
    path = folder / "frf_bode.png"
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return [str(path)]


def plot_breakaway(records, ramps, folder) -> list[str]:
    """Displacement over force of every ramp, with the three breakaway forces marked (Fig. 2.9)."""
    plt = _pyplot()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    figure, axis = plt.subplots(figsize=(8, 5))
    for record, ramp in zip(records, ramps):
        force = ramp.direction * record.force
        displacement = ramp.direction * (record.carriage - record.carriage[0])
        line, = axis.plot(force, displacement * 1e9, label=f"{record.label} ({'+' if ramp.direction > 0 else '-'})")
        for value, marker in ((ramp.micro_motion_n, "o"), (ramp.local_slip_n, "s"), (ramp.global_slip_n, "^")):
            if np.isfinite(value):
                axis.axvline(value, color=line.get_color(), ls=":", lw=0.8)
                axis.plot([value], [0.0], marker, color=line.get_color())
    axis.set_xlabel("|force| (N)")
    axis.set_ylabel("displacement (nm)")
    axis.set_title("breakaway: o first micro-motion, s local slip, ^ global slip")
    axis.legend(fontsize=7)
    path = folder / "breakaway.png"
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return [str(path)]


def plot_friction_curve(velocity, force, curves, folder) -> list[str]:
    """Mean force over velocity with the fitted characteristic of each direction (Fig. 2.12)."""
    from stage_control.identification.friction import stribeck_level
    plt = _pyplot()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    figure, axis = plt.subplots(figsize=(8, 5))
    axis.plot(velocity * 1e3, force, "o", label="steady runs (mean force)")
    for curve in curves:
        speed = np.linspace(0.0, np.max(np.abs(velocity)), 300)
        axis.plot(curve.direction * speed * 1e3,
                  curve.direction * stribeck_level(speed, curve.static_n, curve.coulomb_n,
                                                   curve.viscous_ns_per_m, 1.0 / curve.stribeck_velocity_m_per_s),
                  "-", label=f"fit ({'+' if curve.direction > 0 else '-'})")
        axis.plot([0.0], [curve.direction * curve.static_n], "ko", mfc="none")
    axis.set_xlabel("velocity (mm/s)")
    axis.set_ylabel("friction force (N)")
    axis.legend()
    path = folder / "friction_curve.png"
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return [str(path)]
