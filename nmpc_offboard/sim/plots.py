"""PNG figures of closed-loop runs, reproducing Figures 2-5 of the paper.

Figures are built on :class:`matplotlib.figure.Figure` with the Agg canvas directly, never
through ``pyplot``: no global figure registry, no GUI backend, nothing left behind between calls.
Each function takes one or several :class:`~nmpc_offboard.sim.result.SimulationResult` (several
scenarios overlay, as in the paper) and writes one file.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from nmpc_offboard.model import DZ, PSI, X, Y, Z
from nmpc_offboard.sim.result import SimulationResult

REF_STYLE = {"color": "red", "linestyle": "--", "linewidth": 1.2}
DPI = 110


def _label(result: SimulationResult, results: Sequence[SimulationResult]) -> str:
    controllers = {r.controller for r in results}
    return result.scenario if len(controllers) == 1 else f"{result.controller} / {result.scenario}"


def _save_grid(fig: Figure, axes: np.ndarray, title: str, path: str | Path) -> Path:
    """Finish a 2×2 grid of time plots (time axis on the bottom row, one legend, the title), save it."""
    for ax in axes[2:]:
        ax.set_xlabel("t [s]")
    axes[0].legend(loc="best", fontsize=8)
    fig.suptitle(title)
    return save_figure(fig, Path(path))


def save_figure(fig: Figure, path: Path) -> Path:
    """Render ``fig`` on the Agg canvas into ``path``, making its folder (shared with the
    campaign's figures)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=DPI)
    return path


def plot_tracking(results: Sequence[SimulationResult], path: str | Path) -> Path:
    """Figure 2: x, y, z and ψ against time, with the reference dashed in red."""
    fig = Figure(figsize=(10, 7), layout="constrained")
    axes = fig.subplots(2, 2, sharex=True).ravel()
    columns = ((X, "x [m]"), (Y, "y [m]"), (Z, "z [m]"), (PSI, "ψ [rad]"))
    for j, (ax, (idx, name)) in enumerate(zip(axes, columns, strict=True)):
        for r in results:
            ax.plot(r.t, r.x[:, idx], label=_label(r, results))
        ax.plot(results[0].t, results[0].reference[:, j], label="reference", **REF_STYLE)
        ax.set_ylabel(name)
        ax.grid(True, alpha=0.3)
    return _save_grid(fig, axes, "Tracking of x, y, z and ψ (cf. Figure 2)", path)


def plot_rotors(results: Sequence[SimulationResult], path: str | Path) -> Path:
    """Figure 3: the four rotor speeds with their (possibly fault-reduced) bounds."""
    fig = Figure(figsize=(10, 7), layout="constrained")
    axes = fig.subplots(2, 2, sharex=True).ravel()
    for i, ax in enumerate(axes):
        for r in results:
            ax.step(r.t, r.omega[:, i], where="post", label=_label(r, results))
        drawn: list[np.ndarray] = []
        for r in results:  # each distinct bound history once (faults differ between runs)
            bounds = np.column_stack([r.omega_min[:, i], r.omega_max[:, i]])
            if any(b.shape == bounds.shape and np.array_equal(b, bounds) for b in drawn):
                continue
            ax.step(r.t, bounds[:, 1], where="post", color="black", linestyle=":",
                    label="Ω bounds" if not drawn else None)
            ax.step(r.t, bounds[:, 0], where="post", color="black", linestyle=":")
            drawn.append(bounds)
        ax.set_ylabel(f"Ω{i + 1} [rad/s]")
        ax.grid(True, alpha=0.3)
    return _save_grid(fig, axes, "Rotor speeds (cf. Figure 3)", path)


def plot_trajectory_3d(results: Sequence[SimulationResult], path: str | Path) -> Path:
    """Figure 4: the flown path in space with the reference path."""
    fig = Figure(figsize=(8, 7), layout="constrained")
    ax = fig.add_subplot(projection="3d")
    for r in results:
        ax.plot(r.x[:, X], r.x[:, Y], r.x[:, Z], label=_label(r, results))
    ref = results[0].reference
    ax.plot(ref[:, 0], ref[:, 1], ref[:, 2], label="reference", **REF_STYLE)
    first = results[0].x
    ax.scatter(*first[0, [X, Y, Z]], color="green", label="start")
    ax.scatter(*first[-1, [X, Y, Z]], color="black", marker="x", label="end")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("Trajectory (cf. Figure 4)")
    return save_figure(fig, Path(path))


def plot_disturbance(result: SimulationResult, path: str | Path) -> Path:
    """Figure 5: z, its tracking error and ż around the impulses in ż (dotted: kicked steps)."""
    fig = Figure(figsize=(10, 8), layout="constrained")
    ax_z, ax_e, ax_v = fig.subplots(3, 1, sharex=True)
    ax_z.plot(result.fine_t, result.fine_x[:, Z], label="z")
    ax_z.plot(result.t, result.reference[:, 2], label="reference", **REF_STYLE)
    ax_e.plot(result.t, 100.0 * (result.x[:, Z] - result.reference[:, 2]), label="z − z_ref")
    ax_v.plot(result.fine_t, result.fine_x[:, DZ], label="ż")
    for k, dv in result.impulses:
        for ax in (ax_z, ax_e, ax_v):
            ax.axvline(k * result.ts_s, color="grey", linestyle=":")
        ax_v.annotate(f"k={k}: Δż={dv:+.1f} m/s", (k * result.ts_s, dv), fontsize=8)
    ax_z.set_ylabel("z [m]")
    ax_e.set_ylabel("z error [cm]")
    ax_v.set_ylabel("ż [m/s]")
    ax_v.set_xlabel("t [s]")
    for ax in (ax_z, ax_e, ax_v):
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    fig.suptitle(f"Impulse disturbances in ż (cf. Figure 5), {result.controller}")
    return save_figure(fig, Path(path))


def write_plots(results: SimulationResult | Sequence[SimulationResult], out_dir: str | Path
                ) -> list[Path]:
    """All figures for the runs into ``out_dir``; Figure 5 only for runs with impulses."""
    runs = [results] if isinstance(results, SimulationResult) else list(results)
    if not runs:
        raise ValueError("no simulation results to plot")
    out = Path(out_dir)
    paths = [
        plot_tracking(runs, out / "figure2_tracking.png"),
        plot_rotors(runs, out / "figure3_rotors.png"),
        plot_trajectory_3d(runs, out / "figure4_trajectory.png"),
    ]
    kicked = [r for r in runs if r.impulses]
    for r in kicked:
        name = "figure5_disturbance.png" if len(kicked) == 1 else \
            f"figure5_disturbance_{r.controller}_{r.scenario}.png"
        paths.append(plot_disturbance(r, out / name))
    return paths


__all__ = ["plot_disturbance", "plot_rotors", "plot_tracking", "plot_trajectory_3d", "save_figure",
           "write_plots"]
