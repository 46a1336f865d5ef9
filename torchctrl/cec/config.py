"""Configuration of the certainty-equivalent controller (CEC) and of its demonstrations."""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist
from typing import Literal

from torchctrl.scenario import Scenario, require, require_int

__all__ = ["CECConfig", "SOLVERS", "PREDICTION_MODELS", "MULTI_STARTS", "noise_spread"]

SOLVERS = ("fatrop", "ipopt")
"""NLP solvers shipped in the CasADi wheel that the CEC can use."""

PREDICTION_MODELS = ("exact", "euler", "plant")
"""Prediction models: the exact sinc arc, the Euler step, or whatever the scenario's plant is."""

MULTI_STARTS = ("off", "contact", "always")
"""When the CEC runs its multi-start (see :attr:`CECConfig.multi_start`)."""


def noise_spread(scenario: Scenario, k: int) -> float:
    """σ_k: standard deviation, along any direction, of the position error that k steps of
    motion noise give a state planned k steps ahead (metres; 0 for k = 0).

    Model (open loop, linearised, Gaussian): the realised state follows the plan's controls
    u_0 … u_{k−1}, and the noise w_j = (w_x, w_y, w_θ) ~ N(0, diag(σ_x², σ_y², σ_θ²)) enters
    x_j (j = 1 … k) independently. Its position part adds to p_k directly. Its heading part
    turns every later displacement of length v·Δ ≤ v_max·Δ by w_θ, moving p_k sideways by at
    most v_max·Δ·(k − j)·w_θ. Along a unit normal n the error is then Gaussian with variance

        σ_k² ≤ k·σ_p² + σ_θ²·(v_max·Δ)²·Σ_{j=1}^{k} (k − j)²
             = k·σ_p² + σ_θ²·(v_max·Δ)²·(k − 1)·k·(2k − 1)/6,       σ_p = max(σ_x, σ_y),

    and the right-hand side is returned. The top speed and the larger position σ make it an
    upper bound for every heading, speed and obstacle direction of that model.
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
    """Prediction model: ``"exact"`` sinc arc (the report's), ``"euler"``, or ``"plant"``
    (the scenario's own plant)."""
    solver: Literal["fatrop", "ipopt"] = "fatrop"
    """Primary NLP solver: ``"fatrop"`` (structure-exploiting Riccati interior point) or
    ``"ipopt"`` (MUMPS)."""
    fallback_solver: Literal["fatrop", "ipopt", "none"] = "ipopt"
    """Solver tried (from the same warm start) when the primary one fails; ``"none"`` skips
    straight to the shifted previous plan."""
    tol: float = 1e-4
    """KKT tolerance of the primary solver (fatrop's ``tol``; IPOPT's ``tol``)."""
    max_iter: int = 60
    """Iteration limit of the primary solver per solve."""
    fallback_max_iter: int = 300
    """Iteration limit of the fallback solver (it runs rarely, and must be robust)."""
    mu_init: float = 1e-2
    """Initial barrier parameter (small because the warm start is close to the optimum)."""
    warm_start: bool = True
    """Start each solve from the shifted previous solution (primal; duals for IPOPT)."""
    collision_risk: float = 1e-5
    """ε: the design probability per step that the robot disc enters an obstacle's keep-out
    disc r_j + r_robot, under the linear-Gaussian noise model of :func:`noise_spread`; each
    planned state's constraint is backed off by δ_k = z_{1−ε}·σ_k (see :meth:`margins`)."""
    risk_horizon: int | None = None
    """K: the back-off of x_k covers the noise of min(k, K) open-loop steps. The controller
    re-plans every step, so the plan's later states need room for the noise that arrives
    before the closed loop has rejected it, not for the open-loop spread of the whole
    horizon (which would push the plan away from the obstacles by z·σ_T). None: derived
    (:meth:`risk_steps`) as the whole steps of full-rate turning within a half turn,
    ⌊π / (max|ω|·Δ)⌋: the robot cannot stop (v ≥ v_min), so it can move away from a push in
    every direction only once it has (almost) turned towards it."""
    contact_risk: float = 0.02
    """ε_c ≥ ε: the risk level of the second-tier keep-out r_j + r_robot + z_{1−ε_c}·σ_min(k,K)
    (see :meth:`contact_margins`), with its own, much heavier slack penalty: a plan that must break
    the back-off (the noise pushed the robot in, or tracking pressure outweighs the back-off
    slack penalty) still keeps each planned state's collision risk below ε_c."""
    contact_slack_l1: float = 1e5
    """Linear weight on the second-tier (contact) slacks; 0 with ``contact_slack_l2 = 0``
    disables the tier."""
    contact_slack_l2: float = 1e5
    """Quadratic weight on the contact slacks."""
    heading_lookahead: float = 0.0
    """If > 0: the point this many metres ahead of each planned state along its heading must
    also clear the keep-out zone (same slack). The robot cannot stop (v ≥ v_min), so facing an
    obstacle needs room to turn away; 0 disables."""
    slack_l1: float = 1000.0
    """Linear (exact-penalty) weight on the obstacle slacks s ≥ 0 (per metre)."""
    slack_l2: float = 1000.0
    """Quadratic weight on the obstacle slacks."""
    multi_start: Literal["off", "contact", "always"] = "contact"
    """When to solve from other guesses as well (the cold feed-forward guess, hard left and
    right turns at v_min) and keep the cheapest converged plan (a local solve keeps the
    homotopy class of its warm start, e.g. the far side of an obstacle): ``"off"``;
    ``"contact"``: when the plan reaches the contact tier (contact slack > 1 mm) or no solver
    converged; ``"always"``: at every step (several times the solve time)."""
    switch_margin: float = 0.2
    """A multi-start plan replaces the converged plan of the first guess only if its cost is
    lower by more than this fraction of it: hysteresis, so that the controller does not flip
    between plans of near-equal horizon cost that pass an obstacle on different sides (the
    horizon cannot tell which is cheaper in the long run). 0: any cheaper plan."""
    print_level: int = 0
    """Solver verbosity (0: silent)."""

    def __post_init__(self) -> None:
        require_int(self.horizon, "horizon", 2)
        require(
            math.isfinite(self.discount) and 0 < self.discount <= 1,
            "discount",
            f"must be in (0, 1], got {self.discount!r}",
        )
        require(self.model in PREDICTION_MODELS, "model", f"must be one of {PREDICTION_MODELS}")
        require(self.solver in SOLVERS, "solver", f"must be one of {SOLVERS}, got {self.solver!r}")
        require(
            self.fallback_solver in SOLVERS + ("none",),
            "fallback_solver",
            f"must be one of {SOLVERS + ('none',)}, got {self.fallback_solver!r}",
        )
        for name in ("tol", "mu_init"):
            value = getattr(self, name)
            require(math.isfinite(value) and value > 0, name, f"must be > 0, got {value!r}")
        for name in ("max_iter", "fallback_max_iter"):
            require_int(getattr(self, name), name, 1)
        require(
            math.isfinite(self.collision_risk) and 0 < self.collision_risk < 0.5,
            "collision_risk",
            f"must be in (0, 0.5), got {self.collision_risk!r}",
        )
        if self.risk_horizon is not None:
            require_int(self.risk_horizon, "risk_horizon", 1)
        require(
            math.isfinite(self.contact_risk) and self.collision_risk <= self.contact_risk < 0.5,
            "contact_risk",
            f"must be in [collision_risk, 0.5), got {self.contact_risk!r}",
        )
        for name in ("heading_lookahead", "contact_slack_l1", "contact_slack_l2"):
            value = getattr(self, name)
            require(math.isfinite(value) and value >= 0, name, f"must be ≥ 0, got {value!r}")
        for name in ("slack_l1", "slack_l2", "switch_margin"):
            value = getattr(self, name)
            require(math.isfinite(value) and value >= 0, name, f"must be ≥ 0, got {value!r}")
        require(
            self.slack_l1 + self.slack_l2 > 0,
            "slack_l1",
            "slack_l1 and slack_l2 cannot both be 0 (the slacks would be free)",
        )
        require(
            self.multi_start in MULTI_STARTS,
            "multi_start",
            f"must be one of {MULTI_STARTS}, got {self.multi_start!r}",
        )
        require_int(self.print_level, "print_level", 0)

    def risk_steps(self, scenario: Scenario) -> int:
        """K of :attr:`risk_horizon`: the field, or ⌊π / (max(|ω_min|, |ω_max|)·Δ)⌋ when None."""
        if self.risk_horizon is not None:
            return self.risk_horizon
        turn_rate = max(abs(w) for w in scenario.w_bounds)
        return max(1, math.floor(math.pi / (turn_rate * scenario.dt) + 1e-9))

    def margins(self, scenario: Scenario) -> list[float]:
        """δ_1 … δ_T, the back-off of each planned state x_1 … x_T (metres).

        δ_k = z_{1−ε}·σ_{min(k, K)} with z the standard normal quantile, ε =
        :attr:`collision_risk`, K = :meth:`risk_steps` and σ_k = :func:`noise_spread`. Under
        the model of :func:`noise_spread`, a realised state whose plan keeps its centre
        r_j + r_robot + δ_k from obstacle j lies outside the disc r_j + r_robot with
        probability ≥ 1 − ε: the disc lies beyond the tangent line at the planned distance,
        and the noise along that line's normal is N(0, ≤ σ_k²).
        """
        z, K = NormalDist().inv_cdf(1.0 - self.collision_risk), self.risk_steps(scenario)
        return [z * noise_spread(scenario, min(k, K)) for k in range(1, self.horizon + 1)]

    def contact_margins(self, scenario: Scenario) -> list[float]:
        """The second tier's margins beyond r_j + r_robot for x_1 … x_T (metres): those of
        :meth:`margins` at the looser risk ε_c = :attr:`contact_risk`."""
        z, K = NormalDist().inv_cdf(1.0 - self.contact_risk), self.risk_steps(scenario)
        return [z * noise_spread(scenario, min(k, K)) for k in range(1, self.horizon + 1)]

    def prediction_plant(self, scenario_plant: str) -> str:
        """The plant string passed to :func:`torchctrl.model.dynamics` in the NLP."""
        return scenario_plant if self.model == "plant" else self.model
