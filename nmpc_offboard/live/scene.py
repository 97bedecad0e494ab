"""The 3-D scene of a flight, described in plain values: the vehicle, its paths, its bounds.

What Foxglove's 3-D panel draws of one control step, built from the records the controller
writes (:mod:`flight_logs.topics`) and the vehicle's parameters; :mod:`nmpc_offboard.live.publish`
turns the description into ``foxglove.SceneUpdate`` messages. Kept free of the SDK's types,
whose fields cannot be read back, so tests check the geometry and colours here.

All positions are in the paper's ENU world frame (``world``), quaternions (w, x, y, z) of the
FLU body; rotor i of (3) sits at arm length ℓ along +x, +y, −x, −y of the body ("+" layout,
DESIGN.md §2).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from nmpc_offboard.frames import rotation_from_quaternion_wxyz
from nmpc_offboard.model import PHI, PSI, THETA, X, Y, Z
from nmpc_offboard.params import VehicleParams

Vector = tuple[float, float, float]
Rgba = tuple[float, float, float, float]

# Body-frame rotor positions per unit arm length (rotor 1 front, 2 left, 3 rear, 4 right).
ROTOR_DIRECTIONS_FLU = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (-1.0, 0.0, 0.0), (0.0, -1.0, 0.0))
ROTOR_DIAMETER_PER_ARM = 0.6  # a rotor disc's diameter relative to ℓ
ARM_WIDTH_M = 0.02
PATH_THICKNESS_M = 0.015
BOUND_TOUCH_REL = 1e-3  # a predicted state this close to a bound (of the bound's range) is on it
POSITION_EXTENT_M = 5.0  # a free side of a position bound is drawn this far from the vehicle
TILT_OUTLINE_POINTS = 6  # per side of the (φ, θ) box

REFERENCE_RGBA: Rgba = (1.0, 0.55, 0.0, 1.0)
PREDICTION_RGBA: Rgba = (0.1, 0.8, 0.3, 1.0)
ON_BOUND_RGBA: Rgba = (0.95, 0.1, 0.1, 1.0)
BODY_RGBA: Rgba = (0.25, 0.25, 0.28, 1.0)
BOUNDS_RGBA: Rgba = (0.4, 0.6, 1.0, 0.12)
TILT_RGBA: Rgba = (0.6, 0.6, 0.6, 0.9)
LABEL_RGBA: Rgba = (1.0, 1.0, 1.0, 1.0)


@dataclass(frozen=True)
class Solid:
    """A cuboid (``shape`` "cube") or a cylinder along its own z axis ("cylinder", ``size_m`` =
    diameter, diameter, height): centre (m), orientation (wxyz), size (m) along its own axes."""

    shape: str
    centre_m: Vector
    q_wxyz: tuple[float, float, float, float]
    size_m: Vector
    rgba: Rgba


@dataclass(frozen=True)
class Polyline:
    """Points joined in order (closed when ``loop``); ``point_rgba`` colours each point."""

    points_m: tuple[Vector, ...]
    rgba: Rgba
    thickness_m: float = PATH_THICKNESS_M
    loop: bool = False
    point_rgba: tuple[Rgba, ...] = ()


@dataclass(frozen=True)
class Label:
    """Text facing the camera, anchored at a point."""

    anchor_m: Vector
    text: str
    size_m: float = 0.05
    rgba: Rgba = LABEL_RGBA


@dataclass(frozen=True)
class Entity:
    """One thing of the scene, replaced as a whole at each update (by ``id``)."""

    id: str
    solids: tuple[Solid, ...] = ()
    lines: tuple[Polyline, ...] = ()
    labels: tuple[Label, ...] = ()


@dataclass
class SceneInputs:
    """The latest records the scene is drawn from (None until seen).

    ``pose``: (position m, q wxyz) of the vehicle (estimate, or the stub's truth);
    ``omega_rad_s``: its rotor speeds; ``reference``: the reference window rows
    [x, y, z, ψ]; ``predicted``: the predicted states (H_p + 1) × 12; ``bounds``: (lo, hi) on
    the predicted states, each H_p × 12 with None for a free side.
    """

    pose: tuple[Sequence[float], Sequence[float]] | None = None
    omega_rad_s: Sequence[float] | None = None
    reference: Sequence[Sequence[float]] | None = None
    predicted: Sequence[Sequence[float]] | None = None
    bounds: tuple[Sequence[Sequence[float | None]], Sequence[Sequence[float | None]]] | None = None


def share_rgba(share: float) -> Rgba:
    """Colour of a rotor running at ``share`` of its Ω_max: blue (0) → green (½) → red (1);
    clipped to [0, 1], grey when unknown (NaN)."""
    if not math.isfinite(share):
        return (0.5, 0.5, 0.5, 1.0)
    s = min(max(share, 0.0), 1.0)
    if s <= 0.5:
        t = s / 0.5
        return (0.0, t, 1.0 - t, 1.0)
    t = (s - 0.5) / 0.5
    return (t, 1.0 - t, 0.0, 1.0)


def _vec(v: Sequence[float] | np.ndarray) -> Vector:
    return (float(v[0]), float(v[1]), float(v[2]))


def vehicle_entity(position_m: Sequence[float], q_wxyz: Sequence[float], omega_rad_s: Sequence[float] | None,
                   params: VehicleParams) -> Entity:
    """The body (two crossed arms) and the four rotors, each coloured by its share of Ω_max and
    labelled with it in per cent."""
    p = np.asarray(position_m, dtype=float)
    q = tuple(float(v) for v in q_wxyz)
    arm = params.arm_length_m
    centres = (p + arm * np.asarray(ROTOR_DIRECTIONS_FLU) @ rotation_from_quaternion_wxyz(q).T).tolist()
    span = 2.0 * arm + ROTOR_DIAMETER_PER_ARM * arm
    centre = _vec(p)
    solids = [Solid("cube", centre, q, (span, ARM_WIDTH_M, ARM_WIDTH_M), BODY_RGBA),
              Solid("cube", centre, q, (ARM_WIDTH_M, span, ARM_WIDTH_M), BODY_RGBA)]
    shares = ([math.nan] * 4 if omega_rad_s is None else
              [float(w) / float(m) for w, m in zip(omega_rad_s, params.omega_max_rad_s, strict=True)])
    diameter = ROTOR_DIAMETER_PER_ARM * arm
    labels = []
    for i, ((x, y, z), share) in enumerate(zip(centres, shares, strict=True)):
        solids.append(Solid("cylinder", (x, y, z), q, (diameter, diameter, ARM_WIDTH_M), share_rgba(share)))
        text = f"Ω{i + 1} ?" if not math.isfinite(share) else f"Ω{i + 1} {100.0 * share:.0f}%"
        labels.append(Label((x, y, z + 0.6 * arm), text))
    return Entity("vehicle", solids=tuple(solids), labels=tuple(labels))


def reference_entity(reference: Sequence[Sequence[float]]) -> Entity:
    """The reference window: its positions joined, and a marker at the present row."""
    rows = [(float(r[0]), float(r[1]), float(r[2])) for r in reference]
    size = (0.04, 0.04, 0.04)
    marker = (Solid("cube", rows[0], (1.0, 0.0, 0.0, 0.0), size, REFERENCE_RGBA),) if rows else ()
    return Entity("reference", solids=marker,
                  lines=(Polyline(tuple(rows), REFERENCE_RGBA),))


def _bound_arrays(bounds: tuple[Sequence[Sequence[float | None]], Sequence[Sequence[float | None]]]
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) as float arrays, a free side as ∓inf."""
    def side(rows: Sequence[Sequence[float | None]], free: float) -> np.ndarray:
        return np.array([[free if v is None else v for v in row] for row in rows], dtype=float)

    return side(bounds[0], -np.inf), side(bounds[1], np.inf)


def on_bound(states: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Per row of ``states`` (N × n, with lo and hi of the same shape): whether a component sits
    on (or beyond) its bound, within BOUND_TOUCH_REL of the bound's range (of 1 when a side is
    free)."""
    width = np.where(np.isfinite(lo) & np.isfinite(hi), np.abs(hi - lo), 1.0)
    tol = BOUND_TOUCH_REL * np.maximum(width, 1e-9)
    return np.any((states <= lo + tol) | (states >= hi - tol), axis=-1)


def prediction_entity(predicted: Sequence[Sequence[float]],
                      bounds: tuple[Sequence[Sequence[float | None]], Sequence[Sequence[float | None]]] | None
                      ) -> Entity:
    """The predicted horizon X_0..X_H as a path; a point on one of its step's bounds is red."""
    x = np.asarray(predicted, dtype=float).reshape(-1, 12)
    points = tuple(map(tuple, x[:, [X, Y, Z]].tolist()))
    touching = np.zeros(len(x), dtype=bool)
    if bounds is not None and len(x) > 1:  # the bounds are for X_1..X_H
        lo, hi = _bound_arrays(bounds)
        n = min(len(x) - 1, len(lo))
        touching[1:n + 1] = on_bound(x[1:n + 1], lo[:n], hi[:n])
    colours = tuple(ON_BOUND_RGBA if t else PREDICTION_RGBA for t in touching)
    return Entity("prediction", lines=(Polyline(points, PREDICTION_RGBA, point_rgba=colours),))


def position_box(lo: Sequence[float | None], hi: Sequence[float | None], around_m: Sequence[float]
                 ) -> Solid | None:
    """The box of the bounds on x, y, z (a free side drawn POSITION_EXTENT_M from ``around_m``);
    None when every position is free."""
    if all(lo[i] is None and hi[i] is None for i in (X, Y, Z)):
        return None
    centre, size = [], []
    for axis, i in enumerate((X, Y, Z)):
        a = lo[i] if lo[i] is not None else float(around_m[axis]) - POSITION_EXTENT_M
        b = hi[i] if hi[i] is not None else float(around_m[axis]) + POSITION_EXTENT_M
        centre.append(0.5 * (a + b))
        size.append(max(b - a, 0.0))
    return Solid("cube", _vec(centre), (1.0, 0.0, 0.0, 0.0), _vec(size), BOUNDS_RGBA)


def tilt_outline(lo: Sequence[float | None], hi: Sequence[float | None], position_m: Sequence[float],
                 yaw_rad: float, length_m: float) -> tuple[Vector, ...]:
    """Where the body z axis (thrust direction) may point within the bounds on φ and θ at
    heading ``yaw_rad``: the image of the edge of the (φ, θ) box, drawn ``length_m`` from the
    vehicle. Empty when roll or pitch is free."""
    bounds = (lo[PHI], hi[PHI], lo[THETA], hi[THETA])
    if any(b is None for b in bounds):
        return ()
    phi_lo, phi_hi, th_lo, th_hi = (float(b) for b in bounds)
    t = np.arange(TILT_OUTLINE_POINTS) / TILT_OUTLINE_POINTS
    phi = np.concatenate([phi_lo + (phi_hi - phi_lo) * t, np.full_like(t, phi_hi),
                          phi_hi - (phi_hi - phi_lo) * t, np.full_like(t, phi_lo)])
    theta = np.concatenate([np.full_like(t, th_lo), th_lo + (th_hi - th_lo) * t,
                            np.full_like(t, th_hi), th_hi - (th_hi - th_lo) * t])
    # The third column of R = Rz(ψ)·Ry(θ)·Rx(φ) (frames.rotation_from_euler_zyx), for all at once.
    sp, cp, st, ct = np.sin(phi), np.cos(phi), np.sin(theta), np.cos(theta)
    sy, cy = math.sin(yaw_rad), math.cos(yaw_rad)
    axes = np.stack([cy * st * cp + sy * sp, sy * st * cp - cy * sp, ct * cp], axis=1)
    points = np.asarray(position_m, dtype=float) + length_m * axes
    return tuple(map(tuple, points.tolist()))


def bounds_entity(bounds: tuple[Sequence[Sequence[float | None]], Sequence[Sequence[float | None]]],
                  position_m: Sequence[float], q_wxyz: Sequence[float], predicted_now: Sequence[float] | None,
                  params: VehicleParams) -> Entity:
    """The first predicted step's bounds: the position box, and the tilt limit as the outline
    of allowed thrust directions with the present one (red when the estimate is on a bound)."""
    lo, hi = bounds[0][0], bounds[1][0]
    box = position_box(lo, hi, position_m)
    R = rotation_from_quaternion_wxyz(q_wxyz)
    yaw = float(predicted_now[PSI]) if predicted_now is not None else math.atan2(R[1, 0], R[0, 0])
    length = 3.0 * params.arm_length_m
    outline = tilt_outline(lo, hi, position_m, yaw, length)
    lines = []
    if outline:
        tilt_lo, tilt_hi = _bound_arrays(([[lo[PHI], lo[THETA]]], [[hi[PHI], hi[THETA]]]))
        touching = predicted_now is not None and bool(
            on_bound(np.array([[predicted_now[PHI], predicted_now[THETA]]]), tilt_lo, tilt_hi)[0])
        colour = ON_BOUND_RGBA if touching else TILT_RGBA
        p = np.asarray(position_m, dtype=float)
        lines = [Polyline(outline, colour, thickness_m=0.008, loop=True),
                 Polyline((_vec(p), _vec(p + length * R[:, 2])), colour, thickness_m=0.008)]
    return Entity("bounds", solids=(box,) if box else (), lines=tuple(lines))


def describe(inputs: SceneInputs, params: VehicleParams) -> list[Entity]:
    """The scene of the latest records; what is not known yet is left out."""
    entities = []
    if inputs.pose is not None:
        position, q = inputs.pose
        entities.append(vehicle_entity(position, q, inputs.omega_rad_s, params))
        if inputs.bounds is not None and len(inputs.bounds[0]):
            now = inputs.predicted[0] if inputs.predicted else None
            entities.append(bounds_entity(inputs.bounds, position, q, now, params))
    if inputs.reference:
        entities.append(reference_entity(inputs.reference))
    if inputs.predicted:
        entities.append(prediction_entity(inputs.predicted, inputs.bounds))
    return entities
