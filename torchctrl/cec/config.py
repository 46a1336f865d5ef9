"""Configuration of the certainty-equivalent controller (CEC) and of its demonstrations."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from torchctrl.scenario import require, require_int

__all__ = ["CECConfig", "SOLVERS", "PREDICTION_MODELS"]

SOLVERS = ("fatrop", "ipopt")
"""NLP solvers shipped in the CasADi wheel that the CEC can use."""

PREDICTION_MODELS = ("exact", "euler", "plant")
"""Prediction models: the exact sinc arc, the Euler step, or whatever the scenario's plant is."""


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
    obstacle_margin: float = 0.17
    """Back-off δ_1 in metres added to obstacle + robot radius for the first planned state
    x_1 (one step of motion noise acts before it is re-planned); the later states get the
    tightened δ_k of ``obstacle_margin_profile``."""
    obstacle_margin_growth: float = 0.0
    """Linear part of the tightening along the horizon, metres per step (see
    ``obstacle_margin_profile``). A plan then keeps its later states further out, leaving
    room to absorb the noise that accumulates before they are re-planned."""
    obstacle_margin_max: float = 0.35
    """δ_max: cap of the tightened margin (metres)."""
    obstacle_margin_profile: Literal["linear", "sqrt"] = "sqrt"
    """Shape of the tightening along the horizon: ``"linear"``, δ_k = δ_1 + (k − 1)·growth,
    or ``"sqrt"``, δ_k = δ_1·√k + (k − 1)·growth (the spread σ√k of k steps of accumulated
    noise, which the robot cannot cancel while it turns in place at v_min next to an
    obstacle); both capped at δ_max and never below δ_1."""
    contact_margin: float = 0.05
    """Second-tier keep-out: r_j + r_robot + this (metres), with its own, much heavier slack
    penalty, so that a plan which must break the back-off margin still keeps off contact."""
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
    restart_on_slack: bool = True
    """When a plan reaches the contact tier (contact slack > 1 mm) or no solver converged,
    also solve from other guesses (cold feed-forward, hard turns at v_min) and keep the
    cheapest converged plan."""
    multi_start: Literal["contact", "always"] = "contact"
    """When to run the multi-start: ``"contact"`` (the plan reaches the contact tier or no
    solver converged, see ``restart_on_slack``) or ``"always"`` (every step: ~15× the solve
    time, and measured no better tracking on course2025 than the warm chain alone)."""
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
            math.isfinite(self.obstacle_margin) and self.obstacle_margin >= 0,
            "obstacle_margin",
            f"must be ≥ 0, got {self.obstacle_margin!r}",
        )
        for name in (
            "obstacle_margin_growth",
            "obstacle_margin_max",
            "heading_lookahead",
            "contact_margin",
            "contact_slack_l1",
            "contact_slack_l2",
        ):
            value = getattr(self, name)
            require(math.isfinite(value) and value >= 0, name, f"must be ≥ 0, got {value!r}")
        for name in ("slack_l1", "slack_l2"):
            value = getattr(self, name)
            require(math.isfinite(value) and value >= 0, name, f"must be ≥ 0, got {value!r}")
        require(
            self.slack_l1 + self.slack_l2 > 0,
            "slack_l1",
            "slack_l1 and slack_l2 cannot both be 0 (the slacks would be free)",
        )
        require(
            self.obstacle_margin_profile in ("linear", "sqrt"),
            "obstacle_margin_profile",
            f"must be 'linear' or 'sqrt', got {self.obstacle_margin_profile!r}",
        )
        require(
            self.multi_start in ("contact", "always"),
            "multi_start",
            f"must be 'contact' or 'always', got {self.multi_start!r}",
        )
        require_int(self.print_level, "print_level", 0)

    def margins(self) -> list[float]:
        """δ_1 … δ_T, the back-off of each planned state x_1 … x_T (metres)."""
        scale = [
            math.sqrt(k + 1) if self.obstacle_margin_profile == "sqrt" else 1.0
            for k in range(self.horizon)
        ]
        return [
            max(
                self.obstacle_margin,
                min(
                    self.obstacle_margin * scale[k] + k * self.obstacle_margin_growth,
                    self.obstacle_margin_max,
                ),
            )
            for k in range(self.horizon)
        ]

    def prediction_plant(self, scenario_plant: str) -> str:
        """The plant string passed to :func:`torchctrl.model.dynamics` in the NLP."""
        return scenario_plant if self.model == "plant" else self.model
