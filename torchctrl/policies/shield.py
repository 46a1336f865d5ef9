"""A predictive safety shield around any policy: a TorchScript :class:`ShieldedPolicy`.

At state x_0 (step k) the wrapped policy π proposes u_0 = π(x_0, k). The shield predicts S
control sequences H steps ahead on the scenario's noise-free plant (``plant_step_mean``):

* s = 0: u_0, then π in closed loop (what π would do);
* for each hold length n of ``hold_steps`` and each motion primitive a_p (P of them, a (v, ω)
  grid spanning the control bounds): a_p for n steps, then π in closed loop (n ≥ H: a_p
  throughout, a backup manoeuvre that does not rely on π),

so S = 1 + P·|hold_steps|. A sequence is *safe* when its worst slack is ≥ 0:

    slack = min( min_{h, j} (c_hj − δ_h),  max_± min_j (‖c±(x_H) − o_j‖ − r − R_j) − δ_H ),

c_hj the predicted clearance of x_h to keep-out disc j (centre o_j, radius R_j = obstacle
radius + robot radius) and δ_h = z_{1−ε}·σ_{min(h, K)} the CEC's chance-constraint back-off
(:meth:`torchctrl.cec.config.CECConfig.margins`, σ_h of :func:`torchctrl.cec.config.noise_spread`).
The second term (``terminal_set``) asks the last state to leave room for the robot to circle
at (v_min, +ω_max) or (v_min, −ω_max) for ever: on the noise-free plant that circle has radius
r = v_min/ω_max and centre c±(x_H) = p_H ± r·(−sin θ_H, cos θ_H), so its least clearance to
disc j is ‖c± − o_j‖ − r − R_j. A safe sequence then does not lead into a pocket from which no
sequence is safe. The shield returns

1. with ``keep_safe_proposal``, u_0 when sequence 0 is safe (π left alone where it is safe);
2. else the first control of the safe sequence with the least predicted cost
   J_s = Σ_{h<H} u_hᵀRu_h + Σ_{h=1..H} [p̃_hᵀQp̃_h + q(1 − cos θ̃_h)²];
3. else (no sequence is safe) the first control of the sequence whose worst slack is largest.

This is a one-step rollout (Bertsekas) restricted to safe sequences, with π as the base policy.
Without obstacles the shield is the identity. It costs 1 + (H − 1) evaluations of π on B·S
rows per call. The module needs no torchctrl at run time."""

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from torchctrl.gpi.policy import plant_step_mean
from torchctrl.policies.base import TrackingPolicy
from torchctrl.scenario import Scenario, require, require_int


@dataclass(frozen=True)
class ShieldConfig:
    """The shield's look-ahead, risk and motion primitives (module docstring)."""

    horizon: int = 8
    """H: predicted steps per sequence."""
    collision_risk: float = 1e-6
    """ε: a predicted state is safe when it is δ_h = z_{1−ε}·σ_{min(h,K)} outside every keep-out
    disc (the CEC's back-off formula at this ε and K). An episode passes an obstacle for tens of
    steps, so its risk is tens of times ε. The default is ten times below the CEC's, chosen
    from measurements (README, "One network for a family")."""
    risk_horizon: int | None = 2
    """K: steps of noise a back-off covers. The shield re-plans at every step from the measured
    state, so a predicted state's error is the noise of the few steps before the feedback has
    acted, not of the CEC plan's open-loop half turn (None: that half turn)."""
    speeds: int = 4
    """Primitive speeds: this many evenly spaced v in [v_min, v_max]."""
    turn_rates: int = 5
    """Primitive turn rates: this many evenly spaced ω in [ω_min, ω_max] (odd: ω = 0 is one)."""
    keep_safe_proposal: bool = False
    """True: return π's own control whenever its sequence is safe (a minimal-intervention
    filter); False: the cheapest safe sequence's, even where π's is safe (a one-step rollout)."""
    terminal_set: bool = True
    """A sequence is safe only if its last state x_H also leaves room to circle at
    (v_min, +ω_max) or (v_min, −ω_max) for ever: the better circle stays δ_H clear of every
    keep-out disc (module docstring)."""
    hold_steps: tuple[int, ...] = (1, 2, 4, 8)
    """How many steps each primitive is held before π takes over (≥ H: held throughout)."""

    def __post_init__(self) -> None:
        require_int(self.horizon, "horizon", 1)
        require_int(self.speeds, "speeds", 1)
        require_int(self.turn_rates, "turn_rates", 1)
        risk = self.collision_risk
        require(0 < risk < 0.5, "collision_risk", f"must be in (0, 0.5), got {risk!r}")
        if self.risk_horizon is not None:
            require_int(self.risk_horizon, "risk_horizon", 1)
        require(len(self.hold_steps) > 0, "hold_steps", "must name at least one hold length")
        for n in self.hold_steps:
            require_int(n, "hold_steps", 1)

    def margins(self, scenario: Scenario) -> list[float]:
        """δ_1 … δ_H (m): the CEC's chance-constraint back-off at this ε, K and H."""
        from torchctrl.cec.config import CECConfig

        cec = CECConfig(
            horizon=self.horizon, collision_risk=self.collision_risk, risk_horizon=self.risk_horizon
        )
        return cec.margins(scenario)

    def primitives(self, scenario: Scenario) -> np.ndarray:
        """[P, 2] (v, ω): the speeds × turn-rates grid over the control bounds."""
        v = np.linspace(scenario.v_bounds[0], scenario.v_bounds[1], self.speeds)
        w = np.linspace(scenario.w_bounds[0], scenario.w_bounds[1], self.turn_rates)
        if self.speeds == 1:
            v = np.array([scenario.v_bounds[0]])
        if self.turn_rates == 1:
            w = np.array([0.5 * (scenario.w_bounds[0] + scenario.w_bounds[1])])
        return np.stack(np.meshgrid(v, w, indexing="ij"), axis=-1).reshape(-1, 2)


class ShieldedPolicy(TrackingPolicy):
    """``u[B, 2] = ShieldedPolicy(state[B, 3], k[B])``: ``base`` behind the shield of the module
    docstring. Buffers: ``centres`` [M, 2], ``keep_out`` [M], ``margins`` [H], ``primitives``
    [S − 1, 2] (the grid once per hold length), ``hold`` [S] (steps each sequence's first control
    is held; 1 for π's), ``q_diag`` [2], ``r_diag`` [2]; ``base`` any :class:`TrackingPolicy` (its ``act``)."""

    horizon: int
    n_obstacles: int
    dt: float
    exact: bool
    heading_weight: float
    circle_radius: float  # r = v_min/ω_max of the terminal set (0: no terminal set)
    keep_safe_proposal: bool
    centres: Tensor
    keep_out: Tensor
    margins: Tensor
    primitives: Tensor
    hold: Tensor
    q_diag: Tensor
    r_diag: Tensor

    def __init__(
        self, base: TrackingPolicy, scenario: Scenario, config: ShieldConfig | None = None
    ) -> None:
        super().__init__(scenario)
        config = config or ShieldConfig()
        self.base = base
        f32 = torch.float32
        obs = scenario.obstacle_array()
        self.horizon = int(config.horizon)
        self.n_obstacles = int(obs.shape[0])
        self.dt = float(scenario.dt)
        self.exact = scenario.plant == "exact"
        self.register_buffer("centres", torch.tensor(obs[:, :2], dtype=f32).reshape(-1, 2))
        keep = obs[:, 2] + scenario.robot_radius
        self.register_buffer("keep_out", torch.tensor(keep, dtype=f32).reshape(-1))
        self.register_buffer("margins", torch.tensor(config.margins(scenario), dtype=f32))
        prims = torch.tensor(config.primitives(scenario), dtype=f32)
        self.register_buffer("primitives", prims.repeat(len(config.hold_steps), 1))
        holds = [1] + [
            min(int(n), self.horizon) for n in config.hold_steps for _ in range(len(prims))
        ]
        self.register_buffer("hold", torch.tensor(holds, dtype=torch.int64))
        self.register_buffer("q_diag", torch.tensor(scenario.cost.Q, dtype=f32))
        self.register_buffer("r_diag", torch.tensor(scenario.cost.R, dtype=f32))
        self.heading_weight = float(scenario.cost.q)
        turn = max(abs(w) for w in scenario.w_bounds)  # > 0: a Scenario has ω_min < ω_max
        radius = scenario.v_bounds[0] / turn  # ≤ 0 when the robot may stop: x_H's own check
        self.circle_radius = radius if config.terminal_set else 0.0
        self.keep_safe_proposal = bool(config.keep_safe_proposal)

    def predict(
        self, state: Tensor, k: Tensor, first: Tensor, hold: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Predicted cost J [B, S] and worst slack [B, S] of the S sequences that apply ``first``
        [B, S, 2] for ``hold`` [S] (int64) steps, then the base policy."""
        batch, n_seq = first.size(0), first.size(1)
        x = state.unsqueeze(1).expand(batch, n_seq, 3).reshape(batch * n_seq, 3)
        kk = k.unsqueeze(1).expand(batch, n_seq).reshape(batch * n_seq)
        u_first = self.clamp(first.reshape(batch * n_seq, 2))
        hold_rows = hold.unsqueeze(0).expand(batch, n_seq).reshape(batch * n_seq, 1)
        cost = torch.zeros(batch * n_seq, dtype=state.dtype, device=state.device)
        worst = torch.full_like(cost, float("inf"))
        u = u_first
        for h in range(self.horizon):
            if h > 0:
                u = torch.where(hold_rows > h, u_first, self.clamp(self.base.act(x, kk)))
            cost = cost + (u * u * self.r_diag).sum(dim=1)
            x = plant_step_mean(x, u, self.dt, self.exact)
            kk = kk + 1
            e = self.error_state(x, kk)
            heading = 1.0 - torch.cos(e[:, 2])
            track = (e[:, :2] * e[:, :2] * self.q_diag).sum(dim=1)
            cost = cost + track + self.heading_weight * heading * heading
            worst = torch.minimum(worst, self.nearest_clearance(x[:, :2]) - self.margins[h])
        if self.circle_radius > 0.0:
            worst = torch.minimum(worst, self.circling_slack(x) - self.margins[-1])
        return cost.view(batch, n_seq), worst.view(batch, n_seq)

    def nearest_clearance(self, points: Tensor) -> Tensor:
        """[N]: min_j ‖p − o_j‖ − R_j, each point p of ``points`` [N, 2] to its nearest disc."""
        gap = points.unsqueeze(1) - self.centres.unsqueeze(0)  # [N, M, 2]
        return (torch.linalg.vector_norm(gap, dim=2) - self.keep_out).min(dim=1).values

    def circling_slack(self, x: Tensor) -> Tensor:
        """[N]: the clearance of the better of x's two circles at (v_min, ±ω_max) (radius r,
        centres p ± r·(−sin θ, cos θ)) to the nearest keep-out disc, min_j ‖c − o_j‖ − r − R_j."""
        r = self.circle_radius
        normal = torch.stack([-torch.sin(x[:, 2]), torch.cos(x[:, 2])], dim=1) * r  # [N, 2]
        left = self.nearest_clearance(x[:, :2] + normal)
        right = self.nearest_clearance(x[:, :2] - normal)
        return torch.maximum(left, right) - r

    def act(self, state: Tensor, k: Tensor) -> Tensor:
        proposal = self.clamp(self.base.act(state, k))
        if self.n_obstacles == 0:
            return proposal
        batch = state.size(0)
        prims = self.primitives.unsqueeze(0).expand(batch, -1, 2)
        first = torch.cat([proposal.unsqueeze(1), prims], dim=1)  # [B, S, 2]
        cost, worst = self.predict(state, k, first, self.hold)
        safe = worst >= 0.0
        cheapest = torch.where(safe, cost, torch.full_like(cost, float("inf"))).argmin(dim=1)
        least_unsafe = worst.argmax(dim=1)
        choice = torch.where(
            safe[:, 0] & torch.full_like(safe[:, 0], self.keep_safe_proposal),
            torch.zeros_like(cheapest),
            torch.where(safe.any(dim=1), cheapest, least_unsafe),
        )
        return first[torch.arange(batch, device=state.device), choice]
