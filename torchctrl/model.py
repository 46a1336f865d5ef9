"""The model, written once: dynamics, error dynamics, angle wrapping, sinc and stage cost.

Every function takes torch tensors, NumPy arrays or CasADi symbols and dispatches on the type of
its first array argument (:func:`torchctrl._ops.ops_for`). torch / NumPy: components on the last
axis, any batch shape (``state`` [B, 3] = (x, y, θ), ``control`` [B, 2] = (v, ω), ``error``
[B, 3] = (p̃x, p̃y, θ̃)), scalars broadcast; CasADi: columns (3×1, 2×1). Metres, radians, seconds.
"""

from __future__ import annotations

import math
from typing import Any

import casadi
import numpy as np
import torch

from torchctrl._ops import Ops, ops_for
from torchctrl.scenario import CostWeights, Scenario

SINC_TAYLOR_BELOW = 1e-4
"""|x| below which sinc uses its Taylor series 1 − x²/6 + x⁴/120 (exact to float64 there)."""


def _sinc(ops: Ops, x: Any) -> Any:
    small = ops.abs(x) < SINC_TAYLOR_BELOW
    # a safe divisor on the small branch: if_else / where evaluate both branches (and gradients)
    safe_x = ops.where(small, 1.0 + 0.0 * x, x)
    x2 = x * x
    return ops.where(small, 1.0 - x2 / 6.0 + x2 * x2 / 120.0, ops.sin(safe_x) / safe_x)


def sinc(x: Any) -> Any:
    """The unnormalised sinc sin(x)/x, sinc(0) = 1, Taylor branch near 0 (not ``numpy.sinc``)."""
    return _sinc(ops_for(x), x)


def _wrap(ops: Ops, a: Any) -> Any:
    return a - 2.0 * math.pi * ops.floor((a + math.pi) / (2.0 * math.pi))


def wrap_angle(a: Any) -> Any:
    """Wrap angles to [−π, π): a − 2π·⌊(a + π) / 2π⌋."""
    return _wrap(ops_for(a), a)


def dynamics(state: Any, control: Any, dt: float, plant: str, noise: Any | None = None) -> Any:
    """One plant step x⁺ = f(x, u) + w for state (x, y, θ) [..., 3], control (v, ω) [..., 2].

    ``"exact"`` (report eq. 1): p⁺ = p + Δ·v·sinc(ωΔ/2)·[cos, sin](θ + ωΔ/2), θ⁺ = θ + Δω;
    ``"euler"`` (the course simulator): p⁺ = p + Δ·v·[cos θ, sin θ], θ⁺ = θ + Δω. θ is not
    wrapped; ``noise`` w has the state's shape. Returns the next state, same shape and back-end.
    """
    ops = ops_for(state)
    x, y, th = ops.unstack(state, 3)
    v, w = ops.unstack(control, 2)
    if plant == "exact":
        half = 0.5 * w * dt
        gain = dt * v * _sinc(ops, half)
        heading = th + half
    elif plant == "euler":
        gain = dt * v
        heading = th
    else:
        raise ValueError(f"plant: must be 'exact' or 'euler', got {plant!r}")
    nxt = [x + gain * ops.cos(heading), y + gain * ops.sin(heading), th + dt * w]
    if noise is not None:
        nxt = [part + w_part for part, w_part in zip(nxt, ops.unstack(noise, 3), strict=True)]
    return ops.stack(nxt)


def other_plant(plant: str) -> str:
    """The other plant model, exact ↔ euler (the robustness twin of a scenario)."""
    if plant not in ("exact", "euler"):
        raise ValueError(f"plant: must be 'exact' or 'euler', got {plant!r}")
    return "euler" if plant == "exact" else "exact"


def reference_state(scenario: Scenario, k: Any) -> Any:
    """The reference (rx, ry, α) at step ``k`` (k mod period): [*k.shape, 3] (CasADi: 3×1).

    ``k``: a scalar, NumPy array or torch tensor of any dtype (torch results are float64).
    """
    if isinstance(k, torch.Tensor):
        k = k.to(torch.float64)
    elif not isinstance(k, (casadi.SX, casadi.MX, casadi.DM)):
        k = np.asarray(k, dtype=float)
    return ops_for(k).stack(list(scenario.reference.evaluate(k, scenario.dt)))


def error_state(state: Any, reference: Any) -> Any:
    """e = (x − rx, y − ry, wrap(θ − α)) for matching ``[..., 3]`` state and reference."""
    ops = ops_for(state)
    x, y, th = ops.unstack(state, 3)
    rx, ry, ra = ops.unstack(reference, 3)
    return ops.stack([x - rx, y - ry, _wrap(ops, th - ra)])


def error_dynamics(
    error: Any,
    control: Any,
    reference: Any,
    next_reference: Any,
    dt: float,
    plant: str,
    noise: Any | None = None,
) -> Any:
    """e⁺ = g(e, u, w) of the report's eq. (3)–(4) = error_state(f(e + r_k, u) + w, r_{k+1}).

    Exact plant: p̃⁺ = p̃ + Δ·v·sinc(ωΔ/2)·[cos, sin](θ̃ + α_k + ωΔ/2) + (r_k − r_{k+1}) + w_p,
    θ̃⁺ = θ̃ + Δω + (α_k − α_{k+1}) + w_θ, wrapped. error [..., 3], control [..., 2],
    reference r_k and next_reference r_{k+1} (rx, ry, α) [..., 3].
    """
    ops = ops_for(error)
    ex, ey, eth = ops.unstack(error, 3)
    rx, ry, ra = ops.unstack(reference, 3)
    state = ops.stack([ex + rx, ey + ry, eth + ra])
    return error_state(dynamics(state, control, dt, plant, noise), next_reference)


def stage_cost(error: Any, control: Any, weights: CostWeights) -> Any:
    """L(e, u) = p̃ᵀQp̃ + q(1 − cos θ̃)² + uᵀRu (diagonal Q, R). Shape: the batch shape."""
    ops = ops_for(error)
    ex, ey, eth = ops.unstack(error, 3)
    v, w = ops.unstack(control, 2)
    heading = 1.0 - ops.cos(eth)
    tracking = weights.Q[0] * ex * ex + weights.Q[1] * ey * ey + weights.q * heading * heading
    return tracking + weights.R[0] * v * v + weights.R[1] * w * w


def obstacle_clearance(position_x: Any, position_y: Any, scenario: Scenario) -> list[Any]:
    """Per obstacle: centre distance − obstacle radius − robot radius (< 0 is a collision)."""
    ops = ops_for(position_x)
    out = []
    for obs in scenario.obstacles:
        dx, dy = position_x - obs.x, position_y - obs.y
        out.append(ops.sqrt(dx * dx + dy * dy) - obs.radius - scenario.robot_radius)
    return out
