"""Configuration of the certainty-equivalent controller (CEC) and of its demonstrations."""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist
from typing import Literal

from torchctrl.scenario import Scenario, require, require_int

SOLVERS = ("fatrop", "ipopt")
"""NLP solvers shipped in the CasADi wheel that the CEC can use."""
PREDICTION_MODELS = ("exact", "euler", "plant")
"""Prediction models: the exact sinc arc, the Euler step, or whatever the scenario's plant is."""
MULTI_STARTS = ("off", "contact", "always")
"""When the CEC runs its multi-start (see :attr:`CECConfig.multi_start`)."""


def noise_spread(scenario: Scenario, k: int) -> float:
    """σ_k: standard deviation, along any direction, of the position error that k steps of
    motion noise give a state planned k steps ahead (metres; 0 for k = 0).

    Open loop, linearised, Gaussian: the noise w_j ~ N(0, diag(σ_x², σ_y², σ_θ²)) enters x_j
    (j = 1 … k) independently; its position part adds to p_k, its heading part turns every later
    displacement of length v·Δ ≤ v_max·Δ by w_θ, moving p_k sideways by ≤ v_max·Δ·(k − j)·w_θ.
    Along a unit normal the error is Gaussian with variance

        σ_k² ≤ k·σ_p² + σ_θ²·(v_max·Δ)²·Σ_{j=1}^{k} (k − j)²
             = k·σ_p² + σ_θ²·(v_max·Δ)²·(k − 1)·k·(2k − 1)/6,       σ_p = max(σ_x, σ_y),

    whose right-hand side is returned: a bound for every heading, speed and obstacle direction.
    """
    sx, sy, sth = scenario.noise_std
    lever = scenario.v_bounds[1] * scenario.dt
    heading = sth * sth * lever * lever * (k - 1) * k * (2 * k - 1) / 6 if k > 0 else 0.0
    return math.sqrt(k * max(sx, sy) ** 2 + heading)


@dataclass(frozen=True)
class CECConfig:
    """The receding-horizon NLP and how it is solved (defaults: ``docs/problem.md``)."""

    horizon: int = 15
    """T: number of controls u_0 … u_{T−1} planned per solve (states x_1 … x_T)."""
    discount: float = 0.98
    """γ: stage k's cost is weighted γ^k; the terminal cost is not discounted (the report)."""
    model: Literal["exact", "euler", "plant"] = "exact"
    """Prediction model: the ``"exact"`` sinc arc (the report's), ``"euler"``, or ``"plant"``."""
    solver: Literal["fatrop", "ipopt"] = "fatrop"
    """Primary NLP solver: fatrop (structure-exploiting Riccati interior point) or IPOPT."""
    fallback_solver: Literal["fatrop", "ipopt", "none"] = "ipopt"
    """Solver tried from the same warm start when the primary fails (``"none"``: skip it)."""
    tol: float = 1e-4
    """KKT tolerance of the primary solver."""
    max_iter: int = 60
    """Iteration limit of the primary solver per solve."""
    fallback_max_iter: int = 300
    """Iteration limit of the fallback solver (it runs rarely, and must be robust)."""
    mu_init: float = 1e-2
    """Initial barrier parameter (small because the warm start is close to the optimum)."""
    warm_start: bool = True
    """Start each solve from the shifted previous solution (primal; duals for IPOPT)."""
    collision_risk: float = 1e-5
    """ε: design probability per step that the robot disc enters a keep-out disc r_j + r_robot
    (noise model of :func:`noise_spread`); backs off x_k by δ_k = z_{1−ε}·σ_k (:meth:`margins`)."""
    risk_horizon: int | None = None
    """K: the back-off of x_k covers min(k, K) open-loop steps of noise, what arrives before the
    closed loop rejects it. None: ⌊π / (max|ω|·Δ)⌋, the steps of a half turn (v ≥ v_min, so the
    robot escapes a push in every direction only once it has turned towards it)."""
    contact_risk: float = 0.02
    """ε_c ≥ ε: risk level of the second-tier keep-out r_j + r_robot + z_{1−ε_c}·σ_min(k,K), with
    a much heavier slack penalty: a plan that must break the back-off stays below risk ε_c."""
    contact_slack_l1: float = 1e5
    """Linear weight on the contact slacks (0 with ``contact_slack_l2 = 0``: no second tier)."""
    contact_slack_l2: float = 1e5
    """Quadratic weight on the contact slacks."""
    heading_lookahead: float = 0.0
    """If > 0: the point this many metres ahead of each planned state along its heading must
    also clear the keep-out zone (same slack), room to turn away; 0 disables."""
    slack_l1: float = 1000.0
    """Linear (exact-penalty) weight on the obstacle slacks s ≥ 0 (per metre)."""
    slack_l2: float = 1000.0
    """Quadratic weight on the obstacle slacks."""
    multi_start: Literal["off", "contact", "always"] = "contact"
    """When to solve from other guesses too (cold, hard left/right turns at v_min) and keep the
    cheapest converged plan: ``"off"``; ``"contact"``: when the plan reaches the contact tier
    (slack > 1 mm) or nothing converged; ``"always"`` (several times the solve time)."""
    switch_margin: float = 0.2
    """Hysteresis: a multi-start plan replaces the first guess's converged plan only if cheaper
    by more than this fraction of its cost (0: any cheaper plan)."""
    print_level: int = 0
    """Solver verbosity (0: silent)."""

    def __post_init__(self) -> None:
        require_int(self.horizon, "horizon", 2)
        ok = math.isfinite(self.discount) and 0 < self.discount <= 1
        require(ok, "discount", f"must be in (0, 1], got {self.discount!r}")
        require(self.model in PREDICTION_MODELS, "model", f"must be one of {PREDICTION_MODELS}")
        require(self.solver in SOLVERS, "solver", f"must be one of {SOLVERS}, got {self.solver!r}")
        fallbacks = SOLVERS + ("none",)
        ok = self.fallback_solver in fallbacks
        require(ok, "fallback_solver", f"must be one of {fallbacks}, got {self.fallback_solver!r}")
        for name in ("tol", "mu_init"):
            value = getattr(self, name)
            require(math.isfinite(value) and value > 0, name, f"must be > 0, got {value!r}")
        for name in ("max_iter", "fallback_max_iter"):
            require_int(getattr(self, name), name, 1)
        risk = self.collision_risk
        ok = math.isfinite(risk) and 0 < risk < 0.5
        require(ok, "collision_risk", f"must be in (0, 0.5), got {risk!r}")
        if self.risk_horizon is not None:
            require_int(self.risk_horizon, "risk_horizon", 1)
        ok = math.isfinite(self.contact_risk) and risk <= self.contact_risk < 0.5
        require(ok, "contact_risk", f"must be in [collision_risk, 0.5), got {self.contact_risk!r}")
        slacks = ("contact_slack_l1", "contact_slack_l2", "slack_l1", "slack_l2")
        for name in ("heading_lookahead", *slacks, "switch_margin"):
            value = getattr(self, name)
            require(math.isfinite(value) and value >= 0, name, f"must be ≥ 0, got {value!r}")
        both_zero = "slack_l1 and slack_l2 cannot both be 0 (the slacks would be free)"
        require(self.slack_l1 + self.slack_l2 > 0, "slack_l1", both_zero)
        ok = self.multi_start in MULTI_STARTS
        require(ok, "multi_start", f"must be one of {MULTI_STARTS}, got {self.multi_start!r}")
        require_int(self.print_level, "print_level", 0)

    def risk_steps(self, scenario: Scenario) -> int:
        """K of :attr:`risk_horizon`: the field, or ⌊π / (max(|ω_min|, |ω_max|)·Δ)⌋ when None."""
        if self.risk_horizon is not None:
            return self.risk_horizon
        turn_rate = max(abs(w) for w in scenario.w_bounds)
        return max(1, math.floor(math.pi / (turn_rate * scenario.dt) + 1e-9))

    def margins(self, scenario: Scenario) -> list[float]:
        """δ_1 … δ_T, the back-off of each planned state x_1 … x_T (metres).

        δ_k = z_{1−ε}·σ_{min(k, K)}, z the standard normal quantile, ε = :attr:`collision_risk`,
        K = :meth:`risk_steps`, σ_k = :func:`noise_spread`. A realised state whose plan keeps its
        centre r_j + r_robot + δ_k from obstacle j lies outside the disc r_j + r_robot with
        probability ≥ 1 − ε: the disc lies beyond the tangent line at the planned distance, and
        the noise along its normal is N(0, ≤ σ_k²).
        """
        return self._margins_at(scenario, self.collision_risk)

    def contact_margins(self, scenario: Scenario) -> list[float]:
        """The second tier's margins: :meth:`margins` at the risk ε_c = :attr:`contact_risk`."""
        return self._margins_at(scenario, self.contact_risk)

    def _margins_at(self, scenario: Scenario, risk: float) -> list[float]:
        z, K = NormalDist().inv_cdf(1.0 - risk), self.risk_steps(scenario)
        return [z * noise_spread(scenario, min(k, K)) for k in range(1, self.horizon + 1)]

    def prediction_plant(self, scenario_plant: str) -> str:
        """The plant string passed to :func:`torchctrl.model.dynamics` in the NLP."""
        return scenario_plant if self.model == "plant" else self.model
