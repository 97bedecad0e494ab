"""The campaign's figures: the RMSE distribution of each controller, and success over the spread.

Built on :class:`matplotlib.figure.Figure` with the Agg canvas, as :mod:`nmpc_offboard.sim.plots`
does: no pyplot state, no GUI backend, safe in any process.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from nmpc_offboard.campaign.metrics import STATUS_OK
from nmpc_offboard.sim.plots import save_figure

SPREAD_BINS = 6
# How each drawn quantity is labelled on its axis.
AXIS_LABELS = {
    "mass_kg": "mass [kg]", "inertia": "inertia factor", "ixx_kg_m2": "Ixx [kg m²]",
    "iyy_kg_m2": "Iyy [kg m²]", "izz_kg_m2": "Izz [kg m²]", "jr_kg_m2": "Jr [kg m²]",
    "arm_length_m": "arm length [m]", "thrust_coeff_n_s2": "thrust coeff. b [N s²]",
    "drag_coeff_nm_s2": "drag coeff. d [N m s²]", "omega_max_rad_s": "weakest rotor Ω_max [rad/s]",
    "friction_xy_per_s": "K_a^x,y [1/s]", "friction_z_per_s": "K_a^z [1/s]",
    "fault_fraction": "faulty rotor keeps [share of Ω_max]",
}


def write_campaign_plots(rows: Sequence[dict[str, Any]], out_dir: str | Path) -> list[Path]:
    """Both figures into ``out_dir`` (the spread figure only when something was drawn)."""
    out = Path(out_dir)
    if not rows:
        return []
    written = [plot_rmse_cdf(rows, out / "rmse_cdf.png")]
    if any(json.loads(row["draws_json"]) for row in rows):
        written.append(plot_success_spread(rows, out / "success_spread.png"))
    return written


def _controllers(rows: Sequence[dict[str, Any]]) -> list[str]:
    return list(dict.fromkeys(row["controller"] for row in rows))


def plot_rmse_cdf(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """Empirical CDF of the position RMSE, one curve per controller (log axis). Runs without an
    RMSE (errors, divergence) count as failures beyond the right edge: a curve that stops short
    of 1 says how many."""
    fig = Figure(figsize=(8, 5), layout="constrained")
    ax = fig.subplots()
    for label in _controllers(rows):
        mine = [row for row in rows if row["controller"] == label]
        rmse = np.sort([row["rmse_pos_m"] for row in mine
                        if row["status"] == STATUS_OK and row["rmse_pos_m"] is not None])
        if rmse.size:
            frac = np.arange(0, rmse.size + 1) / len(mine)  # from 0, just left of the best run
            ax.step(np.r_[rmse[0], rmse], frac, where="post", label=f"{label} ({len(mine)} runs)")
    ax.set_xscale("log")
    ax.set_xlabel("position RMSE [m]")
    ax.set_ylabel("fraction of runs")
    ax.set_ylim(0.0, 1.02)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.suptitle(f"Position RMSE over {len(rows)} runs")
    return save_figure(fig, path)


def plot_success_spread(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """Success rate against each drawn quantity (equal-width bins), one line per controller."""
    draws = [json.loads(row["draws_json"]) for row in rows]
    keys = list(dict.fromkeys(k for d in draws for k in d))
    fig = Figure(figsize=(4.2 * min(len(keys), 3), 3.6 * ((len(keys) + 2) // 3)), layout="constrained")
    axes = np.atleast_1d(fig.subplots((len(keys) + 2) // 3, min(len(keys), 3), squeeze=False)).ravel()
    for ax, key in zip(axes, keys, strict=False):
        values = np.array([d.get(key, np.nan) for d in draws], dtype=float)
        lo, hi = np.nanmin(values), np.nanmax(values)
        edges = np.linspace(lo, hi if hi > lo else lo + 1e-12, SPREAD_BINS + 1)
        centres = 0.5 * (edges[:-1] + edges[1:])
        for label in _controllers(rows):
            mask = np.array([row["controller"] == label for row in rows])
            ok = np.array([bool(row["success"]) for row in rows])
            idx = np.clip(np.digitize(values, edges[1:-1]), 0, SPREAD_BINS - 1)
            rate = [np.mean(ok[mask & (idx == b)]) if np.any(mask & (idx == b)) else np.nan
                    for b in range(SPREAD_BINS)]
            ax.plot(centres, rate, marker="o", label=label)
        ax.set_xlabel(AXIS_LABELS.get(key, key))
        ax.set_ylabel("success rate")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(True, alpha=0.3)
    for ax in axes[len(keys):]:
        ax.set_visible(False)
    axes[0].legend(loc="lower left", fontsize=8)
    fig.suptitle("Success over the parameter spread")
    return save_figure(fig, path)
