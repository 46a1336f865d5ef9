"""The CEC's nonlinear program, built once per (scenario, configuration).

Multiple shooting in world coordinates, horizon T, noise replaced by its mean (zero)::

    min   Σ_{k=0}^{T−1} γ^k L(e_k, u_k) + L_T(e_T) + Σ_{k=1}^{T} Σ_j (ρ₁ s_kj + ρ₂ s_kj²)
    over  u_0 … u_{T−1} ∈ [v_min, v_max] × [ω_min, ω_max],  x_1 … x_T,  s_kj ≥ 0
    s.t.  x_{k+1} = f(x_k, u_k)                      (k = 0 … T−1, x_0 = the parameter)
          ‖p_k − c_j‖ + s_kj ≥ r_j + r_robot + δ_k   (k = 1 … T, every obstacle j)

with e_k = error_state(x_k, r_{τ+k}), L the stage cost (L_T without the control term), f =
:func:`torchctrl.model.dynamics`, δ_k of :meth:`CECConfig.margins`; a contact tier repeats the
rows at :meth:`CECConfig.contact_margins` with slacks c. p = [x_0, r_τ … r_{τ+T}]; w = [u_0, s_0,
c_0 | x_1, u_1, s_1, c_1 | … | x_T, s_T, c_T] (fatrop's stage order); g = [gap_1, obs_0 | gap_2,
obs_1 | … | obs_T]. If the prediction model is not the plant, obs_0 is ‖f_plant(x_0, u_0) − c_j‖
+ s_0j ≥ r_j + r_robot + δ_1, the executed step (else s_0, c_0, obs_0 are empty).
"""

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from torchctrl.cec.config import CECConfig
from torchctrl.model import dynamics, error_state, stage_cost
from torchctrl.scenario import Scenario

SQRT_EPS = 1e-9  # under the square root of the obstacle distance: smooth at the centre
Duals = np.ndarray | None  # multipliers to warm-start a solve with (None: the solver's own)


@dataclass
class RawSolve:
    """One solver call: w, multipliers of g and of the bounds, objective, success, status, …"""

    w: np.ndarray
    lam_g: np.ndarray
    lam_x: np.ndarray
    cost: float
    success: bool
    return_status: str
    iterations: int
    solver: str


class VectorLayout:
    """Named blocks of one CasADi column in the order added; :meth:`index`: [count, size]."""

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


class CECNLP:
    """The parametric NLP and its solvers, built once. Indices into w / g: ``idx_u`` [T, 2],
    ``idx_x`` [T, 3], ``idx_s`` / ``idx_c`` [T, m or 0], ``idx_s0`` / ``idx_c0``, ``idx_gap``
    [T, 3], ``idx_obs`` [T, rows]; ``margins`` [T] = δ_k; radii ``keep_out_stages`` /
    ``contact_stages`` [T, m] (``keep_out``: stage 1's); ``f`` / ``f_plant``: x⁺ = f(x, u)."""

    def __init__(self, scenario: Scenario, config: CECConfig) -> None:
        self.scenario, self.config = scenario, config
        self.horizon = T = config.horizon
        self.plant = config.prediction_plant(scenario.plant)
        self.obstacles = obstacles = scenario.obstacle_array()
        self.n_obstacles = m = obstacles.shape[0]
        radii = obstacles[None, :, 2] + scenario.robot_radius
        self.margins = np.array(config.margins(scenario))
        self.keep_out_stages = radii + self.margins[:, None]
        self.keep_out = self.keep_out_stages[0]
        self.contact_stages = radii + np.array(config.contact_margins(scenario))[:, None]
        self.contact = config.contact_slack_l1 > 0 or config.contact_slack_l2 > 0
        self.plant_step_constraint = bool(m) and self.plant != scenario.plant
        self.f, self.f_plant = self._model(self.plant), self._model(scenario.plant)
        self._roll = {n: self.f.mapaccum(n) for n in (1, T)}
        self._track: dict[int, ca.Function] = {}  # tracked_rollout's maps, by length
        x0, ref = ca.SX.sym("x0", 3), ca.SX.sym("ref", 3 * (T + 1))
        w_layout, sym = self._decision_variables(x0)
        g_layout = self._constraints(sym)
        for name in ("u", "x", "s", "c", "s0", "c0"):
            setattr(self, f"idx_{name}", w_layout.index(name))
        self.idx_s0, self.idx_c0 = self.idx_s0.ravel(), self.idx_c0.ravel()
        self.idx_gap, self.idx_obs = g_layout.index("gap"), g_layout.index("obs")
        self.n_w, self.n_g = w_layout.size, g_layout.size
        w, g, p = ca.vertcat(*w_layout.parts), ca.vertcat(*g_layout.parts), ca.vertcat(x0, ref)
        self._nlp = {"x": w, "p": p, "f": self._objective(sym, ref), "g": g}
        self.constraints = ca.Function("g", [w, p], [g], ["w", "p"], ["g"])
        """CasADi g(w, p)."""
        self._bounds()
        m0, mc0, mc = self.idx_s0.size, self.idx_c0.size, self.idx_c.shape[1]
        nu = [2 + m0 + mc0] + [2 + m + mc] * (T - 1) + [m + mc]
        ng = [m0 + mc0] + [self.idx_obs.shape[1] if m else 0] * T
        self.stage_structure: dict[str, Any] = {"N": T, "nx": [0] + [3] * T, "nu": nu, "ng": ng}
        names = {config.solver, config.fallback_solver} - {"none"}
        self._solvers: dict[str, ca.Function] = {name: self._build_solver(name) for name in names}

    def _model(self, plant: str) -> ca.Function:
        xs, us = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
        out = dynamics(xs, us, self.scenario.dt, plant)
        return ca.Function(f"f_{plant}", [xs, us], [out], ["x", "u"], ["x_next"])

    def _decision_variables(self, x0: ca.SX) -> tuple[VectorLayout, dict[str, list[ca.SX]]]:
        """w in stage order and its symbols x_0 … x_T, u_0 … u_{T−1}, slacks s, c (stages 0 … T)."""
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
            # the point `lookahead` ahead of x_k must be clear too (room to turn away)
            px, py = X[k][0] + lookahead * ca.cos(X[k][2]), X[k][1] + lookahead * ca.sin(X[k][2])
            rows += [d + S[k][j] - float(keep_out[j]) for j, d in enumerate(distances(px, py))]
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
        cfg, T, cost = self.config, self.horizon, self.scenario.cost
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
        ubg = np.full(self.n_g, math.inf)
        ubg[self.idx_gap] = 0.0
        self._box = {"lbx": ca.DM(lbw), "ubx": ca.DM(ubw)}
        self._box.update(lbg=ca.DM(np.zeros(self.n_g)), ubg=ca.DM(ubg))

    def _build_solver(self, name: str) -> ca.Function:
        """fatrop (given the stage structure) or IPOPT; fallbacks: tol ≤ 1e-6, fatrop μ₀ = 0.1."""
        cfg = self.config
        primary = name == cfg.solver
        tol = cfg.tol if primary else min(cfg.tol, 1e-6)
        max_iter = cfg.max_iter if primary else cfg.fallback_max_iter
        options: dict[str, Any] = {"print_level": cfg.print_level, "tol": tol, "max_iter": max_iter}
        if name == "fatrop":
            options["mu_init"] = cfg.mu_init if primary else 1e-1
            opts = {"structure_detection": "manual", **self.stage_structure, "fatrop": options}
        else:
            options["sb"] = "yes"
            if cfg.warm_start:
                options.update(warm_start_init_point="yes", mu_init=cfg.mu_init)
                options.update(warm_start_bound_push=1e-6, warm_start_mult_bound_push=1e-6)
            opts = {"ipopt": options}
        return ca.nlpsol(f"cec_{name}", name, self._nlp, {"print_time": False, **opts})

    def parameters(self, state: np.ndarray, ref_window: np.ndarray) -> np.ndarray:
        """p = [x_0, r_0 … r_T] from a state [3] and a reference window [T + 1, 3]."""
        state = np.asarray(state, dtype=float).reshape(3)
        ref_window, shape = np.asarray(ref_window, dtype=float), (self.horizon + 1, 3)
        if ref_window.shape != shape:
            raise ValueError(f"ref_window: expected shape {shape}, got {ref_window.shape}")
        return np.concatenate([state, ref_window.ravel()])

    def solve(
        self, solver: str, p: np.ndarray, w0: np.ndarray, lam_g0: Duals = None, lam_x0: Duals = None
    ) -> RawSolve:
        """Call one solver from the guess ``w0`` (and duals where given)."""
        fn = self._solvers[solver]
        duals = {"lam_g0": lam_g0, "lam_x0": lam_x0}
        args: dict[str, Any] = {key: lam for key, lam in duals.items() if lam is not None}
        res = fn.call(dict(args, x0=w0, p=p, **self._box))
        stats = fn.stats()
        w, lam_g, lam_x = (np.asarray(res[key]).ravel() for key in ("x", "lam_g", "lam_x"))
        success = bool(stats.get("success", False)) and bool(np.all(np.isfinite(w)))
        status, iterations = str(stats.get("return_status", "?")), int(stats.get("iter_count", -1))
        return RawSolve(w, lam_g, lam_x, float(res["f"]), success, status, iterations, solver)

    def max_contact_slack(self, w: np.ndarray) -> float:
        """Largest second-tier (contact) slack of the plan, metres (0 when the tier is off)."""
        return max([0.0] + [float(w[idx].max()) for idx in (self.idx_c, self.idx_c0) if idx.size])

    def max_slack(self, w: np.ndarray) -> float:
        """Largest slack of the plan, including the executed-step (plant) slacks s_0."""
        return max([0.0] + [float(w[idx].max()) for idx in (self.idx_s, self.idx_s0) if idx.size])

    def clearance(self, xy: np.ndarray, stages: bool = False) -> np.ndarray:
        """Distance minus keep-out radius, [..., m] for points [..., 2]: the first stage's
        radius, or with ``stages=True`` (``xy`` = the plan's x_1 … x_T, [T, 2]) each row's own."""
        return self._distance(xy) - (self.keep_out_stages if stages else self.keep_out)

    def _distance(self, xy: np.ndarray) -> np.ndarray:
        """‖p − c_j‖: [..., m] for points [..., 2]."""
        return np.linalg.norm(xy[..., None, :] - self.obstacles[:, :2], axis=-1)

    def rollout(self, x0: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """States x_1 … x_n of the prediction model (:attr:`f`) under controls [n, 2]: [n, 3]."""
        controls = np.asarray(controls, dtype=float).reshape(-1, 2)
        n = controls.shape[0]
        if n not in self._roll:
            self._roll[n] = self.f.mapaccum(n)
        out = self._roll[n](np.asarray(x0, dtype=float).reshape(3), controls.T)
        return np.asarray(out).T.reshape(n, 3)

    def tracked_rollout(
        self, x0: np.ndarray, targets: np.ndarray, feed_forward: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Track the states ``targets`` [n, 3] with the controls ``feed_forward`` [n, 2] from
        x0 [3] under the prediction model: (controls u_0 … u_{n−1} [n, 2], states x_1 … x_n
        [n, 3]), u_j = clip(ū_j + (e_x/Δ, (e_θ + e_y/ℓ)/Δ)) with (e_x, e_y, e_θ) = x̄_j − x_j in
        the robot's frame (e_θ wrapped) and ℓ = v_max·Δ; one CasADi call for the n steps."""
        targets = np.asarray(targets, dtype=float).reshape(-1, 3)
        n = targets.shape[0]
        if n not in self._track:
            self._track[n] = self._tracking_step().mapaccum(n)
        states, controls = self._track[n](
            np.asarray(x0, dtype=float).reshape(3), targets.T, np.asarray(feed_forward).T
        )
        return np.asarray(controls).T.reshape(n, 2), np.asarray(states).T.reshape(n, 3)

    def _tracking_step(self) -> ca.Function:
        """(x, x̄, ū) ↦ (f(x, u), u), u the tracking law of :meth:`tracked_rollout`."""
        x, target, feed = ca.SX.sym("x", 3), ca.SX.sym("target", 3), ca.SX.sym("feed", 2)
        dt, low, high = self.scenario.dt, self.scenario.control_low, self.scenario.control_high
        step_length = self.scenario.v_bounds[1] * dt
        dx, dy, dth = target[0] - x[0], target[1] - x[1], target[2] - x[2]
        c, s = ca.cos(x[2]), ca.sin(x[2])
        e_x, e_y = c * dx + s * dy, c * dy - s * dx
        turn = (ca.atan2(ca.sin(dth), ca.cos(dth)) + e_y / step_length) / dt
        raw = (feed[0] + e_x / dt, feed[1] + turn)
        clipped = zip(raw, low, high, strict=True)
        u = ca.vertcat(*(ca.fmin(ca.fmax(r, lo), hi) for r, lo, hi in clipped))
        return ca.Function("track", [x, target, feed], [self.f(x, u), u])

    def assemble(self, x0: np.ndarray, controls: np.ndarray, states: np.ndarray) -> np.ndarray:
        """w of controls [T, 2] and states x_1 … x_T [T, 3], slacks max(0, r − distance) + 1 mm."""
        w = np.zeros(self.n_w)
        w[self.idx_u] = np.clip(controls, self.scenario.control_low, self.scenario.control_high)
        w[self.idx_x] = states
        xy = states[:, :2]
        blocks = [(self.idx_s, xy, self.keep_out_stages), (self.idx_c, xy, self.contact_stages)]
        if self.idx_s0.size:  # the plant's x_1
            x1 = self.f_plant(np.asarray(x0, float).reshape(3), w[self.idx_u[0]])
            xy1 = np.asarray(x1)[:2, 0]
            blocks.append((self.idx_s0, xy1, self.keep_out))
            blocks.append((self.idx_c0, xy1, self.contact_stages[0]))
        for idx, xy, radii in blocks:
            if idx.size:
                w[idx] = np.maximum(0.0, radii - self._distance(xy)) + 1e-3
        return w
