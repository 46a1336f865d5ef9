"""The discretisation: error-state axes, the time index and the finite action set.

MDP state (k, e): k = t mod N (N = ``scenario.period_steps``), e = (p̃x, p̃y, θ̃) a node of
``x_nodes × y_nodes × theta_nodes`` with flat index s = (ix · Ny + iy) · Nθ + iθ ∈ [0, S),
S = Nx · Ny · Nθ; index S is the absorbing "lost" state (left the bounded position axes). The
heading axis is periodic, nodes in [−π, π). Axes are explicit nodes or, with ``grading`` g > 0,
x = c + h·sinh(g·u)/sinh(g), u ∈ [−1, 1] uniform. Action a = iv · Nω + iω.

**Derived position range** (``xy_range = "auto"``, :func:`auto_xy_range`): both axes span [−R, R],

    R₀ = max(‖p₀ − r₀‖, ρ′) + D_turn + D_speed + 3σ_p,     R = max(R₀·(N − 1)/(N − 3), Δ·v_max),

‖p₀ − r₀‖ the initial error; ρ′ = max ρ_m + r_robot over the obstacles whose keep-out disc the
reference enters (the robot is held on the rim meanwhile), else 0; D_turn the lateral drift
while the reference turns faster than |ω|_max, max of Σ Δ·max(v_min, |ṙ_k|)·sin(min(φ_k, π/2)),
heading lag φ_{k+1} = (φ_k + (|α̇_k| − |ω|_max)·Δ)₊ (restarted when φ = 0); D_speed the max of
the running sum Σ Δ·(|ṙ_k| − v_max) restarted at 0; σ_p = max(σx, σy). The factor adds a guard
cell each side (N points per axis); the floor Δ·v_max is one step at full speed.

**Planned reach** (``planned_range``, :func:`planned_error_reach`). Where obstacles cluster, the
safe way round them runs further from the reference than the rim of one disc, and a robot beyond
the grid sees only V_lost. So each axis is widened to hold the default CEC's closed loop on the
noise-free plant over one episode, E_x = max_k |p̃x,k|, E_y = max_k |p̃y,k|:

    R_x = max(R, (E_x + 3σ_p)·(N − 1)/(N − 3)),     R_y = max(R, (E_y + 3σ_p)·(N − 1)/(N − 3)).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch

from torchctrl.scenario import Scenario, require, require_int


def _req(ok: bool, name: str, msg: str) -> None:
    require(ok, f"grid.{name}", msg)


def graded_nodes(lo: float, hi: float, n: int, grading: float) -> np.ndarray:
    """n nodes on [lo, hi]: x(u) = c + h·sinh(g·u)/sinh(g) (g = 0: c + h·u), c = (lo + hi)/2,
    h = (hi − lo)/2, u = linspace(−1, 1, n)."""
    u = np.linspace(-1.0, 1.0, n)
    c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
    if grading == 0.0:
        nodes = c + h * u
    else:
        nodes = c + h * np.sinh(grading * u) / math.sinh(grading)
    nodes[0], nodes[-1] = lo, hi
    return nodes


def auto_xy_range(scenario: Scenario, points: int) -> float:
    """The derived half-width R of the position axes (module doc). The keep-out test samples the
    reference 16 times per step; speeds and turn rates are its per-step finite differences."""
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
    lag = phi = best_drift = ahead = d_speed = 0.0
    for k in list(range(n)) * 2:  # twice round the period: runs that wrap around
        phi = max(0.0, phi + (float(turn[k]) - w_max) * dt)
        lag = lag + dt * max(v_min, float(speed[k])) * math.sin(min(phi, math.pi / 2))
        lag = lag if phi > 0 else 0.0
        best_drift = max(best_drift, lag)
        ahead = max(0.0, ahead + float(dt * (speed[k] - v_max)))
        d_speed = max(d_speed, ahead)
    x0, y0, _ = scenario.initial_state
    e0 = math.hypot(x0 - ref[0, 0], y0 - ref[0, 1])
    sigma = scenario.position_sigma
    r0 = max(e0, keep_out) + best_drift + d_speed + 3.0 * sigma
    return max(r0 * _guard(points), dt * v_max)


def _guard(points: int) -> float:
    """(N − 1)/(N − 3): widening a half-range by this adds one cell each side (N points)."""
    return (points - 1) / (points - 3) if points > 3 else 2.0


def planned_error_reach(scenario: Scenario) -> tuple[float, float]:
    """(E_x, E_y) = (max_k |p̃x,k|, max_k |p̃y,k|) over the episode x_0 … x_T of the default
    :class:`~torchctrl.cec.CECPolicy` in closed loop on the scenario's plant without noise:
    how far from the reference a certainty-equivalent plan that keeps its back-off goes."""
    from torchctrl.cec.closed_loop import noise_free_cec_rollout
    from torchctrl.model import reference_state

    steps = scenario.episode_steps
    rollout = noise_free_cec_rollout(scenario, steps)
    ref = reference_state(scenario, torch.arange(steps + 1, dtype=torch.float64))
    reach = (rollout.states[0, :, :2] - ref[:, :2]).abs().amax(dim=0)
    return float(reach[0]), float(reach[1])


def auto_xy_ranges(scenario: Scenario, points: int, planned: bool) -> tuple[float, float]:
    """(R_x, R_y): :func:`auto_xy_range` R, with ``planned`` each axis widened to hold the
    noise-free CEC's reach plus 3σ_p and the guard cell (module doc, "Planned reach")."""
    r = auto_xy_range(scenario, points)
    if not planned:
        return r, r
    margin = 3.0 * scenario.position_sigma
    reach_x, reach_y = planned_error_reach(scenario)
    guard = _guard(points)
    return max(r, (reach_x + margin) * guard), max(r, (reach_y + margin) * guard)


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
    tracking error + 3σ + one cell, per axis at least the noise-free CEC's reach when
    ``planned_range``); None: ``x_range`` and ``y_range``."""
    planned_range: bool = True
    """With ``xy_range = "auto"``: widen each position axis to hold the default CEC's noise-free
    closed loop + 3σ_p + one cell (:func:`auto_xy_ranges`; one CEC episode). False: the
    geometric rule alone, the same R on both axes, no CasADi."""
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
        _req(isinstance(self.planned_range, bool), "planned_range", "must be true or false")
        ok = math.isfinite(self.grading) and self.grading >= 0
        _req(ok, "grading", f"must be ≥ 0, got {self.grading!r}")
        for name in ("x_nodes", "y_nodes", "theta_nodes"):
            if getattr(self, name) is not None:
                nodes = tuple(float(v) for v in getattr(self, name))
                arr = np.asarray(nodes, dtype=float)
                _req(arr.ndim == 1 and arr.size >= 3, name, f"needs ≥ 3 nodes, got {arr.size}")
                _req(bool(np.all(np.isfinite(arr))), name, "nodes must be finite")
                _req(bool(np.all(np.diff(arr) > 0)), name, "nodes must be strictly increasing")
                object.__setattr__(self, name, nodes)
        if self.theta_nodes is not None:
            ok = self.theta_nodes[0] >= -math.pi and self.theta_nodes[-1] < math.pi
            msg = "must lie in [−π, π) (the periodic axis has no duplicated ±π node)"
            _req(ok, "theta_nodes", msg)
        for name in ("v_actions", "w_actions"):
            require_int(getattr(self, name), f"grid.{name}", 1)
        for name in ("v_values", "w_values"):
            if getattr(self, name) is not None:
                values = tuple(float(v) for v in getattr(self, name))
                _req(len(values) >= 1 and all(map(math.isfinite, values)), name, "must be finite")
                object.__setattr__(self, name, values)


def _given(nodes: tuple[float, ...] | None, default: np.ndarray) -> np.ndarray:
    return np.asarray(nodes) if nodes is not None else default


class Grid:
    """The concrete grid for one scenario: float64 CPU nodes ``x_nodes`` [Nx], ``y_nodes`` [Ny],
    ``theta_nodes`` [Nθ], ``actions`` [A, 2] (v, ω) with a = iv · Nω + iω, and ``period`` N."""

    def __init__(self, config: GridConfig, scenario: Scenario) -> None:
        c = config
        x_range, y_range = c.x_range, c.y_range
        if c.xy_range == "auto":
            rx, ry = auto_xy_ranges(scenario, min(c.x_points, c.y_points), c.planned_range)
            x_range, y_range = (-rx, rx), (-ry, ry)
        elif c.xy_range is not None:
            x_range = y_range = (-float(c.xy_range), float(c.xy_range))
        x = _given(c.x_nodes, graded_nodes(*x_range, c.x_points, c.grading))
        y = _given(c.y_nodes, graded_nodes(*y_range, c.y_points, c.grading))
        uniform_theta = -math.pi + 2.0 * math.pi * np.arange(c.theta_bins) / c.theta_bins
        th = _given(c.theta_nodes, uniform_theta)
        v = _given(c.v_values, np.linspace(*scenario.v_bounds, c.v_actions))
        w = _given(c.w_values, np.linspace(*scenario.w_bounds, c.w_actions))
        checks = (("v_values", v, scenario.v_bounds, "v"), ("w_values", w, scenario.w_bounds, "ω"))
        for name, values, bounds, symbol in checks:
            inside = bool(np.all((values >= bounds[0] - 1e-12) & (values <= bounds[1] + 1e-12)))
            msg = f"must lie in the scenario's {symbol} bounds {bounds}, got {values.tolist()}"
            _req(inside, name, msg)
        self.x_nodes = torch.tensor(x, dtype=torch.float64)
        self.y_nodes = torch.tensor(y, dtype=torch.float64)
        self.theta_nodes = torch.tensor(th, dtype=torch.float64)
        vv, ww = np.meshgrid(v, w, indexing="ij")
        self.actions = torch.tensor(np.stack([vv.ravel(), ww.ravel()], axis=1), dtype=torch.float64)
        self.period = scenario.period_steps

    @property
    def shape(self) -> tuple[int, int, int]:
        """(Nx, Ny, Nθ)."""
        return (len(self.x_nodes), len(self.y_nodes), len(self.theta_nodes))

    @property
    def n_states(self) -> int:
        """S = Nx · Ny · Nθ, the grid states of one time layer (the lost state is index S)."""
        return math.prod(self.shape)

    @property
    def n_actions(self) -> int:
        """A."""
        return int(self.actions.shape[0])

    def states(self) -> torch.Tensor:
        """All grid error states of one layer, [S, 3] float64, in flat index order."""
        gx, gy, gt = torch.meshgrid(self.x_nodes, self.y_nodes, self.theta_nodes, indexing="ij")
        return torch.stack([gx.reshape(-1), gy.reshape(-1), gt.reshape(-1)], dim=1)

    def to_dict(self) -> dict[str, Any]:
        """Everything that defines the grid, as plain lists (for checkpoints and metadata)."""
        axes = ("x_nodes", "y_nodes", "theta_nodes")
        nodes = {name: getattr(self, name).tolist() for name in axes}
        return {**nodes, "actions": self.actions.tolist(), "period": self.period}

    def fingerprint(self) -> str:
        """A short hash of :meth:`to_dict`: equal fingerprints mean the same grid."""
        text = json.dumps(self.to_dict(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def describe(self) -> str:
        nx, ny, nt = self.shape
        return f"{nx}×{ny}×{nt}×{self.period} states, {self.n_actions} actions"
