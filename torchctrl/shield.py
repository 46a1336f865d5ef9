"""A safety filter (shield) around any policy ``u[B, 2] = policy(state[B, 3], k[B])``.

The robot cannot stop (v ≥ v_min > 0) but can always turn at full rate: the backup
(v_min, ±ω_max) keeps every sampled state on a circle of radius R centred at
c_d = p + d·R·(−sin(θ − dφ), cos(θ − dφ)), d = ±1. R and φ come from the plant model
(:func:`torchctrl.model.dynamics`: the circumcircle of two backup steps): exact plant
R = v_min/ω_max, φ = 0; Euler R = v_minΔ/(2 sin(ω_maxΔ/2)), φ = ω_maxΔ/2. A state is
*recoverable with margin m* if for some d

    h_d(x) = min_j ( |‖c_d − o_j‖ − R| − ρ_j ) ≥ m        (ρ_j = obstacle + robot radius).

The filter predicts the nominal next state x̂⁺ = f(x, u) of each candidate (the model's own
dynamics, traced for TorchScript) and returns u unchanged if h(x̂⁺) = max_d h_d ≥ m; else the
candidate nearest to u (half-range units) with h(x̂⁺) ≥ m; if none, the one of largest h(x̂⁺).
Candidates [20]: u, (v_min, ω_u), ((v_u + v_min)/2, ω_u), (v_u, ±ω_max) and a 3 × 5 grid
over the bounds (holding both backups, so from a recoverable state some candidate is: the
nominal loop never enters a keep-out disc). The margin is one step of position noise at risk
ε: m = z_{1−ε}·max(σ_x, σ_y) (z the standard normal quantile). ``both_plants`` checks with
the scenario's plant and its exact ↔ Euler twin (one d for both). Batched, row-independent,
TorchScript- and ``torch.export``-able; a call whose rows all lie farther than ``reach`` =
m + v_maxΔ + 2R from every keep-out skips the candidates (the same answer), except with
``fast_path = False`` (the ``.pt2``: one graph). No ``from __future__ import annotations``:
compiled with TorchScript.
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

__all__ = ["ShieldConfig", "ShieldedPolicy", "backup_circle", "shield_margin", "shield_meta"]
__all__ += ["shielded"]


@dataclass(frozen=True)
class ShieldConfig:
    """The safety filter of the exported policy (see :mod:`torchctrl.shield`)."""

    enabled: bool = False
    """Wrap the exported policy (and the fine-tuning rollouts) in the shield."""
    collision_risk: float = 1e-3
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


def backup_circle(scenario: Scenario, plant: str, turn: int = 1) -> tuple[float, float]:
    """(R, φ) of the backup (v_min, ω_max) (``turn`` = 1) or (v_min, ω_min) (−1) under
    ``plant``, from the model's own steps: the circumcircle of x₀ = 0, x₁, x₂ has its centre
    at (R sin φ, d·R cos φ)."""
    u = np.array([scenario.v_bounds[0], scenario.w_bounds[1 if turn > 0 else 0]])
    x1 = dynamics(np.zeros(3), u, scenario.dt, plant)
    x2 = dynamics(x1, u, scenario.dt, plant)
    (ax, ay), (bx, by) = x1[:2], x2[:2]
    det = 2.0 * (ax * by - ay * bx)
    cx = ((ax * ax + ay * ay) * by - (bx * bx + by * by) * ay) / det
    cy = ((bx * bx + by * by) * ax - (ax * ax + ay * ay) * bx) / det
    return math.hypot(cx, cy), math.atan2(cx, abs(cy))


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

    Buffers: ``keep``/``fixed`` [C, 2] (candidate c = u·keep_c + fixed_c), ``scale`` [2]
    (1/half-range²), ``obstacle_xy`` [M, 2], ``keep_out`` [M] (ρ), per plant p and direction d
    ``offset`` [P, 2, 2] (cos(θ⁺ + offset) = (−sin, cos)(θ⁺ − dφ)), ``arm`` [P, 2, 1] (d·R),
    ``radius`` [P, 2, 1] (R); ``u_low``/``u_high`` [2]; ``margin`` m, ``reach`` (metres).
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
        if trace:  # a TorchScript graph of the model's own dynamics (broadcasting batch shapes)
            example = (torch.zeros(2, 1, 3).double(), torch.full((2, 4, 2), 0.5).double())
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", torch.jit.TracerWarning)
                steps = [torch.jit.trace(s, example, check_trace=False) for s in steps]
        self.steps = nn.ModuleList(steps)
        circles = [[(d, *backup_circle(scenario, p, d)) for d in (1, -1)] for p in plants]
        offset = [[[0.5 * math.pi - d * f, -d * f] for d, _, f in c] for c in circles]
        self.register_buffer("offset", torch.tensor(offset, dtype=torch.float32))
        self.register_buffer("arm", torch.tensor([[[d * r] for d, r, _ in c] for c in circles]))
        self.register_buffer("radius", torch.tensor([[[r] for _, r, _ in c] for c in circles]))
        keep, fixed = _candidates(scenario)
        self.register_buffer("keep", keep)
        self.register_buffer("fixed", fixed)
        low, high = torch.tensor(scenario.control_low), torch.tensor(scenario.control_high)
        self.register_buffer("u_low", low)
        self.register_buffer("u_high", high)
        self.register_buffer("scale", 4.0 / (high - low).square())
        # no obstacle: one at −∞ clearance keeps every shape non-empty
        obs = [[o.x, o.y, o.radius + scenario.robot_radius] for o in scenario.obstacles]
        obs = torch.tensor(obs or [[0.0, 0.0, -1e9]], dtype=torch.float32)
        self.register_buffer("obstacle_xy", obs[:, :2].contiguous())
        self.register_buffer("keep_out", obs[:, 2].contiguous())
        # clearance beyond which no candidate can matter: ‖x̂⁺ − x‖ ≤ v_max·Δ, circle ⊂ 2R
        largest = max(r for c in circles for _, r, _ in c)
        self.reach = self.margin + scenario.v_bounds[1] * scenario.dt + 2 * largest + 1e-3
        self.fast_path = True

    def recoverability(self, state: torch.Tensor, cand: torch.Tensor) -> torch.Tensor:
        """h(f(x, u_c)) [B, C] for x [B, 3], candidates u_c [B, C, 2]: the backup-circle
        clearance of the predicted next state, min over plants, max over directions."""
        # float64: the traced model's constants are float64 (no cast of each one per call)
        x, u = state.unsqueeze(1).double(), cand.double()
        nxt = torch.stack([step(x, u) for step in self.steps], dim=2).float()  # [B, C, P, 3]
        angle = nxt[:, :, :, 2:3].unsqueeze(4) + self.offset  # [B, C, P, 2, 2]
        centre = torch.addcmul(nxt[:, :, :, :2].unsqueeze(3), torch.cos(angle), self.arm)
        dist = torch.cdist(
            centre.reshape(-1, 2), self.obstacle_xy, compute_mode="donot_use_mm_for_euclid_dist"
        ).view(centre.shape[:4] + self.keep_out.shape)  # [B, C, P, 2, M]
        gap = (dist - self.radius).abs() - self.keep_out
        return gap.amin(dim=4).amin(dim=2).amax(dim=2)

    def filter(self, state: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(the filtered controls [B, 2], overridden [B] bool) for states [B, 3], u [B, 2]."""
        u = torch.maximum(torch.minimum(torch.nan_to_num(u), self.u_high), self.u_low)
        cand = torch.addcmul(self.fixed, u.unsqueeze(1), self.keep)  # [B, C, 2]; cand 0 = u
        h = self.recoverability(state, cand)
        dist = ((cand - u.unsqueeze(1)).square() * self.scale).sum(dim=2)  # ≤ 8
        # recoverable: the nearest (≤ 8); else the most recoverable (key ≥ 90)
        key = torch.where(h >= self.margin, dist, 100.0 - torch.clamp(h, -10.0, 10.0))
        best = torch.argmin(key, dim=1)
        index = best.view(-1, 1, 1).expand(best.size(0), 1, 2)
        out = torch.gather(cand, 1, index).squeeze(1)
        return out, best != 0

    def forward(self, state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        u = self.policy(state, k)
        if self.fast_path:  # every row farther than ``reach`` from every keep-out: u as it is
            gap = torch.cdist(state[:, :2], self.obstacle_xy) - self.keep_out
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
