"""The discretisation: error-state axes, the time index and the finite action set.

The state of the tabular MDP is (k, e) with k = t mod N the reference phase (N =
``scenario.period_steps``) and e = (p̃x, p̃y, θ̃) one node of the tensor grid
``x_nodes × y_nodes × theta_nodes``. A flat state index within one time layer is

    s = (ix · Ny + iy) · Nθ + iθ,      s ∈ [0, S),  S = Nx · Ny · Nθ,

and index ``S`` is the absorbing "lost" state (the robot left the grid, see
:mod:`torchctrl.gpi.transitions`). The heading axis is periodic: its nodes lie in [−π, π)
and −π and +π are the same node (never duplicated). The position axes are bounded: leaving
[x_0, x_{Nx−1}] means leaving the grid.

Axes may be non-uniform: either give the nodes explicitly (``x_nodes=...``) or set
``grading > 0``, which maps uniform u ∈ [−1, 1] to x = c + h·sinh(g·u)/sinh(g) (denser near
the centre c of the range; g → 0 is uniform).

Actions are the product ``v_values × w_values``; action index a = iv · Nω + iω.

**Derived position range** (``xy_range = "auto"``, :func:`auto_xy_range`): both position axes
span [−R, R] with R the largest tracking error the closed loop can be forced into, plus noise
and one guard cell,

    R₀ = max(‖p₀ − r₀‖, ρ′) + D_turn + D_speed + 3σ_p,     R = max(R₀·(N − 1)/(N − 3), Δ·v_max),

* ‖p₀ − r₀‖: the error of the initial state;
* ρ′ = max ρ_m + r_robot over the obstacles whose keep-out disc the reference enters (0 if
  none): the robot is held on that disc's rim while the reference crosses it;
* D_turn: the lateral drift of a robot that turns at most |ω|_max while the reference turns
  faster, max over the period of Σ Δ·max(v_min, |ṙ_k|)·sin(min(φ_k, π/2)) along a run with
  heading lag φ_{k+1} = (φ_k + (|α̇_k| − |ω|_max)·Δ)₊ (the sum restarts when φ = 0);
* D_speed: the along-track lag where the reference outruns v_max, max over the period of the
  running sum Σ Δ·(|ṙ_k| − v_max) restarted at 0;
* σ_p = max(σx, σy); N the points per position axis: the factor adds one cell beyond R₀ on
  each side, so the closed loop's states keep one cell off the lost boundary; the floor
  Δ·v_max is one step of travel at full speed.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
import torch

from torchctrl.scenario import ConfigError, Scenario, require_int

__all__ = ["GridConfig", "Grid", "auto_xy_range", "graded_nodes"]


def _req(ok: bool, name: str, msg: str) -> None:
    if not ok:
        raise ConfigError(f"grid.{name}: {msg}")


def graded_nodes(lo: float, hi: float, n: int, grading: float) -> np.ndarray:
    """n nodes on [lo, hi], uniform for ``grading == 0``, denser near the middle for > 0.

    x(u) = c + h·sinh(g·u)/sinh(g) with c = (lo + hi)/2, h = (hi − lo)/2, u = linspace(−1, 1, n).
    """
    u = np.linspace(-1.0, 1.0, n)
    c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
    if grading == 0.0:
        nodes = c + h * u
    else:
        nodes = c + h * np.sinh(grading * u) / math.sinh(grading)
    nodes[0], nodes[-1] = lo, hi
    return nodes


def _restarted_max(increments: np.ndarray) -> float:
    """max over the (twice repeated, periodic) sequence of the running sum s ← (s + d)₊."""
    best = total = 0.0
    for d in np.concatenate([increments, increments]):
        total = max(0.0, total + float(d))
        best = max(best, total)
    return best


def auto_xy_range(scenario: Scenario, points: int) -> float:
    """The derived half-width R of the position axes (the formula is in the module doc).

    The reference is sampled 16 times per step for the keep-out test; speeds and turn rates
    are finite differences of the per-step reference (any periodic reference).
    """
    n, dt = scenario.period_steps, scenario.dt
    fine = np.arange(16 * n, dtype=float) / 16.0
    rx, ry, _ = scenario.reference.evaluate(fine, dt)
    keep_out = 0.0
    for obs in scenario.obstacles:
        reach = obs.radius + scenario.robot_radius
        if float(np.hypot(rx - obs.x, ry - obs.y).min()) < reach:
            keep_out = max(keep_out, reach)
    ref = scenario.reference_table()
    nxt = np.roll(ref, -1, axis=0)
    speed = np.hypot(nxt[:, 0] - ref[:, 0], nxt[:, 1] - ref[:, 1]) / dt
    turn = np.abs(np.angle(np.exp(1j * (nxt[:, 2] - ref[:, 2])))) / dt
    v_min, v_max = scenario.v_bounds
    w_max = max(abs(w) for w in scenario.w_bounds)
    lag = phi = best_drift = 0.0
    for k in list(range(n)) * 2:
        phi = max(0.0, phi + (float(turn[k]) - w_max) * dt)
        lag = lag + dt * max(v_min, float(speed[k])) * math.sin(min(phi, math.pi / 2))
        lag = lag if phi > 0 else 0.0
        best_drift = max(best_drift, lag)
    d_speed = _restarted_max(dt * (speed - v_max))
    x0, y0, _ = scenario.initial_state
    e0 = math.hypot(x0 - ref[0, 0], y0 - ref[0, 1])
    sigma = max(scenario.noise_std[0], scenario.noise_std[1])
    r0 = max(e0, keep_out) + best_drift + d_speed + 3.0 * sigma
    guard = (points - 1) / (points - 3) if points > 3 else 2.0
    return max(r0 * guard, dt * v_max)


def _check_nodes(name: str, nodes: tuple[float, ...], minimum: int) -> None:
    arr = np.asarray(nodes, dtype=float)
    _req(arr.ndim == 1 and arr.size >= minimum, name, f"needs ≥ {minimum} nodes, got {arr.size}")
    _req(bool(np.all(np.isfinite(arr))), name, "nodes must be finite")
    _req(bool(np.all(np.diff(arr) > 0)), name, "nodes must be strictly increasing")


@dataclass(frozen=True)
class GridConfig:
    """The state grid and the action set (defaults: the report's grid of ``PROBLEM.md``)."""

    x_points: int = 29
    """Number of nodes on the p̃x axis (ignored when ``x_nodes`` is given)."""
    y_points: int = 29
    """Number of nodes on the p̃y axis (ignored when ``y_nodes`` is given)."""
    theta_bins: int = 20
    """Number of heading nodes on [−π, π), periodic, −π = +π not duplicated."""
    x_range: tuple[float, float] = (-3.0, 3.0)
    """[min, max] of p̃x in metres."""
    y_range: tuple[float, float] = (-3.0, 3.0)
    """[min, max] of p̃y in metres."""
    xy_range: float | Literal["auto"] | None = None
    """Both position axes over [−R, R] (overrides ``x_range`` and ``y_range``): R in metres,
    or ``"auto"`` = derived from the scenario (:func:`auto_xy_range`: the largest forced
    tracking error + 3σ + one cell); None: ``x_range`` and ``y_range``."""
    grading: float = 0.0
    """Non-uniform position axes: 0 = uniform, > 0 = denser near the middle (sinh map)."""
    x_nodes: tuple[float, ...] | None = None
    """Explicit, strictly increasing p̃x nodes (overrides ``x_points``, ``x_range``, grading)."""
    y_nodes: tuple[float, ...] | None = None
    """Explicit, strictly increasing p̃y nodes."""
    theta_nodes: tuple[float, ...] | None = None
    """Explicit, strictly increasing heading nodes inside [−π, π) (overrides ``theta_bins``)."""
    v_actions: int = 5
    """Number of linear-velocity values, linspace over the scenario's v bounds."""
    w_actions: int = 5
    """Number of angular-velocity values, linspace over the scenario's ω bounds."""
    v_values: tuple[float, ...] | None = None
    """Explicit linear-velocity values (override ``v_actions``); must lie in the bounds."""
    w_values: tuple[float, ...] | None = None
    """Explicit angular-velocity values (override ``w_actions``); must lie in the bounds."""

    def __post_init__(self) -> None:
        for name in ("x_points", "y_points", "theta_bins"):
            require_int(getattr(self, name), f"grid.{name}", 3)
        for name in ("x_range", "y_range"):
            lo_hi = tuple(float(v) for v in getattr(self, name))
            _req(len(lo_hi) == 2 and lo_hi[0] < lo_hi[1], name, f"needs lo < hi, got {lo_hi!r}")
            _req(lo_hi[0] < 0.0 < lo_hi[1], name, f"must contain 0 (zero error), got {lo_hi!r}")
            object.__setattr__(self, name, lo_hi)
        if self.xy_range is not None and self.xy_range != "auto":
            r = self.xy_range
            ok = isinstance(r, (int, float)) and not isinstance(r, bool) and math.isfinite(r)
            _req(ok and r > 0, "xy_range", f"must be > 0 m, 'auto' or None, got {r!r}")
            object.__setattr__(self, "xy_range", float(r))
        _req(
            math.isfinite(self.grading) and self.grading >= 0,
            "grading",
            f"must be ≥ 0, got {self.grading!r}",
        )
        for name, minimum in (("x_nodes", 3), ("y_nodes", 3), ("theta_nodes", 3)):
            nodes = getattr(self, name)
            if nodes is not None:
                nodes = tuple(float(v) for v in nodes)
                _check_nodes(name, nodes, minimum)
                object.__setattr__(self, name, nodes)
        if self.theta_nodes is not None:
            _req(
                self.theta_nodes[0] >= -math.pi and self.theta_nodes[-1] < math.pi,
                "theta_nodes",
                "must lie in [−π, π) (the periodic axis has no duplicated ±π node)",
            )
        for name in ("v_actions", "w_actions"):
            require_int(getattr(self, name), f"grid.{name}", 1)
        for name in ("v_values", "w_values"):
            values = getattr(self, name)
            if values is not None:
                values = tuple(float(v) for v in values)
                _req(len(values) >= 1 and all(map(math.isfinite, values)), name, "must be finite")
                object.__setattr__(self, name, values)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples as lists)."""
        return json.loads(json.dumps(asdict(self)))


class Grid:
    """The concrete grid for one scenario: node tensors (float64, CPU) and actions.

    Attributes:
        x_nodes [Nx], y_nodes [Ny], theta_nodes [Nθ]: float64 nodes.
        actions [A, 2]: float64 (v, ω), a = iv · Nω + iω.
        period: N, the number of time layers.
    """

    def __init__(self, config: GridConfig, scenario: Scenario) -> None:
        self.config = config
        c = config
        x_range, y_range = c.x_range, c.y_range
        if c.xy_range == "auto":
            r = auto_xy_range(scenario, min(c.x_points, c.y_points))
            x_range = y_range = (-r, r)
        elif c.xy_range is not None:
            x_range = y_range = (-float(c.xy_range), float(c.xy_range))
        x = (
            np.asarray(c.x_nodes)
            if c.x_nodes is not None
            else graded_nodes(*x_range, c.x_points, c.grading)
        )
        y = (
            np.asarray(c.y_nodes)
            if c.y_nodes is not None
            else graded_nodes(*y_range, c.y_points, c.grading)
        )
        th = (
            np.asarray(c.theta_nodes)
            if c.theta_nodes is not None
            else -math.pi + 2.0 * math.pi * np.arange(c.theta_bins) / c.theta_bins
        )
        v_lo, v_hi = scenario.v_bounds
        w_lo, w_hi = scenario.w_bounds
        v = (
            np.asarray(c.v_values)
            if c.v_values is not None
            else np.linspace(v_lo, v_hi, c.v_actions)
        )
        w = (
            np.asarray(c.w_values)
            if c.w_values is not None
            else np.linspace(w_lo, w_hi, c.w_actions)
        )
        eps = 1e-12
        _req(
            bool(np.all((v >= v_lo - eps) & (v <= v_hi + eps))),
            "v_values",
            f"must lie in the scenario's v bounds {scenario.v_bounds}, got {v.tolist()}",
        )
        _req(
            bool(np.all((w >= w_lo - eps) & (w <= w_hi + eps))),
            "w_values",
            f"must lie in the scenario's ω bounds {scenario.w_bounds}, got {w.tolist()}",
        )
        self.x_nodes = torch.tensor(x, dtype=torch.float64)
        self.y_nodes = torch.tensor(y, dtype=torch.float64)
        self.theta_nodes = torch.tensor(th, dtype=torch.float64)
        vv, ww = np.meshgrid(v, w, indexing="ij")
        self.actions = torch.tensor(np.stack([vv.ravel(), ww.ravel()], axis=1), dtype=torch.float64)
        self.period = scenario.period_steps

    # ------------------------------------------------------------------ sizes
    @property
    def shape(self) -> tuple[int, int, int]:
        """(Nx, Ny, Nθ)."""
        return (len(self.x_nodes), len(self.y_nodes), len(self.theta_nodes))

    @property
    def n_states(self) -> int:
        """S = Nx · Ny · Nθ, the grid states of one time layer (the lost state is index S)."""
        nx, ny, nt = self.shape
        return nx * ny * nt

    @property
    def n_actions(self) -> int:
        """A."""
        return int(self.actions.shape[0])

    @property
    def lost(self) -> int:
        """Index of the absorbing lost state inside a layer's value vector [S + 1]."""
        return self.n_states

    def states(self) -> torch.Tensor:
        """All grid error states of one layer, [S, 3] float64, in flat index order."""
        gx, gy, gt = torch.meshgrid(self.x_nodes, self.y_nodes, self.theta_nodes, indexing="ij")
        return torch.stack([gx.reshape(-1), gy.reshape(-1), gt.reshape(-1)], dim=1)

    def to_dict(self) -> dict[str, Any]:
        """Everything that defines the grid, as plain lists (for checkpoints and metadata)."""
        return {
            "x_nodes": self.x_nodes.tolist(),
            "y_nodes": self.y_nodes.tolist(),
            "theta_nodes": self.theta_nodes.tolist(),
            "actions": self.actions.tolist(),
            "period": self.period,
        }

    def fingerprint(self) -> str:
        """A short hash of :meth:`to_dict`: equal fingerprints mean the same grid."""
        text = json.dumps(self.to_dict(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def describe(self) -> str:
        nx, ny, nt = self.shape
        return f"{nx}×{ny}×{nt}×{self.period} states, {self.n_actions} actions"
