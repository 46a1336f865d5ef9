"""Configuration of the certainty-equivalent controller (CEC) and of its demonstrations."""

import math
from dataclasses import dataclass
from statistics import NormalDist
from typing import Literal

import numpy as np

from torchctrl.scenario import Scenario, require, require_int

SOLVERS = ("fatrop", "ipopt")  # shipped in the CasADi wheel
PREDICTION_MODELS = ("exact", "euler", "plant")  # exact sinc arc, Euler step, the plant's
MULTI_STARTS = ("off", "contact", "cold", "always")
GUIDES = ("auto", "off", "multi_start", "every_step")
GUIDE_STARTS = ("auto", "rollout", "tracked", "both")
GUIDE_PLANS = ("safety", "optimum")


def noise_spread(scenario: Scenario, k: int) -> float:
    """σ_k (m): std, in any direction, of the position error of a state planned k steps ahead
    (open loop, linearised): step j's heading noise moves p_k sideways by ≤ v_max·Δ·(k − j)·w_θ,
    so σ_k² ≤ k·σ_p² + σ_θ²·(v_max·Δ)²·(k − 1)·k·(2k − 1)/6 with σ_p = max(σ_x, σ_y)."""
    sth = scenario.noise_std[2]
    lever = scenario.v_bounds[1] * scenario.dt
    heading = sth * sth * lever * lever * (k - 1) * k * (2 * k - 1) / 6 if k > 0 else 0.0
    return math.sqrt(k * scenario.position_sigma**2 + heading)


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
    """ε: design risk per step of entering a keep-out disc; x_k is backed off by :meth:`margins`."""
    risk_horizon: int | None = None
    """K: x_k's back-off covers min(k, K) steps of noise (None: ⌊π / (max|ω|·Δ)⌋, a half turn)."""
    contact_risk: float = 0.02
    """ε_c ≥ ε: risk of the second keep-out tier, penalised much more (:meth:`contact_margins`)."""
    contact_slack_l1: float = 1e5
    """Linear weight on the contact slacks (0 with ``contact_slack_l2 = 0``: no second tier)."""
    contact_slack_l2: float = 1e5
    """Quadratic weight on the contact slacks."""
    heading_lookahead: float = 0.0
    """If > 0: the point this far (m) ahead of each planned state must clear the zone too."""
    slack_l1: float = 1000.0
    """Linear (exact-penalty) weight on the obstacle slacks s ≥ 0 (per metre)."""
    slack_l2: float = 1000.0
    """Quadratic weight on the obstacle slacks."""
    multi_start: Literal["off", "contact", "cold", "always"] = "contact"
    """Also solve from other guesses (cold, hard left, hard right): never (``"off"``); all, when
    the plan reaches the contact tier (``"contact"``); that, and the cold guess whenever the
    plan's cost rose by more than ``switch_margin`` since the last step, or the last step was
    not a contact-free warm solve (``"cold"``: for layouts where a warm-start chain gets stuck on
    the worse side; the horizon's cost can also pick a side that is dearer later); or all, at
    every step (``"always"``). Only with obstacles."""
    guide: Literal["auto", "off", "multi_start", "every_step"] = "auto"
    """A global guess: the full-episode plan of :attr:`guide_plan` (solved once per scenario),
    from step k on, as the guesses of :attr:`guide_starts`. ``"multi_start"``:
    more multi-start guesses; ``"every_step"``: also solved at every step (one or two more
    NLP solves a step); ``"auto"``: ``"every_step"`` where the back-off closes a passage (two
    keep-out discs grown by the largest back-off overlap; there a warm-start chain keeps one
    side of the wall), else ``"off"``."""
    guide_starts: Literal["auto", "rollout", "tracked", "both"] = "auto"
    """The guesses the guide gives a solve at step k: ``"rollout"``, its controls ū_k … ū_{k+T−1}
    rolled out open loop from the state (the noise has moved the state off the guide, and the
    rollout drifts further); ``"tracked"``, its states x̄_{k+1} … x̄_{k+T} tracked from the state,
    u_j = clip(ū_j + (e_x/Δ, (e_θ + e_y/ℓ)/Δ)) with (e_x, e_y, e_θ) = x̄_j − x_j in the robot's
    frame and ℓ = v_max·Δ (the along-track and heading errors closed in one step, the lateral one
    turned into heading over one full-speed step); ``"both"``, each, keeping the cheapest plan
    (with ``guide = "every_step"``, one more NLP solve a step); ``"auto"``
    (:meth:`guide_starts_mode`): ``"both"`` where the guide passes a passage that even the
    smallest back-off closes (tracking it there pulls the plan into the wall), else
    ``"tracked"``."""
    guide_plan: Literal["safety", "optimum"] = "safety"
    """The guide's plan: ``"safety"``, the safety reference at this CEC's ε
    (:func:`torchctrl.bound.safety_reference`: the noise-free full-episode optimum kept δ_1 =
    z_{1−ε}·σ_p, this CEC's first-stage back-off, outside every keep-out disc, from the
    reference, the optimum continued over δ_1 and this CEC's noise-free closed loop guided by the
    optimum), so that the guide never runs where no plan of this CEC may; or ``"optimum"``, the
    noise-free optimum itself, which may thread passages the back-off closes."""
    guide_stride: int = 2
    """With ``guide = "every_step"``, the guided solves are spread over this many steps: step k
    solves from the i-th guess of :attr:`guide_starts` (``"both"``: 0 rollout, 1 tracked; else
    its one guess, i = 0) where i ≡ k (mod stride): with 2, ``"both"`` alternates its guesses,
    the others solve at even steps. 1: every guess at every step. A guided plan found at step k becomes the warm start of k + 1, so
    a stride of 2 keeps most of the guide's effect for half its solves."""
    switch_margin: float = 0.2
    """A multi-start plan replaces the first only if cheaper by more than this fraction (and
    ``"cold"`` tries the cold guess when the cost grew by more than it)."""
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
        ok = self.guide in GUIDES
        require(ok, "guide", f"must be one of {GUIDES}, got {self.guide!r}")
        ok = self.guide_starts in GUIDE_STARTS
        message = f"must be one of {GUIDE_STARTS}, got {self.guide_starts!r}"
        require(ok, "guide_starts", message)
        ok = self.guide_plan in GUIDE_PLANS
        require(ok, "guide_plan", f"must be one of {GUIDE_PLANS}, got {self.guide_plan!r}")
        require_int(self.guide_stride, "guide_stride", 1)
        require_int(self.print_level, "print_level", 0)

    def guide_mode(self, scenario: Scenario) -> str:
        """:attr:`guide` for ``scenario``. ``"auto"`` is ``"every_step"`` when the back-off closes
        a passage: two keep-out discs grown by the largest back-off δ = max_k δ_k overlap,
        ‖c_i − c_j‖ < ρ_i + ρ_j + 2·(r_robot + δ) (the plan's far stages then see one wall where
        the noise-free optimum may pass either side, and a local solve keeps its chain's side);
        else ``"off"``. Without obstacles it is always ``"off"``."""
        if not scenario.obstacles:
            return "off"
        if self.guide != "auto":
            return self.guide
        grow = scenario.robot_radius + max(self.margins(scenario))
        for i, a in enumerate(scenario.obstacles):
            for b in scenario.obstacles[i + 1 :]:
                if math.hypot(a.x - b.x, a.y - b.y) < a.radius + b.radius + 2 * grow:
                    return "every_step"
        return "off"

    def guide_starts_mode(self, scenario: Scenario, guide_positions: np.ndarray) -> str:
        """:attr:`guide_starts` for ``scenario`` and the guide's positions [T + 1, 2].
        ``"auto"`` is ``"both"`` when a guide position p is inside two keep-out discs grown by
        the smallest back-off δ_1 (:meth:`margins`) at once, ‖p − c_i‖ < ρ_i + r_robot + δ_1
        and ‖p − c_j‖ < ρ_j + r_robot + δ_1 (no planned state can follow it there), else
        ``"tracked"``."""
        if self.guide_starts != "auto":
            return self.guide_starts
        xy = np.asarray(guide_positions, dtype=float).reshape(-1, 2)
        grow = scenario.robot_radius + self.margins(scenario)[0]
        inside = [
            np.hypot(xy[:, 0] - o.x, xy[:, 1] - o.y) < o.radius + grow for o in scenario.obstacles
        ]
        for i, a in enumerate(inside):
            for b in inside[i + 1 :]:
                if np.any(a & b):
                    return "both"
        return "tracked"

    def risk_steps(self, scenario: Scenario) -> int:
        """K of :attr:`risk_horizon`: the field, or ⌊π / (max(|ω_min|, |ω_max|)·Δ)⌋ when None."""
        return scenario.half_turn_steps if self.risk_horizon is None else self.risk_horizon

    def margins(self, scenario: Scenario) -> list[float]:
        """δ_k = z_{1−ε}·σ_{min(k, K)} (m) for x_1 … x_T (K = :meth:`risk_steps`, σ_k =
        :func:`noise_spread`): x_k planned δ_k outside a keep-out disc stays out w.p. ≥ 1 − ε."""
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
