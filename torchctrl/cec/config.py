"""Configuration of the certainty-equivalent controller (CEC) and of its demonstrations."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from torchctrl.scenario import ConfigError

__all__ = ["CECConfig", "SOLVERS", "PREDICTION_MODELS"]

SOLVERS = ("fatrop", "ipopt")
"""NLP solvers shipped in the CasADi wheel that the CEC can use."""

PREDICTION_MODELS = ("exact", "euler", "plant")
"""Prediction models: the exact sinc arc, the Euler step, or whatever the scenario's plant is."""


def _check(ok: bool, field_name: str, message: str) -> None:
    if not ok:
        raise ConfigError(f"{field_name}: {message}")


@dataclass(frozen=True)
class CECConfig:
    """The receding-horizon NLP and how it is solved (defaults: ``shared/PROBLEM.md``)."""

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
    obstacle_margin: float = 0.3
    """Back-off δ_1 in metres added to obstacle + robot radius for the first planned state
    x_1, so that the real disc stays clear under the motion noise (σ = 0.04 m per step).
    0.3 is the smallest tried that gave no collision over 100 seeds on course2025 (0.25: 1–3
    seeds collide, all in the turn-in-place next to the obstacle at (1, 2))."""
    obstacle_margin_growth: float = 0.0
    """Constraint tightening along the horizon: δ_k = min(δ_1 + (k − 1)·growth, δ_max) for
    x_k. A plan then keeps its later states further out, leaving room to absorb noise."""
    obstacle_margin_max: float = 0.5
    """δ_max: cap of the tightened margin (metres)."""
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
    print_level: int = 0
    """Solver verbosity (0: silent)."""

    def __post_init__(self) -> None:
        _check(
            isinstance(self.horizon, int) and self.horizon >= 2,
            "horizon",
            f"must be an integer ≥ 2, got {self.horizon!r}",
        )
        _check(
            math.isfinite(self.discount) and 0 < self.discount <= 1,
            "discount",
            f"must be in (0, 1], got {self.discount!r}",
        )
        _check(self.model in PREDICTION_MODELS, "model", f"must be one of {PREDICTION_MODELS}")
        _check(self.solver in SOLVERS, "solver", f"must be one of {SOLVERS}, got {self.solver!r}")
        _check(
            self.fallback_solver in SOLVERS + ("none",),
            "fallback_solver",
            f"must be one of {SOLVERS + ('none',)}, got {self.fallback_solver!r}",
        )
        for name in ("tol", "mu_init"):
            value = getattr(self, name)
            _check(math.isfinite(value) and value > 0, name, f"must be > 0, got {value!r}")
        for name in ("max_iter", "fallback_max_iter"):
            value = getattr(self, name)
            _check(
                isinstance(value, int) and value >= 1,
                name,
                f"must be a positive integer, got {value!r}",
            )
        _check(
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
            _check(math.isfinite(value) and value >= 0, name, f"must be ≥ 0, got {value!r}")
        for name in ("slack_l1", "slack_l2"):
            value = getattr(self, name)
            _check(math.isfinite(value) and value >= 0, name, f"must be ≥ 0, got {value!r}")
        _check(
            self.slack_l1 + self.slack_l2 > 0,
            "slack_l1",
            "slack_l1 and slack_l2 cannot both be 0 (the slacks would be free)",
        )
        _check(
            isinstance(self.print_level, int) and self.print_level >= 0,
            "print_level",
            f"must be a non-negative integer, got {self.print_level!r}",
        )

    def margins(self) -> list[float]:
        """δ_1 … δ_T, the back-off of each planned state x_1 … x_T (metres)."""
        return [
            max(
                self.obstacle_margin,
                min(
                    self.obstacle_margin + k * self.obstacle_margin_growth, self.obstacle_margin_max
                ),
            )
            for k in range(self.horizon)
        ]

    def prediction_plant(self, scenario_plant: str) -> str:
        """The plant string passed to :func:`torchctrl.model.dynamics` in the NLP."""
        return scenario_plant if self.model == "plant" else self.model
