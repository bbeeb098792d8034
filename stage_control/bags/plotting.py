"""PNG plots of settling runs (matplotlib is an optional extra).

* :func:`plot_run`: the error with the band and the reset/switch instants, and
  the force (the layout of Fig. 3.8); for 2-DOF runs also both positions and the
  internal force on the carriage (Figs 4.13-4.15).
* :func:`plot_phase_plane`: ``x1`` against ``x2`` (Figs 4.7/4.8).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

INSTALL_HINT = ("plots need matplotlib: pip install 'matplotlib>=3.8' "
                "(or install this package with the [plot] extra)")


def require_matplotlib() -> str:
    """Empty string when matplotlib can be imported, else how to get it."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return INSTALL_HINT
    return ""


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


@dataclass
class RunSignals:
    """What a plot needs of one run; SI units."""

    title: str
    time: np.ndarray
    error: np.ndarray
    force: np.ndarray
    band: float
    reset_times: list = field(default_factory=list)
    switch_times: list = field(default_factory=list)
    motor_position: np.ndarray | None = None
    load_position: np.ndarray | None = None
    internal_force: np.ndarray | None = None
    integral: np.ndarray | None = None


def signals_from_trace(trace, title: str | None = None) -> RunSignals:
    """:class:`RunSignals` of an in-process :class:`~stage_control.simulation.Trace`."""
    scenario = trace.scenario
    plant = scenario.preset.plant
    two_mass = plant.dof == 2
    internal = None
    if two_mass:
        x1, x2 = trace.positions[:, 0], trace.positions[:, 1]
        v1, v2 = trace.velocities[:, 0], trace.velocities[:, 1]
        internal = plant.stiffness * (x2 - x1) + plant.damping * (v2 - v1)
    return RunSignals(
        title=title or f"{scenario.preset.name} / {scenario.controller.strategy}",
        time=trace.time, error=trace.error, force=trace.force, band=scenario.band,
        reset_times=[e.time for e in trace.events if e.kind == "reset"],
        switch_times=[e.time for e in trace.events if e.kind == "switch"],
        motor_position=trace.positions[:, 0] if two_mass else None,
        load_position=trace.positions[:, -1] if two_mass else None,
        internal_force=internal, integral=trace.integral)


def plot_run(signals: RunSignals, path: str) -> None:
    """Write the run plot to ``path`` (PNG)."""
    plt = _pyplot()
    two_mass = signals.motor_position is not None
    rows = 4 if two_mass else 2
    figure, axes = plt.subplots(rows, 1, figsize=(9, 2.4 * rows), sharex=True)
    scale, unit = _length_scale(np.max(np.abs(signals.error)) if signals.error.size else 1.0)
    ax = axes[0]
    ax.plot(signals.time, signals.error * scale, color="black", lw=0.9, label="error")
    for sign in (1, -1):
        ax.axhline(sign * signals.band * scale, color="grey", ls="--", lw=0.8)
    _mark(ax, signals, signals.error * scale)
    ax.set_ylabel(f"error [{unit}]")
    ax.set_title(signals.title)
    ax.legend(loc="upper right", fontsize=8)
    ax = axes[1]
    ax.plot(signals.time, signals.force, color="tab:red", lw=0.9, label="command u")
    if signals.integral is not None:
        ax.plot(signals.time, signals.integral, color="tab:blue", lw=0.8, label="integral term")
    ax.set_ylabel("force [N]")
    ax.legend(loc="upper right", fontsize=8)
    if two_mass:
        pscale, punit = _length_scale(max(np.max(np.abs(signals.load_position)), 1e-12))
        ax = axes[2]
        ax.plot(signals.time, signals.motor_position * pscale, ls="--", label="x1 (motor)")
        ax.plot(signals.time, signals.load_position * pscale, label="x2 (carriage)")
        ax.set_ylabel(f"position [{punit}]")
        ax.legend(loc="lower right", fontsize=8)
        ax = axes[3]
        ax.plot(signals.time, signals.internal_force, color="black", lw=0.8, label="F_int (4.19)")
        if signals.integral is not None:
            ax.plot(signals.time, signals.integral, color="tab:red", lw=0.8, label="integrator force")
        ax.set_ylabel("force [N]")
        ax.legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time [s]")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def plot_phase_plane(trajectories, path: str, title: str = "phase plane",
                     equilibrium_x2: tuple[float, float] | None = None) -> None:
    """``trajectories``: list of ``(label, x1, x2)`` arrays in m; writes a PNG."""
    plt = _pyplot()
    figure, ax = plt.subplots(figsize=(6, 5))
    for label, x1, x2 in trajectories:
        ax.plot(x2, x1, lw=0.8, label=label)
    if equilibrium_x2 is not None:
        ax.axvspan(*equilibrium_x2, color="red", alpha=0.15, label="equilibrium set")
    ax.set_xlabel("x2 [m]")
    ax.set_ylabel("x1 [m]")
    ax.set_title(title)
    ax.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def _mark(ax, signals: RunSignals, values: np.ndarray) -> None:
    for times, marker, label in ((signals.reset_times, "o", "reset"),
                                 (signals.switch_times, "s", "switch")):
        if times:
            idx = np.clip(np.searchsorted(signals.time, times), 0, len(values) - 1)
            ax.plot(signals.time[idx], values[idx], marker, mfc="none", color="tab:red", label=label)


def _length_scale(magnitude: float) -> tuple[float, str]:
    for scale, unit in ((1e9, "nm"), (1e6, "um"), (1e3, "mm")):
        if magnitude * scale < 5000:
            return scale, unit
    return 1.0, "m"


def plot_trace(trace, path: str) -> None:
    """Plot an in-process simulation run."""
    plot_run(signals_from_trace(trace), path)
