"""The CEC's nonlinear program, built once per (scenario, configuration).

Multiple shooting in world coordinates, horizon T, noise replaced by its mean (zero)::

    min   Σ_{k=0}^{T−1} γ^k L(e_k, u_k) + L_T(e_T) + Σ_{k=1}^{T} Σ_j (ρ₁ s_kj + ρ₂ s_kj²)
    over  u_0 … u_{T−1} ∈ [v_min, v_max] × [ω_min, ω_max],  x_1 … x_T,  s_kj ≥ 0
    s.t.  x_{k+1} = f(x_k, u_k)                      (k = 0 … T−1, x_0 = the parameter)
          ‖p_k − c_j‖ + s_kj ≥ r_j + r_robot + δ_k   (k = 1 … T, every obstacle j)

with e_k = error_state(x_k, r_{τ+k}), L the scenario's stage cost
p̃ᵀQp̃ + q(1 − cos θ̃)² + uᵀRu, L_T the same without the control term, f =
:func:`torchctrl.model.dynamics` called on CasADi symbols (the simulator's model, never a
second copy), δ_k the back-off margin (optionally growing along the horizon: constraint
tightening) and s the penalised slacks. The fixed initial stage x_0 is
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


class CECNLP:
    """The parametric NLP and its solvers, built once.

    Attributes (index arrays into the decision vector ``w`` / constraints ``g``):
        ``idx_u`` [T, 2], ``idx_x`` [T, 3] (x_1 … x_T), ``idx_s`` [T, m] (s_1 … s_T).
    """

    def __init__(self, scenario: Scenario, config: CECConfig) -> None:
        self.scenario = scenario
        self.config = config
        self.horizon = T = config.horizon
        self.plant = config.prediction_plant(scenario.plant)
        obstacles = scenario.obstacle_array()
        self.n_obstacles = m = obstacles.shape[0]
        self.margins = np.array(config.margins())
        """[T] back-off δ_k of the planned states x_1 … x_T."""
        self.keep_out_stages = obstacles[None, :, 2] + scenario.robot_radius + self.margins[:, None]
        """[T, m] keep-out radii r_j + r_robot + δ_k of x_1 … x_T."""
        self.keep_out = self.keep_out_stages[0]
        """[m] keep-out radii of the first planned state (the smallest margin)."""
        self.obstacles = obstacles

        # --- the dynamics, from the one model -----------------------------------------
        xs, us = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
        self.f = ca.Function(
            "f", [xs, us], [dynamics(xs, us, scenario.dt, self.plant)], ["x", "u"], ["x_next"]
        )
        """CasADi x⁺ = f(x, u) of the prediction model (noise-free)."""
        self._roll = {n: self.f.mapaccum(n) for n in (1, T)}

        # --- variables ------------------------------------------------------------------
        x0 = ca.SX.sym("x0", 3)
        ref = ca.SX.sym("ref", 3 * (T + 1))
        X = [x0] + [ca.SX.sym(f"x{k}", 3) for k in range(1, T + 1)]
        U = [ca.SX.sym(f"u{k}", 2) for k in range(T)]
        # The executed step runs on the scenario's plant: when the prediction model differs
        # (the exact arc on the Euler plant), x_1 is also constrained as the plant will
        # produce it (up to noise), with its own slacks s_0 in stage 0.
        self.plant_step_constraint = bool(m) and self.plant != scenario.plant
        m0 = m if self.plant_step_constraint else 0
        S = [ca.SX.sym("s0", m0)] + [ca.SX.sym(f"s{k}", m) for k in range(1, T + 1)]
        # second tier: slacks c_k of the actual contact radius r_j + r_robot + contact margin,
        # penalised far more, so a plan that must break the margin still avoids contact
        contact = config.contact_slack_l1 > 0 or config.contact_slack_l2 > 0
        mc0, mc = (m0, m) if contact else (0, 0)
        C = [ca.SX.sym("c0", mc0)] + [ca.SX.sym(f"c{k}", mc) for k in range(1, T + 1)]
        self.contact_radius = obstacles[:, 2] + scenario.robot_radius + config.contact_margin
        """[m] r_j + r_robot + contact margin (the second-tier keep-out)."""
        self.f_plant = ca.Function(
            "f_plant",
            [xs, us],
            [dynamics(xs, us, scenario.dt, scenario.plant)],
            ["x", "u"],
            ["x_next"],
        )
        """CasADi x⁺ = f(x, u) of the scenario's plant (noise-free)."""
        w_parts: list[ca.SX] = []
        lbw: list[float] = []
        ubw: list[float] = []
        idx_u, idx_x, idx_s, idx_c = [], [], [], []
        pos = 0

        def add(var: ca.SX, lo: list[float], hi: list[float]) -> list[int]:
            nonlocal pos
            w_parts.append(var)
            lbw.extend(lo)
            ubw.extend(hi)
            n = var.shape[0]
            out = list(range(pos, pos + n))
            pos += n
            return out

        low, high = list(scenario.control_low), list(scenario.control_high)
        for k in range(T + 1):
            if k > 0:
                idx_x.append(add(X[k], [-math.inf] * 3, [math.inf] * 3))
            if k < T:
                idx_u.append(add(U[k], low, high))
            if k == 0:
                idx_s0 = add(S[0], [0.0] * m0, [math.inf] * m0) if m0 else []
                idx_c0 = add(C[0], [0.0] * mc0, [math.inf] * mc0) if mc0 else []
            if k > 0:
                idx_s.append(add(S[k], [0.0] * m, [math.inf] * m) if m else [])
                idx_c.append(add(C[k], [0.0] * mc, [math.inf] * mc) if mc else [])
        self.idx_u = np.array(idx_u, dtype=np.int64).reshape(T, 2)
        self.idx_x = np.array(idx_x, dtype=np.int64).reshape(T, 3)
        self.idx_s = np.array(idx_s, dtype=np.int64).reshape(T, m)
        self.idx_s0 = np.array(idx_s0, dtype=np.int64).reshape(m0)
        self.idx_c = np.array(idx_c, dtype=np.int64).reshape(T, mc)
        self.idx_c0 = np.array(idx_c0, dtype=np.int64).reshape(mc0)
        self.n_w = pos

        # --- constraints, in fatrop's stage order ---------------------------------------
        def obstacle_rows(k: int) -> list[ca.SX]:
            # k ≥ 1: the planned x_k; k = 0: the plant's x_1 = f_plant(x_0, u_0)
            point = X[k] if k > 0 else self.f_plant(X[0], U[0])
            stage = max(k, 1) - 1
            rows = []
            for j, (ox, oy, _) in enumerate(obstacles):
                dx, dy = point[0] - ox, point[1] - oy
                dist = ca.sqrt(dx * dx + dy * dy + SQRT_EPS)
                rows.append(dist + S[k][j] - float(self.keep_out_stages[stage, j]))
            if contact:
                for j, (ox, oy, _) in enumerate(obstacles):
                    dx, dy = point[0] - ox, point[1] - oy
                    dist = ca.sqrt(dx * dx + dy * dy + SQRT_EPS)
                    rows.append(dist + C[k][j] - float(self.contact_radius[j]))
            if k > 0 and lookahead > 0:
                # the point `lookahead` ahead of x_k along its heading must be clear too: the
                # robot cannot stop (v ≥ v_min), so facing the zone needs room to turn away
                ax = X[k][0] + lookahead * ca.cos(X[k][2])
                ay = X[k][1] + lookahead * ca.sin(X[k][2])
                for j, (ox, oy, _) in enumerate(obstacles):
                    dx, dy = ax - ox, ay - oy
                    dist = ca.sqrt(dx * dx + dy * dy + SQRT_EPS)
                    rows.append(dist + S[k][j] - float(self.keep_out_stages[stage, j]))
            return rows

        lookahead = config.heading_lookahead
        rows_per_stage = m * (1 + (lookahead > 0)) + mc
        g_parts: list[ca.SX] = []
        lbg: list[float] = []
        ubg: list[float] = []
        idx_gap, idx_obs = [], []
        gpos = 0

        def add_g(rows: list[ca.SX], lo: float, hi: float) -> list[int]:
            nonlocal gpos
            g_parts.extend(rows)
            lbg.extend([lo] * len(rows))
            ubg.extend([hi] * len(rows))
            out = list(range(gpos, gpos + len(rows)))
            gpos += len(rows)
            return out

        for k in range(T):
            gap = X[k + 1] - self.f(X[k], U[k])
            idx_gap.append(add_g([gap[i] for i in range(3)], 0.0, 0.0))
            if k == 0 and m0:
                self.idx_obs0 = np.array(add_g(obstacle_rows(0), 0.0, math.inf), dtype=np.int64)
            if k > 0 and m:
                idx_obs.append(add_g(obstacle_rows(k), 0.0, math.inf))
        if m:
            idx_obs.append(add_g(obstacle_rows(T), 0.0, math.inf))
        self.idx_gap = np.array(idx_gap, dtype=np.int64).reshape(T, 3)
        self.idx_obs = np.array(idx_obs, dtype=np.int64).reshape(T if m else 0, rows_per_stage)
        self.n_g = gpos

        # --- objective ------------------------------------------------------------------
        cost = scenario.cost
        J: ca.SX = ca.SX(0)
        zero_u = ca.SX.zeros(2)
        for k in range(T + 1):
            e = error_state(X[k], ref[3 * k : 3 * k + 3])
            if k < T:
                J += config.discount**k * stage_cost(e, U[k], cost)
            else:
                J += stage_cost(e, zero_u, cost)
            if (k > 0 and m) or (k == 0 and m0):
                J += config.slack_l1 * ca.sum1(S[k]) + config.slack_l2 * ca.sumsqr(S[k])
                if contact:
                    J += config.contact_slack_l1 * ca.sum1(C[k])
                    J += config.contact_slack_l2 * ca.sumsqr(C[k])

        w = ca.vertcat(*w_parts)
        g = ca.vertcat(*g_parts) if g_parts else ca.SX(0, 1)
        p = ca.vertcat(x0, ref)
        self.n_p = p.shape[0]
        self._nlp = {"x": w, "p": p, "f": J, "g": g}
        self.lbw = ca.DM(lbw)
        self.ubw = ca.DM(ubw)
        self.lbg = ca.DM(lbg)
        self.ubg = ca.DM(ubg)
        self._lbw_np = np.array(lbw)
        self._ubw_np = np.array(ubw)
        self.stage_structure = {
            "N": T,
            "nx": [0] + [3] * T,
            "nu": [2 + m0 + mc0] + [2 + m + mc] * (T - 1) + [m + mc],
            "ng": [m0 + mc0] + [rows_per_stage] * T,
        }
        self.objective = ca.Function("J", [w, p], [J], ["w", "p"], ["J"])
        """CasADi J(w, p)."""
        self.constraints = ca.Function("g", [w, p], [g], ["w", "p"], ["g"])
        """CasADi g(w, p)."""

        self._solvers: dict[str, ca.Function] = {}
        for name in {config.solver, config.fallback_solver} - {"none"}:
            self._solvers[name] = self._build_solver(name)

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
            w[self.idx_c] = np.maximum(0.0, self.contact_radius - d) + 1e-3
        if self.idx_s0.size:
            x1 = np.asarray(self.f_plant(np.asarray(x0, float).reshape(3), w[self.idx_u[0]]))
            x1 = x1.reshape(1, 3)
            w[self.idx_s0] = np.maximum(0.0, -self.clearance(x1[:, :2])[0]) + 1e-3
            if self.idx_c0.size:
                d0 = np.linalg.norm(x1[:, None, :2] - self.obstacles[:, :2], axis=-1)[0]
                w[self.idx_c0] = np.maximum(0.0, self.contact_radius - d0) + 1e-3
        return w
