"""A safety filter (shield) around any policy ``u[B, 2] = policy(state[B, 3], k[B])``.

The robot cannot stop (v ≥ v_min > 0), but it can always turn at full rate: the backup
u_b± = (v_min, ±ω_max) keeps every sampled state on one circle of radius R centred at
c± = p ± R·(−sin(θ ∓ φ), cos(θ ∓ φ)). R and φ come from the plant model itself
(:func:`torchctrl.model.dynamics`, two backup steps from the origin and their circumcircle):
exact plant R = v_min/ω_max, φ = 0; Euler plant R = v_minΔ / (2 sin(ω_maxΔ/2)), φ = ω_maxΔ/2.
A state is *recoverable with margin m* when for one turn direction d

    h_d(x) = min_j ( |‖c_d − o_j‖ − R| − ρ_j ) ≥ m         (ρ_j = obstacle + robot radius),

i.e. the whole backup circle clears every keep-out disc by m. The filter predicts the next
nominal state x̂⁺ = f(x, u) of each candidate (the plant model, traced for TorchScript) and
returns the network's u unchanged when h(x̂⁺) = max_d h_d(x̂⁺) ≥ m; otherwise the candidate
closest to u (in half-range units) whose x̂⁺ is recoverable; if none is, the one of largest
h(x̂⁺). Candidates [C = 20]: u; (v_min, ω_u); ((v_u + v_min)/2, ω_u); (v_u, ±ω_max); a
3 × 5 (v, ω) grid over the bounds (it holds both backups, so from a recoverable state one
candidate always is: nominally the keep-out disc is never entered).

The margin is one step of position noise at risk ε: m = z_{1−ε}·σ_xy, σ_xy = max(σ_x, σ_y),
z_{1−ε} the standard normal quantile (a state at the margin is pushed into the keep-out by
the next step's noise with probability ε). With ``both_plants`` the check is made with the
scenario's plant model and its twin (exact ↔ Euler), one direction d for both, so one file
is safe on either plant. Everything is batched, row-independent, TorchScript- and
``torch.export``-able. A single call whose states are all farther than ``reach`` = m + v_maxΔ +
2R from every keep-out disc skips the candidates (no candidate can be unrecoverable there, so
the answer is the same); ``fast_path = False`` (the ``.pt2`` export) always takes the full path.
No ``from __future__ import annotations`` here: the module is compiled with TorchScript.
"""

import dataclasses
import math
import warnings
from dataclasses import dataclass
from statistics import NormalDist
from typing import Any

import numpy as np
import torch
from torch import nn

from torchctrl.model import dynamics, other_plant
from torchctrl.scenario import ConfigError, Scenario

__all__ = [
    "ShieldConfig",
    "ShieldedPolicy",
    "backup_circle",
    "shield_margin",
    "shield_meta",
    "shielded",
]


@dataclass(frozen=True)
class ShieldConfig:
    """The safety filter of the exported policy (see :mod:`torchctrl.shield`)."""

    enabled: bool = True
    """Wrap the exported policy (and the fine-tuning rollouts) in the shield."""
    collision_risk: float = 1e-2
    """ε: the margin is m = z_{1−ε}·max(σ_x, σ_y), one step of noise crosses it w.p. ε."""
    both_plants: bool = True
    """Require recoverability under the scenario's plant model and its exact ↔ Euler twin."""

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool) or not isinstance(self.both_plants, bool):
            raise ConfigError("shield: enabled and both_plants must be true or false")
        risk = self.collision_risk
        if not (isinstance(risk, (int, float)) and 0 < risk < 0.5):
            raise ConfigError(f"shield.collision_risk: must be in (0, 0.5), got {risk!r}")


def shield_margin(scenario: Scenario, collision_risk: float) -> float:
    """m = z_{1−ε}·max(σ_x, σ_y) in metres."""
    return NormalDist().inv_cdf(1.0 - collision_risk) * max(scenario.noise_std[:2])


def backup_circle(scenario: Scenario, plant: str) -> tuple[float, float]:
    """(R, φ) of the left backup (v_min, ω_max) under ``plant``, from the model's own steps:
    the circumcircle of x₀ = 0, x₁, x₂ has its centre at R·(sin φ, cos φ)."""
    u = np.array([scenario.v_bounds[0], scenario.w_bounds[1]])
    x1 = dynamics(np.zeros(3), u, scenario.dt, plant)
    x2 = dynamics(x1, u, scenario.dt, plant)
    (ax, ay), (bx, by) = x1[:2], x2[:2]
    det = 2.0 * (ax * by - ay * bx)
    cx = ((ax * ax + ay * ay) * by - (bx * bx + by * by) * ay) / det
    cy = ((bx * bx + by * by) * ax - (ax * ax + ay * ay) * bx) / det
    return math.hypot(cx, cy), math.atan2(cx, cy)


class _PlantStep(nn.Module):
    """x̂⁺[N, 3] = f(x[N, 3], u[N, 2]) of :func:`torchctrl.model.dynamics`, one plant."""

    def __init__(self, dt: float, plant: str) -> None:
        super().__init__()
        self.dt, self.plant = dt, plant

    def forward(self, state: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        return dynamics(state, control, self.dt, self.plant)


def _candidates(scenario: Scenario) -> tuple[torch.Tensor, torch.Tensor]:
    """(keep [C, 2], fixed [C, 2]): candidate c is u·keep_c + fixed_c (see the module doc)."""
    (v0, v1), (w0, w1) = scenario.v_bounds, scenario.w_bounds
    keep = [[1, 1], [0, 1], [0.5, 1], [1, 0], [1, 0]]
    fixed = [[0, 0], [v0, 0], [0.5 * v0, 0], [0, w1], [0, w0]]
    for v in np.linspace(v0, v1, 3):
        for w in np.linspace(w0, w1, 5):
            keep.append([0, 0])
            fixed.append([float(v), float(w)])
    return torch.tensor(keep, dtype=torch.float32), torch.tensor(fixed, dtype=torch.float32)


class ShieldedPolicy(nn.Module):
    """``u[B, 2] = ShieldedPolicy(state[B, 3] float32, k[B] int64)``: ``policy`` + the filter.

    Buffers: ``keep``/``fixed`` [C, 2] (candidates), ``scale`` [2] (1/half-range²),
    ``obstacles`` [M, 3] (x, y, ρ), ``radius``/``phase``/``turn`` [2P] (R, d·φ, d per plant
    and direction d = ±1), ``u_low``/``u_high`` [2]; ``margin`` m and ``reach`` (metres).
    """

    margin: float
    reach: float
    fast_path: bool

    def __init__(
        self, policy: nn.Module, scenario: Scenario, config: ShieldConfig, trace: bool = True
    ) -> None:
        super().__init__()
        self.policy = policy
        self.margin = shield_margin(scenario, config.collision_risk)
        plants = [scenario.plant] + ([other_plant(scenario.plant)] if config.both_plants else [])
        steps = [_PlantStep(scenario.dt, p) for p in plants]
        if trace:  # a TorchScript graph of the model's own dynamics (dynamic batch)
            example = (torch.zeros(2, 3), torch.full((2, 2), 0.5))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", torch.jit.TracerWarning)
                steps = [torch.jit.trace(s, example, check_trace=False) for s in steps]
        self.steps = nn.ModuleList(steps)
        circles = [backup_circle(scenario, p) for p in plants]
        self.register_buffer("radius", torch.tensor([r for r, _ in circles for _ in (1, -1)]))
        self.register_buffer("phase", torch.tensor([p * d for _, p in circles for d in (1, -1)]))
        self.register_buffer("turn", torch.tensor([1.0, -1.0] * len(plants)))
        keep, fixed = _candidates(scenario)
        self.register_buffer("keep", keep)
        self.register_buffer("fixed", fixed)
        low = torch.tensor(scenario.control_low, dtype=torch.float32)
        high = torch.tensor(scenario.control_high, dtype=torch.float32)
        self.register_buffer("u_low", low)
        self.register_buffer("u_high", high)
        self.register_buffer("scale", 4.0 / (high - low).square())
        obs = [[o.x, o.y, o.radius + scenario.robot_radius] for o in scenario.obstacles]
        self.register_buffer("obstacles", torch.tensor(obs, dtype=torch.float32).reshape(-1, 3))
        # clearance beyond which no candidate can matter: ‖x̂⁺ − x‖ ≤ v_max·Δ, circle ⊂ 2R
        self.reach = self.margin + scenario.v_bounds[1] * scenario.dt + 2 * max(self.radius) + 1e-3
        self.fast_path = True

    def recoverability(self, state: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        """h(f(x, u)) [N] for x [N, 3], u [N, 2]: the backup-circle clearance of the predicted
        next state, min over the plants per direction, max over the directions (1e9: no
        obstacles)."""
        n = state.size(0)
        nxt = torch.stack([step(state, control) for step in self.steps], dim=1)  # [N, P, 3]
        nxt = nxt.unsqueeze(2).expand(n, nxt.size(1), 2, 3).reshape(n, -1, 3)  # [N, 2P, 3]
        angle = nxt[:, :, 2] - self.phase
        arm = self.turn * self.radius
        cx = nxt[:, :, 0] - arm * torch.sin(angle)
        cy = nxt[:, :, 1] + arm * torch.cos(angle)
        dx = cx.unsqueeze(2) - self.obstacles[:, 0]
        dy = cy.unsqueeze(2) - self.obstacles[:, 1]
        gap = torch.abs(torch.sqrt(dx * dx + dy * dy) - self.radius.unsqueeze(1))
        gap = gap - self.obstacles[:, 2]  # [N, 2P, M]
        gap = torch.cat([gap, gap.new_full([n, gap.size(1), 1], 1e9)], dim=2).amin(dim=2)
        return gap.view(n, -1, 2).amin(dim=1).amax(dim=1)

    def filter(self, state: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(the filtered controls [B, 2], overridden [B] bool) for states [B, 3], u [B, 2]."""
        batch, count = state.size(0), self.keep.size(0)
        u = torch.maximum(torch.minimum(torch.nan_to_num(u), self.u_high), self.u_low)
        cand = torch.addcmul(self.fixed, u.unsqueeze(1), self.keep)  # [B, C, 2]; cand 0 = u
        rows = state.unsqueeze(1).expand(batch, count, 3).reshape(-1, 3)
        h = self.recoverability(rows, cand.reshape(-1, 2)).view(batch, count)
        ok = h >= self.margin
        dist = ((cand - u.unsqueeze(1)).square() * self.scale).sum(dim=2)  # ≤ 8
        nearest = torch.argmin(torch.where(ok, dist, torch.full_like(dist, 100.0)), dim=1)
        best = torch.where(ok.any(dim=1), nearest, torch.argmax(h, dim=1))
        out = torch.gather(cand, 1, best.view(batch, 1, 1).expand(batch, 1, 2)).squeeze(1)
        return out, best != 0

    def forward(self, state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        u = self.policy(state, k)
        if self.fast_path:  # every row farther than ``reach`` from every keep-out: u as it is
            if self.obstacles.size(0) == 0:
                return torch.maximum(torch.minimum(torch.nan_to_num(u), self.u_high), self.u_low)
            gap = torch.cdist(state[:, :2], self.obstacles[:, :2]) - self.obstacles[:, 2]
            if bool((gap > self.reach).all()):
                return torch.maximum(torch.minimum(torch.nan_to_num(u), self.u_high), self.u_low)
        return self.filter(state, u)[0]


def shielded(
    policy: nn.Module, scenario: Scenario, config: ShieldConfig | None, trace: bool = True
) -> nn.Module:
    """``policy`` in a :class:`ShieldedPolicy` (eval mode), or as it is when ``config`` is None
    or disabled. ``trace=False`` keeps the plant step in Python (training, ``torch.export``);
    ``True`` traces it for TorchScript."""
    if config is None or not config.enabled:
        return policy
    return ShieldedPolicy(policy, scenario, config, trace).eval()


def shield_meta(scenario: Scenario, config: ShieldConfig | None) -> dict[str, Any]:
    """The ``shield`` entry of meta.json: whether the file is shielded, with which ε and m."""
    if config is None or not config.enabled:
        return {"enabled": False}
    margin = shield_margin(scenario, config.collision_risk)
    return {**dataclasses.asdict(config), "margin_m": margin, "candidates": 20}
