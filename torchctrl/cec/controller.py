"""The receding-horizon CEC: one warm-started NLP solve per step, with checked fallbacks.

Each step solves from the previous plan shifted one stage (duals too for IPOPT), or cold from
the reference feed-forward; on failure the fallback solver, then the shifted previous plan, then
a safe control (v_min, turning towards α). The multi-start also solves from the cold guess and
hard turns at v_min (a local solve keeps its guess's side of an obstacle, and a warm-start chain
can stay on the worse side; ``multi_start = "cold"`` also solves the cold guess whenever the
plan's cost rose by more than the switch margin since the previous step, as one falling behind
an obstacle does). The guide (``CECConfig.guide``) adds global guesses from the noise-free
full-episode optimum (``CECConfig.guide_starts``): its controls from step k on rolled out from
the state, and its states from step k on tracked from the state.
"""

import dataclasses
import functools
import math
import time
import warnings
from collections import Counter
from dataclasses import dataclass
from typing import Literal, TypeAlias, get_args

import numpy as np
import torch

from torchctrl.cec.config import CECConfig
from torchctrl.cec.nlp import CECNLP, RawSolve
from torchctrl.model import wrap_angle
from torchctrl.scenario import Scenario

Guide: TypeAlias = tuple[np.ndarray, np.ndarray] | None  # a guide's (states, controls), or none
SLACK_RESTART = 1e-3  # metres of contact slack in a plan that trigger the multi-start

Status = Literal["ok", "ok_fallback_solver", "shifted_plan", "safe_control"]
STATUSES: tuple[Status, ...] = get_args(Status)
"""Solve outcomes, best first; only the first two (a solver converged) are NLP optima."""
WarmStart: TypeAlias = "Literal['previous', 'cold'] | CECSolution"


def _shift(rows: np.ndarray) -> np.ndarray:
    """One stage on: rows 1 … n−1, then the last row again."""
    return np.vstack([rows[1:], rows[-1:]])


def _shift_duals(lam: np.ndarray, *blocks: np.ndarray) -> np.ndarray:
    """A copy of the multipliers ``lam`` with each block [stages, size] moved one stage on."""
    out = lam.copy()
    for idx in blocks:
        out[idx[:-1].ravel()] = lam[idx[1:].ravel()]
    return out


@dataclass(frozen=True)
class CECSolution:
    """One CEC step (float64): ``u`` [2], ``plan_u`` [T, 2], ``plan_x`` [T + 1, 3] (x_0: the state),
    ``status``, ``solver``, times (ms), ``cost`` (NaN: none converged), ``max_slack`` (m), …"""

    u: np.ndarray
    plan_u: np.ndarray
    plan_x: np.ndarray
    k: int
    status: Status
    solver: str
    return_status: str
    iterations: int
    solve_ms: float
    cpu_ms: float
    cost: float
    max_slack: float
    initial_clearance: float
    warm: bool
    restarted: bool = False

    @property
    def success(self) -> bool:
        """An NLP solver converged (primary or fallback)."""
        return self.status in ("ok", "ok_fallback_solver")

    @property
    def constraint_violation(self) -> float:
        """max(0, max slack, −initial clearance): metres the plan or the state is inside."""
        return max(0.0, self.max_slack, -self.initial_clearance)


class CECController:
    """One robot's CEC: compiles the NLP (or shares ``nlp``: :meth:`clone`), solves each step."""

    def __init__(
        self,
        scenario: Scenario,
        config: CECConfig | None = None,
        nlp: CECNLP | None = None,
        guide: Guide = None,
    ) -> None:
        self.scenario, self.config = scenario, config or CECConfig()
        if nlp is not None and (nlp.scenario != scenario or nlp.config != self.config):
            raise ValueError("nlp: built for another scenario or configuration")
        self.nlp = nlp if nlp is not None else CECNLP(scenario, self.config)
        self.guide_mode = self.config.guide_mode(scenario)
        if guide is None and nlp is None and self.guide_mode != "off":
            guide = cec_guide(scenario, self.config)
        # the noise-free optimum's states [T_episode + 1, 3] and controls [T_episode, 2], or None
        self.guide_states, self.guide = (None, None) if guide is None else guide
        self.guide_starts = "off"  # the guesses the guide gives (CECConfig.guide_starts_mode)
        if self.guide_states is not None:
            self.guide_starts = self.config.guide_starts_mode(scenario, self.guide_states[:, :2])
        self.horizon = self.config.horizon
        self._ref = scenario.reference_table()
        self._low, self._high = np.array(scenario.control_low), np.array(scenario.control_high)
        self.counts: Counter[str] = Counter()  # solves per status since construction
        self.restarts: Counter[str] = Counter()  # multi-starts "triggered" and "improved"
        self.reset()

    def clone(self) -> "CECController":
        """A fresh controller (cold, zero counters) sharing this one's compiled NLP."""
        guide = None if self.guide is None else (self.guide_states, self.guide)
        return CECController(self.scenario, self.config, nlp=self.nlp, guide=guide)

    def reset(self) -> None:
        """Forget the warm start (the next solve starts cold). Counters are kept."""
        self._last: CECSolution | None = None
        self._last_raw: RawSolve | None = None
        self._shift_age = 0
        self._first_cost = (-2, math.nan)  # (k, cost) of the last warm-started solve

    def reference_window(self, k: int) -> np.ndarray:
        """r_k … r_{k+T}: [T + 1, 3] (rx, ry, α), indices mod the period."""
        return self._ref[(int(k) + np.arange(self.horizon + 1)) % self.scenario.period_steps]

    def solve(self, state: np.ndarray, k: int, warm_start: WarmStart = "previous") -> CECSolution:
        """The step at ``state`` [3] (x, y, θ) and step ``k`` from ``warm_start``: ``"previous"``
        (the last solution, if for k − 1), ``"cold"`` or a :class:`CECSolution` for k − 1 or k."""
        start, cpu_start = time.perf_counter(), time.thread_time()
        state = np.asarray(state, dtype=float).reshape(-1)
        if state.shape != (3,) or not np.all(np.isfinite(state)):
            raise ValueError(f"state: expected 3 finite values (x, y, θ), got {state!r}")
        k, nlp = int(k), self.nlp
        p = nlp.parameters(state, self.reference_window(k))
        w0, lam_g0, lam_x0, warm = self._guess(state, k, warm_start)
        cfg, iterations, raw = self.config, 0, None
        status: Status = "safe_control"
        for name in (s for s in dict.fromkeys((cfg.solver, cfg.fallback_solver)) if s != "none"):
            duals = (lam_g0, lam_x0) if name == "ipopt" and cfg.warm_start else (None, None)
            raw = nlp.solve(name, p, w0, *duals)  # the primary, then the fallback solver
            iterations += max(raw.iterations, 0)
            if raw.success:
                status = "ok" if name == cfg.solver else "ok_fallback_solver"
                break
        raw, status, more, restarted = self._multi_start(state, k, p, raw, status)
        if self.guide_mode == "every_step" and self.guide is not None and not restarted:
            raw, status, extra = self._guided(state, k, p, raw, status)
            more += extra
        if raw is not None and raw.success:
            plan_u = np.clip(raw.w[nlp.idx_u], self._low, self._high)
            plan_x = np.vstack([state[None], raw.w[nlp.idx_x]])
            max_slack, cost, solver = nlp.max_slack(raw.w), raw.cost, raw.solver
            self._last_raw, self._shift_age = raw, 0
        else:
            status, plan_u = self._fallback_plan(state, k)
            plan_x = np.vstack([state[None], nlp.rollout(state, plan_u)])
            max_slack = 0.0
            if nlp.n_obstacles:
                max_slack = float(max(0.0, -nlp.clearance(plan_x[1:, :2], stages=True).min()))
            cost, solver, self._last_raw = math.nan, "none", None
        init_clear = float(nlp.clearance(state[None, :2]).min()) if nlp.n_obstacles else math.inf
        ms = ((time.perf_counter() - start) * 1e3, (time.thread_time() - cpu_start) * 1e3)
        ret = raw.return_status if raw is not None else "none"
        head = (plan_u[0].copy(), plan_u, plan_x, k, status, solver, ret, iterations + more)
        self._last = CECSolution(*head, *ms, cost, max_slack, init_clear, warm, restarted)
        self.counts[status] += 1
        return self._last

    def _multi_start(
        self, state: np.ndarray, k: int, p: np.ndarray, raw: RawSolve | None, status: Status
    ) -> tuple[RawSolve | None, Status, int, bool]:
        """(result, status, iterations, ran?) after the multi-start, if the config runs it."""
        cfg, nlp = self.config, self.nlp
        mode, first = cfg.multi_start, raw if raw is not None and raw.success else None
        contact_free = first is not None and nlp.max_contact_slack(first.w) <= SLACK_RESTART
        if mode == "off" or not nlp.n_obstacles or (mode == "contact" and contact_free):
            return raw, status, 0, False
        if mode == "cold" and contact_free:  # a plan falling behind gets dearer at every step
            prev, self._first_cost = self._first_cost, (k, first.cost)  # type: ignore[union-attr]
            if prev[0] == k - 1 and first.cost <= (1 + cfg.switch_margin) * prev[1]:  # type: ignore[union-attr]
                return raw, status, 0, False
        guesses = [self._cold_guess(state, k), *self._guide_guesses(state, k)]
        if mode == "always" or not contact_free:
            turns = [np.tile([self._low[0], w], (self.horizon, 1)) for w in self.scenario.w_bounds]
            guesses += [self._rolled_out(state, u) for u in turns]
            self.restarts["triggered"] += 1
        iterations, best = 0, first
        for guess in guesses:
            result = nlp.solve(cfg.solver, p, guess)
            iterations += max(result.iterations, 0)
            if not result.success or (best is not None and result.cost >= best.cost):
                continue
            if first is not None and result.cost > (1 - cfg.switch_margin) * first.cost:
                continue
            best = result
        if best is None:
            return raw, status, iterations, True
        if best is not first:
            self.restarts["improved"] += 1
        return best, status if first is not None else "ok", iterations, True

    def _guided(
        self, state: np.ndarray, k: int, p: np.ndarray, raw: RawSolve | None, status: Status
    ) -> tuple[RawSolve | None, Status, int]:
        """``guide = "every_step"``: also solve from each guide guess; keep a plan only if
        strictly cheaper than the best so far."""
        iterations = 0
        for guess in self._guide_guesses(state, k, stride=self.config.guide_stride):
            result = self.nlp.solve(self.config.solver, p, guess)
            iterations += max(result.iterations, 0)
            best = raw if raw is not None and raw.success else None
            if not result.success or (best is not None and result.cost >= best.cost):
                continue
            self.restarts["guided"] += 1
            raw, status = result, status if best is not None else "ok"
        return raw, status, iterations

    def _guide_steps(self, k: int) -> np.ndarray:
        """Episode steps j of the guide for k … k + T − 1; past the episode the guide's last
        period repeats (the reference is periodic)."""
        assert self.guide is not None
        steps, period = self.guide.shape[0], self.scenario.period_steps
        j = int(k) + np.arange(self.horizon)
        if period <= steps:
            late = steps - period + (j - steps) % period
            j = np.where(j < steps, j, late)
        return np.minimum(j, steps - 1)

    def _guide_guesses(self, state: np.ndarray, k: int, stride: int = 1) -> list[np.ndarray]:
        """The guesses of :attr:`CECConfig.guide_starts` (none without a guide), rollout first;
        with ``stride`` > 1 only the i-th of them with i ≡ k (mod stride)
        (:attr:`CECConfig.guide_stride`)."""
        if self.guide is None:
            return []
        makers = {"rollout": self._guide_guess, "tracked": self._tracked_guide_guess}
        names = ("rollout", "tracked") if self.guide_starts == "both" else (self.guide_starts,)
        return [makers[n](state, k) for i, n in enumerate(names) if (i - k) % stride == 0]

    def _guide_guess(self, state: np.ndarray, k: int) -> np.ndarray:
        """The guide's controls for steps k … k + T − 1 (:meth:`_guide_steps`), rolled out from
        the state."""
        assert self.guide is not None
        return self._rolled_out(state, self.guide[self._guide_steps(k)])

    def _tracked_guide_guess(self, state: np.ndarray, k: int) -> np.ndarray:
        """The guide's states x̄_j for j = k … k + T − 1 (:meth:`_guide_steps`) tracked from the
        state x_k with the guide's controls as feed-forward (:meth:`CECNLP.tracked_rollout`,
        :attr:`CECConfig.guide_starts`), and its rollout."""
        assert self.guide is not None and self.guide_states is not None
        steps = self._guide_steps(k)
        tracked = self.nlp.tracked_rollout(state, self.guide_states[steps], self.guide[steps])
        return self.nlp.assemble(state, *tracked)

    def _fallback_plan(self, state: np.ndarray, k: int) -> tuple[Status, np.ndarray]:
        """No plan converged: (status, controls [T, 2]) of the shifted plan or the safe control."""
        prev = self._last
        if prev is not None and prev.k == k - 1 and self._shift_age + 1 < self.horizon:
            self._shift_age += 1
            return "shifted_plan", _shift(prev.plan_u)
        self._shift_age = 0
        alpha = self._ref[k % self.scenario.period_steps, 2]
        w = -float(wrap_angle(np.array(state[2] - alpha)))
        safe = np.clip(np.array([self._low[0], w]), self._low, self._high)
        return "safe_control", np.tile(safe, (self.horizon, 1))

    def _guess(
        self, state: np.ndarray, k: int, warm_start: WarmStart
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, bool]:
        """(w0, lam_g0, lam_x0, warm?) for the solve at (state, k)."""
        nlp, prev, raw = self.nlp, None, None
        if not self.config.warm_start or warm_start == "cold":
            pass
        elif isinstance(warm_start, CECSolution):
            prev = warm_start if warm_start.k in (k - 1, k) else None
        elif warm_start == "previous":
            if self._last is not None and self._last.k == k - 1:
                prev, raw = self._last, self._last_raw
        else:
            expected = "expected 'previous', 'cold' or a CECSolution"
            raise ValueError(f"warm_start: {expected}, got {warm_start!r}")
        if prev is None:
            return self._cold_guess(state, k), None, None, False
        if prev.k == k - 1:  # x_2 … x_T of the old plan are x_1 … x_{T−1} of the new; one step more
            controls = _shift(prev.plan_u)
            states = np.vstack([prev.plan_x[2:], nlp.rollout(prev.plan_x[-1], controls[-1:])])
            anchor = prev.plan_x[1, 2]
        else:
            controls, states, anchor = prev.plan_u, prev.plan_x[1:].copy(), prev.plan_x[0, 2]
        states[:, 2] += 2 * math.pi * round((state[2] - anchor) / (2 * math.pi))  # θ's branch
        w0 = nlp.assemble(state, controls, states)
        if raw is None:
            return w0, None, None, True
        w0[nlp.idx_s] = _shift(raw.w[nlp.idx_s])  # keep the solver's own slacks
        lam_g = _shift_duals(raw.lam_g, nlp.idx_gap, nlp.idx_obs)
        return w0, lam_g, _shift_duals(raw.lam_x, nlp.idx_u, nlp.idx_s), True

    def _cold_guess(self, state: np.ndarray, k: int) -> np.ndarray:
        """Reference feed-forward controls (clipped) rolled out from the state."""
        ref, dt = self.reference_window(k), self.scenario.dt
        v = np.linalg.norm(np.diff(ref[:, :2], axis=0), axis=1) / dt
        w = np.asarray(wrap_angle(np.diff(ref[:, 2]))) / dt
        return self._rolled_out(state, np.clip(np.stack([v, w], axis=1), self._low, self._high))

    def _rolled_out(self, state: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """The guess of ``controls`` [T, 2] and their rollout from the state."""
        return self.nlp.assemble(state, controls, self.nlp.rollout(state, controls))


def _noise_free_guide(scenario: Scenario, config: CECConfig) -> Guide:
    """The guide (:attr:`CECConfig.guide_plan`): the plan's states [T + 1, 3] and controls
    [T, 2] (clipped to the bounds). None, with a warning, if the noise-free optimum's NLP did
    not converge from any start; the optimum, with a warning, if the safety reference did not."""
    from torchctrl.bound import BoundConfig, noise_free_plan, safety_problem

    bound = BoundConfig()
    plan = noise_free_plan(scenario, bound)
    if plan is None:
        message = f"{scenario.name}: the guide's NLP did not converge; the CEC runs without it"
        warnings.warn(message, RuntimeWarning, stacklevel=3)
        return None
    if config.guide_plan == "safety" and scenario.obstacles:
        at_risk = dataclasses.replace(bound, safety_risk=config.collision_risk)
        safe = safety_problem(scenario, at_risk, scenario.episode_steps, config).best
        if safe is None:
            message = (
                f"{scenario.name}: the safety reference did not converge; the guide is the "
                "noise-free optimum"
            )
            warnings.warn(message, RuntimeWarning, stacklevel=3)
        else:
            plan = (safe.states, safe.controls)
    return plan[0], np.clip(plan[1], scenario.control_low, scenario.control_high)


@functools.lru_cache(maxsize=16)
def cec_guide(scenario: Scenario, config: CECConfig) -> Guide:
    """The guide a :class:`CECController` of (``scenario``, ``config``) solves from (states
    [T + 1, 3], controls [T, 2], read-only), or None where ``config.guide_mode`` is ``"off"``
    or its NLP did not converge. A pure function of its arguments, cached per process: a
    parent solves it once and hands it to its worker processes (seconds per build on a
    cluttered layout)."""
    if config.guide_mode(scenario) == "off":
        return None
    guide = _noise_free_guide(scenario, config)
    if guide is not None:
        for array in guide:
            array.setflags(write=False)
    return guide


class CECPolicy:
    """``u[B, 2] = policy(state[B, 3] float32, k[B] int64)``: one :class:`CECController` per
    row (sharing one NLP; cold when k is not its previous k + 1); ``solutions[row]`` if recorded.
    ``guide``: the guide's (states, controls) if already solved (else solved here when the
    config's ``guide_mode`` uses one)."""

    def __init__(
        self,
        scenario: Scenario,
        config: CECConfig | None = None,
        record: bool = True,
        guide: Guide = None,
    ) -> None:
        self.scenario, self.config = scenario, config or CECConfig()
        self._template = CECController(scenario, self.config, guide=guide)
        self.record = record
        self.reset()

    def reset(self) -> None:
        """Drop all per-row controllers and records."""
        self.controllers: list[CECController] = []
        self.solutions: list[list[CECSolution]] = []

    @property
    def counts(self) -> Counter[str]:
        """Statuses summed over the rows."""
        return sum((ctrl.counts for ctrl in self.controllers), Counter())

    @property
    def restarts(self) -> Counter[str]:
        """Multi-start rescues summed over the rows."""
        return sum((ctrl.restarts for ctrl in self.controllers), Counter())

    def solve_times_ms(self, cpu: bool = False) -> np.ndarray:
        """All recorded per-row solve times (ms; wall, or thread CPU time), flattened."""
        key = "cpu_ms" if cpu else "solve_ms"
        return np.array([getattr(s, key) for row in self.solutions for s in row], dtype=float)

    def __call__(self, state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        if state.dim() != 2 or state.shape[1] != 3:
            raise ValueError(f"state: expected [B, 3], got {tuple(state.shape)}")
        if k.dim() != 1 or k.shape[0] != state.shape[0]:
            raise ValueError(f"k: expected [B] matching state, got {tuple(k.shape)}")
        batch = state.shape[0]
        if len(self.controllers) != batch:
            self.controllers = [self._template.clone() for _ in range(batch)]
            self.solutions = [[] for _ in range(batch)]
        states = state.detach().cpu().to(torch.float64).numpy()
        out = np.empty((batch, 2))
        for i, step in enumerate(k.detach().cpu().numpy()):
            sol = self.controllers[i].solve(states[i], int(step))
            out[i] = sol.u
            if self.record:
                self.solutions[i].append(sol)
        return torch.from_numpy(out).to(torch.float32)
