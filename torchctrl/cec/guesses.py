"""Initial guesses that pass an obstacle on a chosen side (for the CEC's multi-start).

A local NLP solve keeps the homotopy class of its warm start: a plan that passes an obstacle
on the far side, or presses against it while the reference runs away on the other side,
stays there. These guesses put the plan on each side of the nearest obstacle, so that the
multi-start can compare both classes and keep the cheaper converged plan.
"""

from __future__ import annotations

import math

import numpy as np

from torchctrl.model import wrap_angle

__all__ = ["nearest_obstacle", "side_path"]


def nearest_obstacle(
    points: np.ndarray, centres: np.ndarray, keep_out: np.ndarray, reach: float
) -> int | None:
    """The obstacle with the smallest clearance over ``points`` [n, 2] (keep-out radii
    [n, m] per point and obstacle, centres [m, 2]), or None if every clearance is ≥ reach."""
    if centres.shape[0] == 0:
        return None
    clear = np.linalg.norm(points[:, None, :] - centres[None], axis=-1) - keep_out
    worst = clear.min(axis=0)
    j = int(worst.argmin())
    return j if worst[j] < reach else None


def side_path(
    state: np.ndarray,
    targets: np.ndarray,
    centre: np.ndarray,
    radii: np.ndarray,
    side: float,
    step: float,
) -> np.ndarray:
    """States x_1 … x_n [n, 3] heading for ``targets`` [n, 2] past a disc on one side.

    p_k moves from the state's position towards target k, at most k·``step`` away from it
    (``step`` = v_max·Δ: the distance one step can cover). Points inside the disc of radius
    ``radii[k]`` [n] around ``centre`` [2] are pushed, perpendicular to the overall direction
    d of travel (from the state to p_n), onto its circle on the ``side`` (+1: left of d,
    −1: right). Each heading is that of the segment reaching it, unwrapped from the state's θ.
    """
    start = np.asarray(state[:2], dtype=float)
    n = targets.shape[0]
    offset = targets - start
    dist = np.linalg.norm(offset, axis=1)
    scale = np.minimum(1.0, step * np.arange(1, n + 1) / np.maximum(dist, 1e-9))
    path = start + offset * scale[:, None]
    d = path[-1] - start
    norm = float(np.linalg.norm(d))
    d = d / norm if norm > 1e-9 else np.array([math.cos(state[2]), math.sin(state[2])])
    normal = np.array([-d[1], d[0]])
    rel = path - centre
    inside = np.linalg.norm(rel, axis=1) < radii
    along = np.clip(rel @ d, -radii, radii)
    pushed = centre + along[:, None] * d + (side * np.sqrt(radii**2 - along**2))[:, None] * normal
    path = np.where(inside[:, None], pushed, path)
    heading = np.empty(n)
    previous_xy, previous_th = start, float(state[2])
    for i in range(n):
        seg = path[i] - previous_xy
        if np.linalg.norm(seg) > 1e-9:
            previous_th += float(wrap_angle(np.array(math.atan2(seg[1], seg[0]) - previous_th)))
        heading[i] = previous_th
        previous_xy = path[i]
    return np.column_stack([path, heading])
