"""How good it can get: the noise-free optimum and the perfect-information lower bound.

One NLP over the whole episode (``docs/problem.md``), solved by IPOPT with multiple shooting::

    J(w) = min  (1/T) Σ_{k=0}^{T−1} L(e_k, u_k)
           over u_0 … u_{T−1} ∈ [v_min, v_max] × [ω_min, ω_max],  x_1 … x_T
           s.t. x_{k+1} = f(x_k, u_k) + w_k                         (k = 0 … T−1)
                ‖p_k − c_j‖² ≥ (r_j + r_robot + δ)²                  (k = 1 … T, obstacle j)

with f the plant's dynamics, L the stage cost on e_k = error_state(x_k, r_k), δ =
:attr:`BoundConfig.keep_out_margin`. Noise-free: w = 0; the clairvoyant bound is the mean of
J(w_s) over N seeds: E_w[min_u J(u; w)] ≤ min_π E_w[J(π)] over non-anticipative π (Brown, Smith
& Sun, Oper. Res. 58(4), 2010). The best start is replayed through the simulator.

The **safety reference** (:func:`safety_reference`) is the noise-free problem with every
keep-out radius grown by δ_ε = z_{1−ε}·σ_p (:func:`safety_margin`, ε =
:attr:`BoundConfig.safety_risk`): one step of position noise from a state δ_ε outside a disc
enters it with probability ε, so a policy that keeps its per-step risk at ε cannot plan closer.
It is not a bound (a policy may take more risk, and noise adds cost): it splits the gap into
the price of the margin (safety reference ÷ bound) and what the policy loses beyond it (cost ÷
safety reference). Where the optimum threads a passage that δ_ε closes, the reference is the
best plan that goes round: its starts are the reference, the noise-free optimum continued over
δ, and the default CEC's noise-free closed loop."""

import dataclasses
import functools
import itertools
import json
import math
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from statistics import NormalDist
from typing import Any, Literal

import casadi as ca
import numpy as np
import torch

from torchctrl.io import atomic_write_json
from torchctrl.metrics import mean_stage_cost, stats, timing_stats, tracking_errors
from torchctrl.model import dynamics, error_state, reference_state, stage_cost
from torchctrl.parallel import ParallelConfig, parallel_map
from torchctrl.scenario import ConfigError, Scenario, load_scenario, require, require_int
from torchctrl.sim import draw_noise, simulate


@dataclass(frozen=True)
class BoundConfig:
    """What ``torchctrl bound`` computes and how the NLPs are solved."""

    scenario: str = "seed"
    """Scenario: a preset name (``seed``, ``course2025``) or a ``.toml``/``.json`` file."""
    draws: int = 10
    """N: noise draws of the perfect-information bound (one full-episode NLP each)."""
    first_seed: int = 0
    """Noise seed of draw 0; draw i has the simulator's noise of seed first_seed + i."""
    restarts: int = 2
    """Perturbed starts per NLP after the deterministic ones, each of the best solution so far."""
    restart_std: float = 0.3
    """Std of the Gaussian perturbation of a restart's states x_1 … x_T (m, m, rad)."""
    workers: int = 2
    """Processes (or Ray actors) solving the draws in parallel, one IPOPT each; 1: in process."""
    backend: Literal["local", "ray"] = "local"
    """Where the draws are solved: local processes or Ray (the same numbers either way)."""
    address: str | None = None
    """Ray only: the cluster to join (None: ``RAY_ADDRESS``, or a local Ray)."""
    steps: int | None = None
    """Episode length T in control steps; ``None`` is the scenario's ``episode_steps``."""
    tol: float = 1e-8
    """IPOPT's convergence tolerance ``tol``."""
    max_iter: int = 3000
    """IPOPT's iteration limit per solve; a solve that hits it counts as failed."""
    keep_out_margin: float = 1e-6
    """δ (m) added to r_j + r_robot, so the solver's tolerance keeps optima out of the discs."""
    safety_risk: float | None = 1e-5
    """ε of the safety reference (module docstring): the noise-free optimum with every keep-out
    radius grown by z_{1−ε}·σ_p; the default is the CEC's ``collision_risk``. None: not computed."""

    def __post_init__(self) -> None:
        scenario_ok = isinstance(self.scenario, str) and self.scenario != ""
        require(scenario_ok, "scenario", "must be a preset name or a scenario file")
        for name, minimum in (("draws", 1), ("first_seed", 0), ("restarts", 0)):
            require_int(getattr(self, name), name, minimum)
        std = self.restart_std
        require(math.isfinite(std) and std >= 0, "restart_std", f"must be ≥ 0, got {std!r}")
        ParallelConfig(self.backend, self.workers, self.address)  # validates the three
        if self.steps is not None:
            require_int(self.steps, "steps", 1)
        require(math.isfinite(self.tol) and self.tol > 0, "tol", f"must be > 0, got {self.tol!r}")
        require_int(self.max_iter, "max_iter", 1)
        ok = math.isfinite(self.keep_out_margin) and self.keep_out_margin >= 0
        require(ok, "keep_out_margin", f"must be ≥ 0, got {self.keep_out_margin!r}")
        risk = self.safety_risk
        ok = risk is None or (
            isinstance(risk, float | int) and math.isfinite(risk) and 0 < risk < 0.5
        )
        require(ok, "safety_risk", f"must be in (0, 0.5) or None, got {risk!r}")

    def load_scenario(self) -> Scenario:
        """The scenario named by :attr:`scenario` (``ConfigError`` naming the field if not)."""
        try:
            return load_scenario(self.scenario)
        except ConfigError as exc:
            raise ConfigError(f"scenario: {exc}") from exc

    @property
    def seeds(self) -> tuple[int, ...]:
        """The noise seeds of the draws: first_seed, …, first_seed + draws − 1."""
        return tuple(range(self.first_seed, self.first_seed + self.draws))


@dataclass(frozen=True)
class StartSolve:
    """One IPOPT call from a start: its outcome and point, states [T + 1, 3], controls [T, 2]."""

    start: str
    success: bool
    status: str
    iterations: int
    nlp_cost: float
    seconds: float
    states: np.ndarray = field(repr=False)
    controls: np.ndarray = field(repr=False)

    def record(self) -> dict[str, Any]:
        """JSON-ready summary (no trajectory)."""
        out = {key: getattr(self, key) for key in ("start", "success", "status", "iterations")}
        return out | {"nlp_cost": self.nlp_cost if self.success else None, "seconds": self.seconds}


def reference_guess(scenario: Scenario, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The reference start: states [T + 1, 3] (x_0 the initial state, the heading unwrapped onto
    θ_0's branch), controls [T, 2] = (‖r_{k+1} − r_k‖, α_{k+1} − α_k)/Δ, clipped."""
    ref = np.asarray(reference_state(scenario, np.arange(steps + 1)), dtype=float)
    states = ref.copy()
    states[:, 2] = np.unwrap(ref[:, 2])
    states[:, 2] += 2 * math.pi * round((scenario.initial_state[2] - states[0, 2]) / (2 * math.pi))
    states[0] = scenario.initial_state
    speed = np.linalg.norm(np.diff(ref[:, :2], axis=0), axis=1) / scenario.dt
    turn = np.diff(np.unwrap(ref[:, 2])) / scenario.dt
    controls = np.clip(np.stack([speed, turn], axis=1), scenario.control_low, scenario.control_high)
    return states, controls


class BoundNLP:
    """The NLP and its IPOPT solver: w = [u_0, x_1, …, u_{T−1}, x_T], p = [x_0, w_0 … w_{T−1}],
    per step the gaps x_{k+1} − f(x_k, u_k) − w_k = 0, then one keep-out row per obstacle."""

    def __init__(self, scenario: Scenario, steps: int, config: BoundConfig) -> None:
        self.scenario, self.steps, T = scenario, steps, steps
        obstacles = scenario.obstacle_array()
        ref = np.asarray(reference_state(scenario, np.arange(T)), dtype=float)
        x0, noise = ca.SX.sym("x0", 3), ca.SX.sym("w", 3 * T)
        X = [x0] + [ca.SX.sym(f"x{k}", 3) for k in range(1, T + 1)]
        U = [ca.SX.sym(f"u{k}", 2) for k in range(T)]
        parts: list[ca.SX] = []
        rows: list[ca.SX] = []
        objective: ca.SX = ca.SX(0)
        for k in range(T):
            parts += [U[k], X[k + 1]]
            step = dynamics(X[k], U[k], scenario.dt, scenario.plant, noise[3 * k : 3 * k + 3])
            rows.append(X[k + 1] - step)
            for ox, oy, radius in obstacles:
                dx, dy = X[k + 1][0] - ox, X[k + 1][1] - oy
                keep_out = radius + scenario.robot_radius + config.keep_out_margin
                rows.append(dx * dx + dy * dy - keep_out**2)
            objective += stage_cost(error_state(X[k], ca.DM(ref[k])), U[k], scenario.cost)
        nlp = {"x": ca.vertcat(*parts), "p": ca.vertcat(x0, noise), "f": objective / T}
        nlp["g"] = ca.vertcat(*rows)
        ipopt = {"print_level": 0, "sb": "yes", "tol": config.tol, "max_iter": config.max_iter}
        ipopt["linear_solver"] = "mumps"
        self._solver = ca.nlpsol("bound", "ipopt", nlp, {"print_time": False, "ipopt": ipopt})
        lo, hi, m = list(scenario.control_low), list(scenario.control_high), len(obstacles)
        lbx, ubx = np.array((lo + [-math.inf] * 3) * T), np.array((hi + [math.inf] * 3) * T)
        ubg = np.array(([0.0] * 3 + [math.inf] * m) * T)
        self._bounds = {"lbx": lbx, "ubx": ubx, "lbg": np.zeros(T * (3 + m)), "ubg": ubg}

    def solve(
        self, start: str, states: np.ndarray, controls: np.ndarray, noise: np.ndarray
    ) -> StartSolve:
        """One IPOPT call from states [T + 1, 3], controls [T, 2] for the noise [T, 3]."""
        T, x0 = self.steps, np.asarray(self.scenario.initial_state)
        guess = np.concatenate([controls.reshape(T, 2), states[1:].reshape(T, 3)], axis=1)
        p = np.concatenate([x0, noise.reshape(-1)])
        begin = time.perf_counter()
        res = self._solver(x0=guess.ravel(), p=p, **self._bounds)
        seconds = time.perf_counter() - begin
        info = self._solver.stats()
        w = np.asarray(res["x"], dtype=float).reshape(T, 5)
        cost = float(res["f"])
        finite = bool(np.all(np.isfinite(w))) and math.isfinite(cost)
        success = bool(info.get("success", False)) and finite
        status, iterations = str(info.get("return_status", "?")), int(info.get("iter_count", -1))
        states = np.vstack([x0[None], w[:, 2:]])
        return StartSolve(start, success, status, iterations, cost, seconds, states, w[:, :2])


@dataclass(frozen=True)
class ProblemResult:
    """The starts for one seed (``None``: noise-free), the best (or ``None``) and its replay."""

    seed: int | None
    starts: tuple[StartSolve, ...]
    best: StartSolve | None
    replay: dict[str, Any] | None

    @property
    def success(self) -> bool:
        return self.best is not None

    @property
    def mean_stage_cost(self) -> float | None:
        return None if self.replay is None else float(self.replay["mean_stage_cost"])


def _replay(scenario: Scenario, best: StartSolve, seed: int | None) -> dict[str, Any]:
    """The open-loop controls through simulate() on the same noise: cost, errors, clearance."""
    controls = np.clip(best.controls, scenario.control_low, scenario.control_high)  # ~1e-8 off
    if seed is None:
        scenario, seed = scenario.replace(noise_std=(0.0, 0.0, 0.0)), 0
    table = torch.as_tensor(controls, dtype=torch.float64)
    rollout = simulate(scenario, lambda state, k: table[k], [seed], steps=len(controls))
    out: dict[str, Any] = {"mean_stage_cost": float(mean_stage_cost(rollout)[0])}
    for metric in ("course", "aligned"):
        trans, rot = tracking_errors(rollout.states, scenario, metric)
        out[metric] = {"err_trans": float(trans[0]), "err_rot": float(rot[0])}
    clearance = rollout.clearance[0, 1:]
    out["collision_steps"] = int((clearance < 0).sum())
    lowest = float(clearance.min())
    out["min_clearance_m"] = lowest if math.isfinite(lowest) else None
    out["replay_gap_m"] = float(np.abs(rollout.states[0].numpy() - best.states).max())
    return out


IMPROVEMENT = 1e-9  # relative decrease of J by which a later start replaces the best


def _best(starts: Sequence[StartSolve]) -> StartSolve | None:
    """The successful start with the smallest J (the earliest among equals), or None."""
    best: StartSolve | None = None
    for s in (s for s in starts if s.success):
        if best is None or s.nlp_cost < best.nlp_cost - IMPROVEMENT * (1 + abs(best.nlp_cost)):
            best = s
    return best


Guess = tuple[str, np.ndarray, np.ndarray]  # (start's name, states [T + 1, 3], controls [T, 2])


def _solve_problem(
    nlp: BoundNLP,
    config: BoundConfig,
    seed: int | None,
    warm: tuple[np.ndarray, np.ndarray] | None,
    more: Sequence[Guess] = (),
) -> ProblemResult:
    """Every start for one noise sequence (seed ``None``: noise-free): the reference, ``warm``
    (named ``noise_free``), ``more``, then the restarts; keep the best."""
    scenario, T = nlp.scenario, nlp.steps
    noise = np.zeros((T, 3)) if seed is None else draw_noise(scenario, seed, T).numpy()
    guesses = [("reference", *reference_guess(scenario, T))]
    if warm is not None:
        guesses.append(("noise_free", *warm))
    guesses += list(more)
    starts = [nlp.solve(name, s, u, noise) for name, s, u in guesses]
    # the perturbations depend only on (problem, restart index): the same in any process
    rng = np.random.default_rng([0 if seed is None else 1, 0 if seed is None else seed])
    for i in range(config.restarts):
        base = _best(starts) or starts[0]
        states = base.states.copy()
        states[1:] += config.restart_std * rng.standard_normal((T, 3))
        starts.append(nlp.solve(f"perturbed{i}", states, base.controls, noise))
    best = _best(starts)
    replay = _replay(scenario, best, seed) if best is not None else None
    return ProblemResult(seed, tuple(starts), best, replay)


def _draw_worker(args: tuple[Scenario, BoundConfig, int, Any]) -> Callable[[int], ProblemResult]:
    """A worker process's solver: the NLP is built once, then each seed's problem solved."""
    scenario, config, steps, warm = args
    nlp = BoundNLP(scenario, steps, config)
    return lambda seed: _solve_problem(nlp, config, seed, warm)


@dataclass(frozen=True)
class BoundResult:
    """The noise-free optimum and the draws (one per :attr:`BoundConfig.seeds`) of a scenario;
    wall ``seconds`` of ``noise_free``, ``clairvoyant`` (the draws in parallel) and ``total``."""

    scenario: Scenario
    config: BoundConfig
    steps: int
    noise_free: ProblemResult
    draws: tuple[ProblemResult, ...]
    seconds: dict[str, float]
    safety: ProblemResult | None = None  # the safety reference (None: not computed)

    def to_dict(self) -> dict[str, Any]:
        """The JSON-ready record of ``docs/bound.md``."""
        return {
            "scenario": self.scenario.name,
            "plant": self.scenario.plant,
            "steps": self.steps,
            "config": dataclasses.asdict(self.config),
            "noise_free": _noise_free_record(self.noise_free),
            "clairvoyant": _clairvoyant_record(self.draws),
            "safety_reference": self._safety_record(),
            "solver": _solver_record((self.noise_free, *self.draws)),
            "seconds": dict(self.seconds),
        }

    def _safety_record(self) -> dict[str, Any] | None:
        risk = self.config.safety_risk
        if self.safety is None or risk is None:
            return None
        margin = safety_margin(self.scenario, risk)
        return {"collision_risk": risk, "margin_m": margin, **_noise_free_record(self.safety)}

    def to_json(self) -> str:
        """:meth:`to_dict` as indented JSON."""
        return json.dumps(self.to_dict(), indent=2)

    def save(self, path: str | Path) -> None:
        """Write :meth:`to_dict` as JSON, atomically."""
        atomic_write_json(path, self.to_dict())


def _noise_free_record(problem: ProblemResult) -> dict[str, Any]:
    replay, best = problem.replay or {}, problem.best
    out: dict[str, Any] = {"success": problem.success, "mean_stage_cost": problem.mean_stage_cost}
    out["nlp_cost"] = best.nlp_cost if best else None
    for key in ("course", "aligned", "collision_steps", "min_clearance_m", "replay_gap_m"):
        out[key] = replay.get(key)
    out["starts"] = len(problem.starts)
    out["starts_succeeded"] = sum(s.success for s in problem.starts)
    out["best_start"] = best.start if best else None
    out["solves"] = [s.record() for s in problem.starts]
    return out


def _clairvoyant_record(draws: Sequence[ProblemResult]) -> dict[str, Any]:
    replays = [d.replay for d in draws if d.replay is not None]
    cost: dict[str, Any] = {"draws": len(replays), "per_draw": [d.mean_stage_cost for d in draws]}
    metrics: dict[str, Any] = {}
    if replays:
        cost.update(stats([r["mean_stage_cost"] for r in replays]))
        for metric, name in itertools.product(("course", "aligned"), ("err_trans", "err_rot")):
            metrics.setdefault(metric, {})[name] = stats([r[metric][name] for r in replays])
    else:
        cost.update(mean=None, std=None)
    clearances = [r["min_clearance_m"] for r in replays if r["min_clearance_m"] is not None]
    out = {"mean_stage_cost": cost, **metrics, "seeds": [d.seed for d in draws]}
    out["failed_seeds"] = [d.seed for d in draws if not d.success]
    out["collision_steps"] = sum(r["collision_steps"] for r in replays)
    out["min_clearance_m"] = min(clearances, default=None)
    out["starts"] = [len(d.starts) for d in draws]
    out["starts_succeeded"] = [sum(s.success for s in d.starts) for d in draws]
    out["best_start"] = [d.best.start if d.best else None for d in draws]
    return out


def _solver_record(problems: Sequence[ProblemResult]) -> dict[str, Any]:
    solves = [s for p in problems for s in p.starts]
    out: dict[str, Any] = {"name": "ipopt", "linear_solver": "mumps", "solves": len(solves)}
    out["failed_solves"] = sum(not s.success for s in solves)
    out["failed_problems"] = sum(not p.success for p in problems)
    out["iterations"] = stats([s.iterations for s in solves])
    out["solve_s"] = timing_stats([s.seconds for s in solves], 1.0)
    out["status_counts"] = dict(Counter(s.status for s in solves))
    return out


_NOT_THE_NLP = ("scenario", "draws", "first_seed", "workers", "backend", "address", "steps")
"""BoundConfig fields that do not change a noise-free problem's result (the episode length is
passed on its own)."""


def _problem_key(config: BoundConfig, safety: bool) -> BoundConfig:
    """``config`` with the fields that cannot change the noise-free problem (``safety``: the
    safety reference's) at their defaults: the key of the caches below."""
    default = BoundConfig()
    names = _NOT_THE_NLP if safety else (*_NOT_THE_NLP, "safety_risk")
    return dataclasses.replace(config, **{name: getattr(default, name) for name in names})


def _read_only(result: ProblemResult) -> ProblemResult:
    """``result`` with every start's arrays read-only, since the caches below share it."""
    for start in result.starts:
        for array in (start.states, start.controls):
            array.setflags(write=False)
    return result


@functools.lru_cache(maxsize=16)
def _noise_free_problem(scenario: Scenario, key: BoundConfig, steps: int) -> ProblemResult:
    return _read_only(_solve_problem(BoundNLP(scenario, steps, key), key, None, None))


def noise_free_problem(scenario: Scenario, config: BoundConfig, steps: int) -> ProblemResult:
    """The noise-free problem over ``steps`` from all of its starts. A pure function of the
    config's solver fields, cached per process: the CEC's guide, the GPI grid's range and the
    bound solve the same problem (read-only arrays)."""
    return _noise_free_problem(scenario, _problem_key(config, safety=False), int(steps))


@functools.lru_cache(maxsize=16)
def _safety_problem(
    scenario: Scenario, key: BoundConfig, steps: int, cec_config: Any
) -> ProblemResult:
    best = noise_free_problem(scenario, key, steps).best
    optimum = None if best is None else (best.states, best.controls)
    return _read_only(safety_reference(scenario, key, steps, optimum, cec_config))


def safety_problem(
    scenario: Scenario, config: BoundConfig, steps: int, cec_config: Any = None
) -> ProblemResult:
    """:func:`safety_reference` from the noise-free optimum (:func:`noise_free_problem`), cached
    per process like it (the CEC's guide and the bound's safety reference are the same
    problem); ``cec_config``: a :class:`~torchctrl.cec.CECConfig` (default the default)."""
    from torchctrl.cec import CECConfig

    cec = dataclasses.replace(cec_config or CECConfig(), guide_plan="optimum")  # as it is used
    return _safety_problem(scenario, _problem_key(config, safety=True), int(steps), cec)


def noise_free_plan(
    scenario: Scenario, config: BoundConfig | None = None
) -> tuple[np.ndarray, np.ndarray] | None:
    """The noise-free full-episode optimum of ``scenario`` (the bound's NLP with w = 0, from all
    of its starts): (states [T + 1, 3], controls [T, 2], read-only), or None if no start
    converged."""
    config = config or BoundConfig()
    steps = scenario.episode_steps if config.steps is None else config.steps
    best = noise_free_problem(scenario, config, steps).best
    return None if best is None else (best.states, best.controls)


def safety_margin(scenario: Scenario, risk: float) -> float:
    """δ_ε = z_{1−ε}·σ_p (m), σ_p = max(σ_x, σ_y): one step of position noise crosses δ_ε in a
    given direction with probability ε (the CEC's first-stage back-off)."""
    return NormalDist().inv_cdf(1.0 - risk) * scenario.position_sigma


CONTINUATION_STEPS = 4  # δ/4, δ/2, 3δ/4: the intermediate problems of the "continued" start


def safety_reference(
    scenario: Scenario,
    config: BoundConfig,
    steps: int,
    optimum: tuple[np.ndarray, np.ndarray] | None,
    cec_config: Any = None,
) -> ProblemResult:
    """The noise-free problem with keep-out radii grown by :func:`safety_margin` (module
    docstring), from the reference, ``optimum`` (states [T + 1, 3], controls [T, 2]: the plain
    noise-free optimum) continued over δ (``continued``: solved at δ·i/n for i = 1 … n − 1, n =
    :data:`CONTINUATION_STEPS`, each from the last, while they converge), the noise-free closed
    loop (``cec``) of ``cec_config`` (a :class:`~torchctrl.cec.CECConfig`, default the default;
    its guide, where it uses one, is ``optimum``), then the restarts. Without obstacles it is
    the plain noise-free problem."""
    from torchctrl.cec import CECConfig
    from torchctrl.cec.closed_loop import noise_free_cec_rollout

    if config.safety_risk is None:
        raise ValueError("safety_reference: config.safety_risk is None")
    grow = safety_margin(scenario, config.safety_risk) if scenario.obstacles else 0.0
    grown = dataclasses.replace(config, keep_out_margin=config.keep_out_margin + grow)
    more: list[Guess] = []
    if optimum is not None and grow > 0:
        states, controls = optimum
        for i in range(1, CONTINUATION_STEPS):
            fraction = i / CONTINUATION_STEPS
            part = dataclasses.replace(
                config, keep_out_margin=config.keep_out_margin + grow * fraction
            )
            zero = np.zeros((steps, 3))
            step = BoundNLP(scenario, steps, part).solve("continued", states, controls, zero)
            if not step.success:
                break
            states, controls = step.states, step.controls
        more.append(("continued", states, controls))
    if grow > 0:
        cec = dataclasses.replace(cec_config or CECConfig(), guide_plan="optimum")
        guide = None
        if optimum is not None and cec.guide_mode(scenario) != "off":
            guide = (optimum[0], np.clip(optimum[1], scenario.control_low, scenario.control_high))
        rollout = noise_free_cec_rollout(scenario, steps, cec, guide)
        states = rollout.states[0].numpy().astype(float)
        states[:, 2] = np.unwrap(states[:, 2])
        more.append(("cec", states, rollout.controls[0].numpy().astype(float)))
    return _solve_problem(BoundNLP(scenario, steps, grown), grown, None, None, more)


def compute_bound(
    config: BoundConfig,
    scenario: Scenario | None = None,
    on_draw: Callable[[Any], None] | None = None,
) -> BoundResult:
    """The noise-free problem, the safety reference (unless :attr:`BoundConfig.safety_risk` is
    None), then the draws in parallel (``scenario``: not the config's), ``on_draw(result)`` as
    each draw's NLP ends (in the order they end; e.g. a progress bar)."""
    scenario = config.load_scenario() if scenario is None else scenario
    steps = scenario.episode_steps if config.steps is None else config.steps
    begin = time.perf_counter()
    noise_free = noise_free_problem(scenario, config, steps)
    best = noise_free.best
    warm = None if best is None else (best.states, best.controls)
    middle = time.perf_counter()
    safety = None
    if config.safety_risk is not None:
        safety = safety_problem(scenario, config, steps) if scenario.obstacles else noise_free
    after_safety = time.perf_counter()
    parallel = ParallelConfig(config.backend, config.workers, config.address)
    args = (scenario, config, steps, warm)
    draws = parallel_map(_draw_worker, args, config.seeds, parallel, on_draw)
    end = time.perf_counter()
    seconds = {"noise_free": middle - begin, "safety_reference": after_safety - middle}
    seconds |= {"clairvoyant": end - after_safety, "total": end - begin}
    return BoundResult(scenario, config, steps, noise_free, tuple(draws), seconds, safety)


def gap_to_bound(mean_stage_cost: float, bound: BoundResult | Mapping[str, Any]) -> float:
    """A policy's mean stage cost / the bound's (a :class:`BoundResult` or its record's) mean."""
    rec = bound.to_dict() if isinstance(bound, BoundResult) else bound
    mean = rec["clairvoyant"]["mean_stage_cost"]["mean"]
    if mean is None or not mean > 0:
        raise ValueError("bound: no successfully solved draw, so there is no bound to compare")
    return float(mean_stage_cost) / float(mean)


def safety_reference_cost(bound: BoundResult | Mapping[str, Any]) -> float | None:
    """The safety reference's mean stage cost in a :class:`BoundResult` or its record (None if
    it was not computed, or no start converged)."""
    rec = bound.to_dict() if isinstance(bound, BoundResult) else bound
    safety = rec.get("safety_reference")
    cost = None if safety is None else safety.get("mean_stage_cost")
    return None if cost is None else float(cost)


def _row(label: str, cost: str, rec: Mapping[str, Any], starts: str) -> str:
    def pair(metric: str) -> str:
        m = rec.get(metric)
        if m is None:
            return "—"
        t, r = m["err_trans"], m["err_rot"]
        if isinstance(t, Mapping):
            t, r = t["mean"], r["mean"]
        return f"{t:.1f} / {r:.1f}"

    return f"{label:<26} {cost:>15} {pair('course'):>17} {pair('aligned'):>17} {starts:>10}"


def format_bound_table(bound: BoundResult | Mapping[str, Any]) -> str:
    """A plain-text table of the noise-free optimum and the clairvoyant bound."""
    rec = bound.to_dict() if isinstance(bound, BoundResult) else bound
    nf, cv, solver = rec["noise_free"], rec["clairvoyant"], rec["solver"]
    cost = cv["mean_stage_cost"]
    nf_cost = "FAILED" if nf["mean_stage_cost"] is None else f"{nf['mean_stage_cost']:.4f}"
    cv_cost = "FAILED" if cost["mean"] is None else f"{cost['mean']:.4f} ± {cost['std']:.4f}"
    label = f"clairvoyant ({cost['draws']}/{len(cv['seeds'])} draws)"
    lines = [
        f"bound on scenario {rec['scenario']} ({rec['plant']} plant, {rec['steps']} steps)",
        f"{'':<26} {'stage cost':>15} {'course tr / rot':>17} {'aligned tr / rot':>17} "
        f"{'starts ok':>10}",
        _row("noise-free optimum", nf_cost, nf, f"{nf['starts_succeeded']}/{nf['starts']}"),
        _row(label, cv_cost, cv, f"{sum(cv['starts_succeeded'])}/{sum(cv['starts'])}"),
    ]
    safety = rec.get("safety_reference")
    if safety is not None:
        sf_cost = (
            "FAILED" if safety["mean_stage_cost"] is None else f"{safety['mean_stage_cost']:.4f}"
        )
        sf_label = f"safety ref. (δ {safety['margin_m']:.3f} m)"
        sf_starts = f"{safety['starts_succeeded']}/{safety['starts']}"
        lines.append(_row(sf_label, sf_cost, safety, sf_starts))
    if cv["failed_seeds"]:
        lines.append(f"FAILED draws (no start converged, left out): seeds {cv['failed_seeds']}")
    lines.append(
        f"IPOPT (MUMPS): {solver['solves']} solves, {solver['failed_solves']} failed; "
        f"{rec['seconds']['total']:.1f} s. Stage cost: mean over the steps on the aligned "
        "error (mean ± std over draws); err: sums over the episode; a local minimum "
        "overestimates the bound."
        + (
            f" Safety reference: the noise-free optimum kept δ = z_(1−ε)·σ_p outside every "
            f"disc, ε = {safety['collision_risk']:g} (not a bound: docs/bound.md)."
            if safety is not None
            else ""
        )
    )
    return "\n".join(lines)
