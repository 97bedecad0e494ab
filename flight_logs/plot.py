"""``flight-log plot``: the paper's figures from a controller log, the stub's log, or both.

Positions and heading with their references, rotor speeds, the 3-D trajectory and the solve
times; with both logs, the stub's ground truth is drawn over the controller's estimate. Times
are seconds from the earliest message of the logs (the vehicle's clock in lockstep runs).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from flight_logs import series, topics
from flight_logs.errors import LogReadError, LogWriteError, UsageError
from flight_logs.reader import FlightLog

_AXES = (("x", topics.STATE_INDEX["x"], 0, "x [m]"), ("y", topics.STATE_INDEX["y"], 1, "y [m]"),
         ("z", topics.STATE_INDEX["z"], 2, "z [m]"), ("psi", topics.STATE_INDEX["psi"], 3, "ψ [rad]"))


class _Data:
    """The series of one plot job, taken from whichever log holds them."""

    def __init__(self, logs: Sequence[FlightLog]) -> None:
        by_role = {series.role(log): log for log in logs}
        controller = by_role.get(topics.ROLE_CONTROLLER)
        stub = by_role.get(topics.ROLE_STUB)
        if len(by_role) < len(logs):
            raise UsageError("plot: give at most one controller log and one stub log")
        self.estimate = series.estimate(controller) if controller else None
        self.reference = series.reference_now(controller) if controller else None
        self.commanded = series.commanded_rotor_speeds(controller) if controller else None
        self.solve_ms = series.solve_times_ms(controller) if controller else None
        self.truth = series.ground_truth(stub) if stub else None
        self.rotors = series.true_rotor_speeds(stub) if stub else None
        if stub and self.commanded is None:
            self.commanded = series.commanded_rotor_speeds(stub)
        present = [s for s in (self.estimate, self.truth, self.reference) if s is not None]
        if not present:
            names = ", ".join(str(log.path) for log in logs)
            raise LogReadError(names, f"nothing to plot: no {topics.ESTIMATOR_STATE}, "
                               f"{topics.SIM_GROUND_TRUTH} or {topics.NMPC_REFERENCE} messages")
        every = [s for s in (self.estimate, self.truth, self.reference, self.commanded, self.rotors,
                             self.solve_ms) if s is not None]
        self.t0_ns = min(int(s[0][0]) for s in every if len(s[0]))

    def seconds(self, t_ns: np.ndarray) -> np.ndarray:
        return (t_ns - self.t0_ns) / 1e9


def plot_logs(logs: Sequence[FlightLog], out_dir: str | Path) -> list[Path]:
    """Write the figures as PNG files into ``out_dir``; return their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = _Data(logs)
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LogWriteError(out, exc.strerror or str(exc)) from None
    figures = {"states.png": _states(plt, data), "trajectory3d.png": _trajectory(plt, data)}
    if data.commanded is not None or data.rotors is not None:
        figures["rotors.png"] = _rotors(plt, data)
    if data.solve_ms is not None:
        figures["solver.png"] = _solver(plt, data)
    paths = []
    for name, fig in figures.items():
        path = out / name
        try:
            fig.savefig(path, dpi=110)
        except OSError as exc:
            raise LogWriteError(path, exc.strerror or str(exc)) from None
        finally:
            plt.close(fig)
        paths.append(path)
    return paths


def _states(plt, data: _Data):
    fig, axes = plt.subplots(4, 1, sharex=True, figsize=(8, 9))
    for ax, (_, state_i, ref_i, label) in zip(axes, _AXES, strict=True):
        if data.reference is not None:
            ax.plot(data.seconds(data.reference[0]), data.reference[1][:, ref_i], "k--", lw=1.2, zorder=3,
                    label="reference")
        if data.truth is not None:
            ax.plot(data.seconds(data.truth[0]), data.truth[1][:, state_i], lw=1.4, label="ground truth")
        if data.estimate is not None:
            ax.plot(data.seconds(data.estimate[0]), data.estimate[1][:, state_i], lw=1.0, label="estimate")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle("Position and heading")
    fig.tight_layout()
    return fig


def _rotors(plt, data: _Data):
    fig, axes = plt.subplots(4, 1, sharex=True, figsize=(8, 8))
    for i, ax in enumerate(axes):
        if data.rotors is not None:
            ax.plot(data.seconds(data.rotors[0]), data.rotors[1][:, i], lw=1.4, label="rotor (stub)")
        if data.commanded is not None:
            ax.step(data.seconds(data.commanded[0]), data.commanded[1][:, i], where="post", lw=1.0,
                    label="commanded")
        ax.set_ylabel(f"Ω{i + 1} [rad/s]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle("Rotor speeds")
    fig.tight_layout()
    return fig


def _trajectory(plt, data: _Data):
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    ix, iy, iz = (topics.STATE_INDEX[k] for k in ("x", "y", "z"))
    if data.reference is not None:
        r = data.reference[1]
        ax.plot(r[:, 0], r[:, 1], r[:, 2], "k--", lw=1.2, label="reference")
    for name, s in (("ground truth", data.truth), ("estimate", data.estimate)):
        if s is not None:
            ax.plot(s[1][:, ix], s[1][:, iy], s[1][:, iz], lw=1.2, label=name)
    ax.set_xlabel("x (east) [m]")
    ax.set_ylabel("y (north) [m]")
    ax.set_zlabel("z (up) [m]")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("3-D trajectory")
    fig.tight_layout()
    return fig


def _solver(plt, data: _Data):
    fig, ax = plt.subplots(figsize=(8, 3))
    t, ms = data.solve_ms
    ax.plot(data.seconds(t), ms, ".", ms=3)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("solve [ms]")
    ax.grid(True, alpha=0.3)
    ax.set_title("NMPC solve time per step")
    fig.tight_layout()
    return fig
