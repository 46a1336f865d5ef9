"""The CEC's nonlinear program, built once per (scenario, configuration).

Multiple shooting in world coordinates, horizon T, noise replaced by its mean (zero)::

    min   Σ_{k=0}^{T−1} γ^k L(e_k, u_k) + L_T(e_T) + Σ_{k=1}^{T} Σ_j (ρ₁ s_kj + ρ₂ s_kj²)
    over  u_0 … u_{T−1} ∈ [v_min, v_max] × [ω_min, ω_max],  x_1 … x_T,  s_kj ≥ 0
    s.t.  x_{k+1} = f(x_k, u_k)                      (k = 0 … T−1, x_0 = the parameter)
          ‖p_k − c_j‖ + s_kj ≥ r_j + r_robot + δ_k   (k = 1 … T, every obstacle j)

with e_k = error_state(x_k, r_{τ+k}), L the scenario's stage cost
p̃ᵀQp̃ + q(1 − cos θ̃)² + uᵀRu, L_T the same without the control term, f =
:func:`torchctrl.model.dynamics` called on CasADi symbols (the simulator's model, never a
second copy), δ_k the chance-constraint back-off of :meth:`CECConfig.margins` (it grows
along the horizon with the noise accumulated up to stage k) and s the penalised slacks. The fixed initial stage x_0 is
not constrained, so a measured state inside the margin (or the obstacle) still has a
solution, reported through the slacks.

Parameters p = [x_0 (3), r_τ … r_{τ+T} (3 each: rx, ry, α)]: the current state and the
reference window, so the function is built once and reused for every step.

Decision vector (stage-wise, the order fatrop's Riccati recursion needs)::

    [u_0 | x_1, u_1, s_1 | … | x_{T−1}, u_{T−1}, s_{T−1} | x_T, s_T]

Constraint vector: [gap_1, obs_0 | gap_2, obs_1 | … | gap_T, obs_{T−1} | obs_T].

When the prediction model differs from the scenario's plant (the default exact arc on the
``course2025`` Euler plant), the executed step is additionally constrained as the plant will
produce it, ‖f_plant(x_0, u_0) − c_j‖ + s_0j ≥ r_j + r_robot + δ_1 (rows obs_0, slacks s_0 in
stage 0): only u_0 is applied before re-planning, so this removes the one-step model mismatch
(up to v·Δ·|ω|Δ/2 = 0.125 m) from the safety margin without changing the prediction model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from torchctrl.cec.config import CECConfig
from torchctrl.model import dynamics, error_state, stage_cost
from torchctrl.scenario import Scenario

__all__ = ["CECNLP", "RawSolve", "SQRT_EPS"]

SQRT_EPS = 1e-9
"""Added under the square root of the obstacle distance, so it stays smooth at the centre."""


@dataclass
class RawSolve:
    """One NLP solver call: the primal/dual vectors and the solver's own verdict."""

    w: np.ndarray
    """Decision vector (see the module docstring)."""
    lam_g: np.ndarray
    """Constraint multipliers."""
    lam_x: np.ndarray
    """Bound multipliers."""
    cost: float
    """Objective value."""
    success: bool
    """The solver reported success (and the result is finite)."""
    return_status: str
    """The solver's status string or code."""
    iterations: int
    """Iterations used."""
    solver: str
    """Which solver produced it."""
    extra: dict[str, Any] = field(default_factory=dict)


class VectorLayout:
    """Named blocks of one flat CasADi vector, in the order they are added.

    Each block's indices follow from the sizes of the blocks before it, so no offset is kept
    by hand. :meth:`index` stacks the occurrences of one name (one per stage): [count, size].
    """

    def __init__(self) -> None:
        self.parts: list[ca.SX] = []
        self.size = 0
        self._index: dict[str, list[np.ndarray]] = {}

    def add(self, name: str, part: ca.SX) -> ca.SX:
        """Append ``part`` (a column) as the next block named ``name``; returns it."""
        n = part.shape[0]
        self._index.setdefault(name, []).append(np.arange(self.size, self.size + n))
        self.parts.append(part)
        self.size += n
        return part

    def index(self, name: str) -> np.ndarray:
        """[count, size] int64 indices of the blocks named ``name`` ([0, 0] if none)."""
        blocks = self._index.get(name)
        return np.stack(blocks) if blocks else np.zeros((0, 0), dtype=np.int64)

    def vector(self) -> ca.SX:
        """The blocks stacked into one column."""
        return ca.vertcat(*self.parts) if self.parts else ca.SX(0, 1)


class CECNLP:
    """The parametric NLP and its solvers, built once.

    Attributes (index arrays into the decision vector ``w`` / constraints ``g``, derived from
    :attr:`w_layout` and :attr:`g_layout`): ``idx_u`` [T, 2], ``idx_x`` [T, 3] (x_1 … x_T),
    ``idx_s`` [T, m] (s_1 … s_T), ``idx_c`` [T, m or 0] (contact slacks), ``idx_s0`` /
    ``idx_c0`` (the executed step's slacks, possibly empty), ``idx_gap`` [T, 3] and
    ``idx_obs`` [T, rows] (stages 1 … T).
    """

    def __init__(self, scenario: Scenario, config: CECConfig) -> None:
        self.scenario = scenario
        self.config = config
        self.horizon = T = config.horizon
        self.plant = config.prediction_plant(scenario.plant)
        self.obstacles = obstacles = scenario.obstacle_array()
        self.n_obstacles = m = obstacles.shape[0]
        self.margins = np.array(config.margins(scenario))
        """[T] back-off δ_k of the planned states x_1 … x_T (:meth:`CECConfig.margins`)."""
        self.keep_out_stages = obstacles[None, :, 2] + scenario.robot_radius + self.margins[:, None]
        """[T, m] keep-out radii r_j + r_robot + δ_k of x_1 … x_T."""
        self.keep_out = self.keep_out_stages[0]
        """[m] keep-out radii of the first planned state (the smallest margin)."""
        contact = np.array(config.contact_margins(scenario))
        self.contact_stages = obstacles[None, :, 2] + scenario.robot_radius + contact[:, None]
        """[T, m] second-tier keep-out radii of x_1 … x_T (:meth:`CECConfig.contact_margins`)."""
        self.contact = config.contact_slack_l1 > 0 or config.contact_slack_l2 > 0
        """The second (contact) tier is on."""
        self.plant_step_constraint = bool(m) and self.plant != scenario.plant
        """x_1 is also constrained as the scenario's plant will produce it (stage-0 slacks)."""
        self.f = self._model(self.plant)
        """CasADi x⁺ = f(x, u) of the prediction model (noise-free)."""
        self.f_plant = self._model(scenario.plant)
        """CasADi x⁺ = f(x, u) of the scenario's plant (noise-free)."""
        self._roll = {n: self.f.mapaccum(n) for n in (1, T)}

        x0, ref = ca.SX.sym("x0", 3), ca.SX.sym("ref", 3 * (T + 1))
        self.w_layout, sym = self._decision_variables(x0)
        self.g_layout = self._constraints(sym)
        for name in ("u", "x", "s", "c", "s0", "c0"):
            setattr(self, f"idx_{name}", self.w_layout.index(name))
        self.idx_s0, self.idx_c0 = self.idx_s0.ravel(), self.idx_c0.ravel()
        self.idx_gap = self.g_layout.index("gap")
        self.idx_obs = self.g_layout.index("obs")
        self.n_w, self.n_g = self.w_layout.size, self.g_layout.size

        w, g, p = self.w_layout.vector(), self.g_layout.vector(), ca.vertcat(x0, ref)
        J = self._objective(sym, ref)
        self.n_p = p.shape[0]
        self._nlp = {"x": w, "p": p, "f": J, "g": g}
        self._bounds()
        m0 = self.idx_s0.size
        mc0, mc = self.idx_c0.size, self.idx_c.shape[1]
        rows = self.idx_obs.shape[1] if m else 0
        self.stage_structure = {
            "N": T,
            "nx": [0] + [3] * T,
            "nu": [2 + m0 + mc0] + [2 + m + mc] * (T - 1) + [m + mc],
            "ng": [m0 + mc0] + [rows] * T,
        }
        self.objective = ca.Function("J", [w, p], [J], ["w", "p"], ["J"])
        """CasADi J(w, p)."""
        self.constraints = ca.Function("g", [w, p], [g], ["w", "p"], ["g"])
        """CasADi g(w, p)."""
        self._solvers: dict[str, ca.Function] = {}
        for name in {config.solver, config.fallback_solver} - {"none"}:
            self._solvers[name] = self._build_solver(name)

    # ------------------------------------------------------------------ construction
    def _model(self, plant: str) -> ca.Function:
        xs, us = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
        out = dynamics(xs, us, self.scenario.dt, plant)
        return ca.Function(f"f_{plant}", [xs, us], [out], ["x", "u"], ["x_next"])

    def _decision_variables(self, x0: ca.SX) -> tuple[VectorLayout, dict[str, list[ca.SX]]]:
        """The decision vector in fatrop's stage order (module docstring) and its symbols.

        ``sym["x"]`` is x_0 … x_T (x_0 the parameter), ``sym["u"]`` u_0 … u_{T−1},
        ``sym["s"]`` / ``sym["c"]`` the back-off / contact slacks s_0 … s_T (s_0 sized 0
        unless the executed step is constrained on the plant).
        """
        T, m = self.horizon, self.n_obstacles
        m0 = m if self.plant_step_constraint else 0
        mc0, mc = (m0, m) if self.contact else (0, 0)
        layout = VectorLayout()
        sym: dict[str, list[ca.SX]] = {"x": [x0], "u": [], "s": [], "c": []}
        for k in range(T + 1):
            if k > 0:
                sym["x"].append(layout.add("x", ca.SX.sym(f"x{k}", 3)))
            if k < T:
                sym["u"].append(layout.add("u", ca.SX.sym(f"u{k}", 2)))
            tag = "0" if k == 0 else ""
            sym["s"].append(layout.add("s" + tag, ca.SX.sym(f"s{k}", m0 if k == 0 else m)))
            sym["c"].append(layout.add("c" + tag, ca.SX.sym(f"c{k}", mc0 if k == 0 else mc)))
        return layout, sym

    def _obstacle_rows(self, k: int, sym: dict[str, list[ca.SX]]) -> list[ca.SX]:
        """Keep-out rows of stage k ≥ 1 (the planned x_k), or k = 0 (the plant's x_1)."""
        X, U, S, C = sym["x"], sym["u"], sym["s"], sym["c"]
        point = X[k] if k > 0 else self.f_plant(X[0], U[0])
        keep_out = self.keep_out_stages[max(k, 1) - 1]

        def distances(px: ca.SX, py: ca.SX) -> list[ca.SX]:
            out = []
            for ox, oy, _ in self.obstacles:
                dx, dy = px - ox, py - oy
                out.append(ca.sqrt(dx * dx + dy * dy + SQRT_EPS))
            return out

        dist = distances(point[0], point[1])
        rows = [d + S[k][j] - float(keep_out[j]) for j, d in enumerate(dist)]
        if self.contact:
            contact = self.contact_stages[max(k, 1) - 1]
            rows += [d + C[k][j] - float(contact[j]) for j, d in enumerate(dist)]
        lookahead = self.config.heading_lookahead
        if k > 0 and lookahead > 0:
            # the point `lookahead` ahead of x_k along its heading must be clear too: the
            # robot cannot stop (v ≥ v_min), so facing the zone needs room to turn away
            ahead = distances(
                X[k][0] + lookahead * ca.cos(X[k][2]), X[k][1] + lookahead * ca.sin(X[k][2])
            )
            rows += [d + S[k][j] - float(keep_out[j]) for j, d in enumerate(ahead)]
        return rows

    def _constraints(self, sym: dict[str, list[ca.SX]]) -> VectorLayout:
        """Gap and keep-out rows in fatrop's stage order (module docstring)."""
        X, U = sym["x"], sym["u"]
        layout = VectorLayout()
        for k in range(self.horizon):
            layout.add("gap", X[k + 1] - self.f(X[k], U[k]))
            if k == 0 and self.plant_step_constraint:
                layout.add("obs0", ca.vertcat(*self._obstacle_rows(0, sym)))
            if k > 0 and self.n_obstacles:
                layout.add("obs", ca.vertcat(*self._obstacle_rows(k, sym)))
        if self.n_obstacles:
            layout.add("obs", ca.vertcat(*self._obstacle_rows(self.horizon, sym)))
        return layout

    def _objective(self, sym: dict[str, list[ca.SX]], ref: ca.SX) -> ca.SX:
        """Σ γ^k L(e_k, u_k) + L_T(e_T) + the slack penalties of both tiers."""
        cfg, T = self.config, self.horizon
        cost = self.scenario.cost
        J: ca.SX = ca.SX(0)
        for k in range(T + 1):
            e = error_state(sym["x"][k], ref[3 * k : 3 * k + 3])
            if k < T:
                J += cfg.discount**k * stage_cost(e, sym["u"][k], cost)
            else:
                J += stage_cost(e, ca.SX.zeros(2), cost)
            s, c = sym["s"][k], sym["c"][k]
            if s.shape[0]:
                J += cfg.slack_l1 * ca.sum1(s) + cfg.slack_l2 * ca.sumsqr(s)
            if c.shape[0]:
                J += cfg.contact_slack_l1 * ca.sum1(c)
                J += cfg.contact_slack_l2 * ca.sumsqr(c)
        return J

    def _bounds(self) -> None:
        """Control bounds on u, s ≥ 0 and c ≥ 0 on the slacks; gaps = 0, keep-out rows ≥ 0."""
        lbw, ubw = np.full(self.n_w, -math.inf), np.full(self.n_w, math.inf)
        lbw[self.idx_u] = self.scenario.control_low
        ubw[self.idx_u] = self.scenario.control_high
        for idx in (self.idx_s, self.idx_c, self.idx_s0, self.idx_c0):
            lbw[idx] = 0.0
        lbg, ubg = np.zeros(self.n_g), np.full(self.n_g, math.inf)
        ubg[self.idx_gap] = 0.0
        self._lbw_np, self._ubw_np = lbw, ubw
        self.lbw, self.ubw = ca.DM(lbw), ca.DM(ubw)
        self.lbg, self.ubg = ca.DM(lbg), ca.DM(ubg)

    # ------------------------------------------------------------------ solvers
    def _build_solver(self, name: str) -> ca.Function:
        cfg = self.config
        primary = name == cfg.solver
        if name == "fatrop":
            opts: dict[str, Any] = {
                "structure_detection": "manual",
                **self.stage_structure,
                "print_time": False,
                "fatrop": {
                    "print_level": cfg.print_level,
                    "tol": cfg.tol if primary else min(cfg.tol, 1e-6),
                    "max_iter": cfg.max_iter if primary else cfg.fallback_max_iter,
                    "mu_init": cfg.mu_init if primary else 1e-1,
                },
            }
        elif name == "ipopt":
            ipopt: dict[str, Any] = {
                "print_level": cfg.print_level,
                "sb": "yes",
                "tol": cfg.tol if primary else min(cfg.tol, 1e-6),
                "max_iter": cfg.max_iter if primary else cfg.fallback_max_iter,
            }
            if cfg.warm_start:
                ipopt.update(
                    {
                        "warm_start_init_point": "yes",
                        "mu_init": cfg.mu_init,
                        "warm_start_bound_push": 1e-6,
                        "warm_start_mult_bound_push": 1e-6,
                    }
                )
            opts = {"print_time": False, "ipopt": ipopt}
        else:  # pragma: no cover - guarded by the config
            raise ValueError(f"solver: unknown {name!r}")
        return ca.nlpsol(f"cec_{name}", name, self._nlp, opts)

    @property
    def solvers(self) -> tuple[str, ...]:
        """Names of the built solvers."""
        return tuple(self._solvers)

    def parameters(self, state: np.ndarray, ref_window: np.ndarray) -> np.ndarray:
        """p = [x_0, r_0 … r_T] from a state [3] and a reference window [T + 1, 3]."""
        state = np.asarray(state, dtype=float).reshape(3)
        ref_window = np.asarray(ref_window, dtype=float)
        if ref_window.shape != (self.horizon + 1, 3):
            raise ValueError(
                f"ref_window: expected shape ({self.horizon + 1}, 3), got {ref_window.shape}"
            )
        return np.concatenate([state, ref_window.ravel()])

    def solve(
        self,
        solver: str,
        p: np.ndarray,
        w0: np.ndarray,
        lam_g0: np.ndarray | None = None,
        lam_x0: np.ndarray | None = None,
    ) -> RawSolve:
        """Call one solver from the guess ``w0`` (and duals where given)."""
        fn = self._solvers[solver]
        args: dict[str, Any] = {
            "x0": w0,
            "p": p,
            "lbx": self.lbw,
            "ubx": self.ubw,
            "lbg": self.lbg,
            "ubg": self.ubg,
        }
        if lam_g0 is not None:
            args["lam_g0"] = lam_g0
        if lam_x0 is not None:
            args["lam_x0"] = lam_x0
        res = fn.call(args)
        stats = fn.stats()
        w = np.asarray(res["x"]).ravel()
        finite = bool(np.all(np.isfinite(w)))
        return RawSolve(
            w=w,
            lam_g=np.asarray(res["lam_g"]).ravel(),
            lam_x=np.asarray(res["lam_x"]).ravel(),
            cost=float(res["f"]),
            success=bool(stats.get("success", False)) and finite,
            return_status=str(stats.get("return_status", "?")),
            iterations=int(stats.get("iter_count", -1)),
            solver=solver,
        )

    # ------------------------------------------------------------------ layout helpers
    def plan_controls(self, w: np.ndarray) -> np.ndarray:
        """u_0 … u_{T−1} from a decision vector: [T, 2]."""
        return w[self.idx_u]

    def plan_states(self, w: np.ndarray, x0: np.ndarray) -> np.ndarray:
        """x_0 … x_T: [T + 1, 3] (x_0 is the parameter)."""
        return np.vstack([np.asarray(x0, dtype=float).reshape(1, 3), w[self.idx_x]])

    def slacks(self, w: np.ndarray) -> np.ndarray:
        """s_1 … s_T: [T, m] (metres of keep-out violation in the plan)."""
        return w[self.idx_s]

    def max_contact_slack(self, w: np.ndarray) -> float:
        """Largest second-tier (contact) slack of the plan, metres (0 when the tier is off)."""
        worst = 0.0
        for idx in (self.idx_c, self.idx_c0):
            if idx.size:
                worst = max(worst, float(w[idx].max()))
        return worst

    def max_slack(self, w: np.ndarray) -> float:
        """Largest slack of the plan, including the executed-step (plant) slacks s_0."""
        if not self.n_obstacles:
            return 0.0
        worst = float(w[self.idx_s].max())
        if self.idx_s0.size:
            worst = max(worst, float(w[self.idx_s0].max()))
        return max(0.0, worst)

    def clearance(self, xy: np.ndarray, stages: bool = False) -> np.ndarray:
        """Distance minus keep-out radius, [..., m] for points [..., 2].

        With ``stages=False`` the radius is the first stage's r_j + r_robot + δ_1; with
        ``stages=True`` ``xy`` must be the plan's x_1 … x_T ([T, 2]) and each row uses its
        own tightened δ_k.
        """
        d = np.linalg.norm(xy[..., None, :] - self.obstacles[:, :2], axis=-1)
        return d - (self.keep_out_stages if stages else self.keep_out)

    def rollout(self, x0: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """States x_1 … x_n of the prediction model (:attr:`f`) under controls [n, 2]: [n, 3]."""
        controls = np.asarray(controls, dtype=float).reshape(-1, 2)
        n = controls.shape[0]
        if n not in self._roll:
            self._roll[n] = self.f.mapaccum(n)
        out = self._roll[n](np.asarray(x0, dtype=float).reshape(3), controls.T)
        return np.asarray(out).T.reshape(n, 3)

    def assemble(self, x0: np.ndarray, controls: np.ndarray, states: np.ndarray) -> np.ndarray:
        """A decision vector from controls [T, 2] and states x_1 … x_T [T, 3]; slacks are set
        to the keep-out violation of those states (so the guess is feasible)."""
        w = np.zeros(self.n_w)
        w[self.idx_u] = np.clip(controls, self._lbw_np[self.idx_u], self._ubw_np[self.idx_u])
        w[self.idx_x] = states
        if self.n_obstacles:
            w[self.idx_s] = np.maximum(0.0, -self.clearance(states[:, :2], stages=True)) + 1e-3
        if self.idx_c.size:
            d = np.linalg.norm(states[:, None, :2] - self.obstacles[:, :2], axis=-1)
            w[self.idx_c] = np.maximum(0.0, self.contact_stages - d) + 1e-3
        if self.idx_s0.size:
            x1 = np.asarray(self.f_plant(np.asarray(x0, float).reshape(3), w[self.idx_u[0]]))
            x1 = x1.reshape(1, 3)
            w[self.idx_s0] = np.maximum(0.0, -self.clearance(x1[:, :2])[0]) + 1e-3
            if self.idx_c0.size:
                d0 = np.linalg.norm(x1[:, None, :2] - self.obstacles[:, :2], axis=-1)[0]
                w[self.idx_c0] = np.maximum(0.0, self.contact_stages[0] - d0) + 1e-3
        return w
