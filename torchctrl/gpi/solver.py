"""Solvers for the tabular MDP: generalized policy iteration, value iteration, policy iteration.

N time layers, layer k going to k + 1 (mod N); with V_k ∈ ℝ^{S+1} (the last entry the lost state,
fixed at V_lost = lost_cost / (1 − γ)) the Bellman operator of layer k is

    (T V)_k(e) = min_u Q_k(e, u),   Q_k = L_k + γ · P_k · V_{k+1}      (Q_k: [S, A]),

P_k · V_{k+1} one float32 CSR matrix–vector product (the hot loop). **Gauss–Seidel in time**: a
sweep updates k = N − 1, …, 0 each from the updated k + 1, so the error contracts by ~γ^N per
sweep instead of γ, and only layer N − 1 can then violate V = T V (``gauss_seidel=False``:
Jacobi). **Methods**: an improvement sweep (Bellman optimality, also the greedy policy)
alternates with evaluation sweeps V_k ← L_k^π + γ P_k^π V_{k+1} on the policy's rows (1/A of the
work): ``"gpi"`` ``eval_sweeps`` of them, ``"vi"`` none, ``"pi"`` until the evaluation residual
is ≤ ``pi_eval_tol``. All stop when the Bellman residual after an improvement is
≤ max(``tol``, ``rel_tol``·max|V|) **and** the greedy policy is unchanged (``max_sweeps``: a
guard). **Precision**: P, L float32; V float64 between sweeps, each backup a float32 ``addmv``
(~2.4e-4 rounding near V_lost = 6000); :func:`bellman_residual` checks in float64.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import Tensor

from torchctrl.gpi.transitions import TransitionModel, make_csr
from torchctrl.scenario import ConfigError, require_int

Method = Literal["gpi", "vi", "pi"]


@dataclass(frozen=True)
class SolverConfig:
    """How the MDP is solved."""

    method: Method = "gpi"
    """``"gpi"`` (fixed evaluation sweeps per improvement), ``"vi"`` or ``"pi"``."""
    gamma: float = 0.95
    """Discount factor γ ∈ (0, 1)."""
    tol: float = 1e-3
    """Stop when the Bellman residual ‖TV − V‖∞ ≤ tol (absolute) and the policy is stable."""
    rel_tol: float = 0.0
    """Optional relative tolerance: the threshold is max(tol, rel_tol · max|V|)."""
    eval_sweeps: int = 2
    """GPI: policy-evaluation sweeps after each improvement sweep."""
    pi_eval_tol: float = 1e-4
    """PI: evaluate the policy until its evaluation residual is ≤ this."""
    max_eval_sweeps: int = 50
    """PI: cap on evaluation sweeps per improvement."""
    max_sweeps: int = 100
    """Guard: the most improvement sweeps (the result says whether it converged)."""
    gauss_seidel: bool = True
    """Sweep backward in time from the updated next layer (True) or synchronously (False)."""
    precision: Literal["mixed", "float32", "float64"] = "mixed"
    """Backups: ``"mixed"`` float32 until converged, then float64 until the float64 residual meets
    the tolerance; ``"float32"`` only (rounding floor ~1e-7·max|V|); ``"float64"`` only."""

    def __post_init__(self) -> None:
        if self.method not in ("gpi", "vi", "pi"):
            raise ConfigError(f"solver.method: must be 'gpi', 'vi' or 'pi', got {self.method!r}")
        if not (0.0 < self.gamma < 1.0):
            raise ConfigError(f"solver.gamma: must be in (0, 1), got {self.gamma!r}")
        for name in ("tol", "rel_tol", "pi_eval_tol"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"solver.{name}: must be finite and ≥ 0, got {value!r}")
        if self.precision not in ("mixed", "float32", "float64"):
            raise ConfigError(
                f"solver.precision: must be 'mixed', 'float32' or 'float64', got {self.precision!r}"
            )
        if self.tol == 0 and self.rel_tol == 0:
            raise ConfigError("solver.tol: tol and rel_tol cannot both be 0 (no stopping rule)")
        for name, lo in (("eval_sweeps", 0), ("max_eval_sweeps", 1), ("max_sweeps", 1)):
            require_int(getattr(self, name), f"solver.{name}", lo)


@dataclass(frozen=True)
class SweepInfo:
    """What one sweep reports (progress bar, TensorBoard, history): its running ``index``
    (improvement and evaluation sweeps together), ``kind`` (``"improve"``: float32 backups,
    ``"improve64"``, ``"eval"``), ``residual`` (‖TV − V‖∞ after an improvement, else the
    evaluation residual), ``policy_changes`` (states whose greedy action changed since the
    previous improvement to one better by more than the tolerance; −1 on the first), wall
    ``seconds`` and min, max, mean of V."""

    index: int
    kind: str
    residual: float
    policy_changes: int
    seconds: float
    v_min: float
    v_max: float
    v_mean: float


@dataclass
class SolveResult:
    """``values`` [N, S + 1] float64 (last column: the lost state), greedy ``policy`` [N, S]
    int64, the Bellman ``residual`` as solved, ``backups`` (layer backups over all actions, one
    sweep = N), ``eval_backups`` (over the policy's rows) and the sweep ``history``."""

    values: Tensor
    policy: Tensor
    converged: bool
    residual: float
    improvements: int
    backups: int
    eval_backups: int
    solve_s: float
    history: list[SweepInfo] = field(default_factory=list)


def _layer_q(
    model: TransitionModel, k: int, v_next: Tensor, gamma: float, exact: bool = False
) -> Tensor:
    """Q_k = L_k + γ P_k V_{k+1} as [S, A]: a float32 ``addmv``, or float64 if ``exact``."""
    p = model.layers[k]
    if exact:
        buf = model.scratch_f64(p.values().numel())
        buf.copy_(p.values())  # widen P's float32 values into a reused buffer (no fresh pages)
        p64 = make_csr(p.crow_indices(), p.col_indices(), buf, (p.shape[0], p.shape[1]))
        q = torch.addmv(model.cost[k].double(), p64, v_next, beta=1.0, alpha=gamma)
    else:
        q = torch.addmv(model.cost[k], p, v_next.to(torch.float32), beta=1.0, alpha=gamma)
    return q.view(model.grid.n_states, model.grid.n_actions)


def bellman_residual(model: TransitionModel, values: Tensor, gamma: float) -> float:
    """‖T V − V‖∞ over all layers, computed in float64 arithmetic (independent check)."""
    n, s = model.grid.period, model.grid.n_states
    worst = 0.0
    for k in range(n):
        best = _layer_q(model, k, values[(k + 1) % n], gamma, exact=True).min(dim=1).values
        worst = max(worst, float((best.double() - values[k, :s]).abs().max()))
    return worst


def _sweep(values: Tensor, backup: Callable[[int, Tensor], Tensor], gs: bool) -> tuple[float, int]:
    """One sweep V_k ← backup(k, V_{k+1}) [S] (float64) over all layers, in place; returns
    (residual, backups). Gauss–Seidel (``gs``): backward in k, the residual layer N − 1's from one
    more backup (which does not change V); Jacobi: all from the old values, ‖new − old‖∞."""
    n, s = values.shape[0], values.shape[1] - 1
    if gs:
        for k in range(n - 1, -1, -1):
            values[k, :s] = backup(k, values[(k + 1) % n])
        check = backup(n - 1, values[0])
        return float((check - values[n - 1, :s]).abs().max()), n + 1
    new = torch.stack([backup(k, values[(k + 1) % n]) for k in range(n)])
    residual = float((new - values[:, :s]).abs().max())
    values[:, :s] = new
    return residual, n


def _evaluate(
    model: TransitionModel,
    values: Tensor,
    policy: Tensor,
    cfg: SolverConfig,
    exact: bool,
    record: Callable[[str, float, int, float], None],
) -> int:
    """Policy-evaluation sweeps V_k ← L_k^π + γ P_k^π V_{k+1} (in place): none (VI),
    ``eval_sweeps`` (GPI) or up to ``max_eval_sweeps`` until ``pi_eval_tol`` (PI); returns the
    backups. P^π is every layer's rows (e, π(e)) as a CSR matrix [S, S + 1]."""
    if cfg.method == "vi":
        return 0
    sweeps = cfg.eval_sweeps if cfg.method == "gpi" else cfg.max_eval_sweeps
    if sweeps == 0:
        return 0
    s, a = model.grid.n_states, model.grid.n_actions
    width = model.stats["row_width"]
    rows = torch.arange(s, device=policy.device) * a
    crow = torch.arange(0, s * width + 1, width, dtype=torch.int32, device=policy.device)
    dtype = torch.float64 if exact else torch.float32
    layers, costs = [], []
    for k, p in enumerate(model.layers):
        sel = rows + policy[k]
        # index_select, not [sel]: several times faster for these row gathers
        vals = p.values().view(-1, width).index_select(0, sel).reshape(-1)
        cols = p.col_indices().view(-1, width).index_select(0, sel).reshape(-1)
        layers.append(make_csr(crow, cols, vals.to(dtype), (s, s + 1)))
        costs.append(model.cost[k].index_select(0, sel).to(dtype))

    def backup(k: int, v_next: Tensor) -> Tensor:
        return torch.addmv(costs[k], layers[k], v_next.to(dtype), alpha=cfg.gamma).double()

    total = 0
    for _ in range(sweeps):
        t0 = time.perf_counter()
        residual, backups = _sweep(values, backup, cfg.gauss_seidel)
        total += backups
        record("eval", residual, 0, t0)
        if cfg.method == "pi" and residual <= cfg.pi_eval_tol:
            break
    return total


def _start_values(model: TransitionModel, gamma: float, values: Tensor | None) -> Tensor:
    """A float64 copy of ``values`` [N, S + 1] (default 0) with the lost entry at V_lost."""
    n, s = model.grid.period, model.grid.n_states
    if values is None:
        values = torch.zeros(n, s + 1, dtype=torch.float64, device=model.device)
    elif tuple(values.shape) != (n, s + 1):
        raise ConfigError(f"values: expected shape {(n, s + 1)}, got {tuple(values.shape)}")
    else:
        values = values.to(device=model.device, dtype=torch.float64).clone()
    values[:, s] = model.lost_value(gamma)
    return values


def solve(
    model: TransitionModel,
    config: SolverConfig | None = None,
    values: Tensor | None = None,
    policy: Tensor | None = None,
    on_sweep: Callable[[SweepInfo], None] | None = None,
) -> SolveResult:
    """Solve the MDP (module doc), warm-started from ``values`` [N, S + 1] (default 0, the lost
    state V_lost) and ``policy`` [N, S] (the previous greedy policy, for the first stability
    check); ``on_sweep`` is called after every sweep with its :class:`SweepInfo`."""
    cfg = config or SolverConfig()
    n, s = model.grid.period, model.grid.n_states
    start = time.perf_counter()
    values = _start_values(model, cfg.gamma, values)
    prev_policy = policy.to(model.device) if policy is not None else None
    greedy_pol = torch.zeros(n, s, dtype=torch.int64, device=model.device)
    gaps = torch.zeros(n, s, dtype=torch.float64, device=model.device)  # Q(e, π_prev) − min Q
    history: list[SweepInfo] = []
    backups = eval_backups = improvements = 0
    converged = False
    residual = math.inf
    exact = cfg.precision == "float64"

    def record(kind: str, res: float, changes: int, t0: float) -> None:
        seconds, grid_v = time.perf_counter() - t0, values[:, :s]
        v_min, v_max, v_mean = (float(v) for v in (grid_v.min(), grid_v.max(), grid_v.mean()))
        history.append(SweepInfo(len(history), kind, res, changes, seconds, v_min, v_max, v_mean))
        if on_sweep is not None:
            on_sweep(history[-1])

    def improve(k: int, v_next: Tensor) -> Tensor:
        q = _layer_q(model, k, v_next, cfg.gamma, exact)
        best, arg = q.min(dim=1)
        if prev_policy is not None:
            gaps[k] = (q.gather(1, prev_policy[k].unsqueeze(1)).squeeze(1) - best).double()
        greedy_pol[k] = arg
        return best.double()

    for _ in range(cfg.max_sweeps):
        t0 = time.perf_counter()
        residual, done = _sweep(values, improve, cfg.gauss_seidel)
        backups += done
        improvements += 1
        threshold = max(cfg.tol, cfg.rel_tol * float(values[:, :s].abs().max()))
        # a changed action counts only if the previous one is worse by more than the tolerance
        # (changes among actions tied within it are rounding, not instability)
        changes = -1
        if prev_policy is not None:
            changes = int(((greedy_pol != prev_policy) & (gaps > threshold)).sum())
        prev_policy = greedy_pol.clone()
        record("improve64" if exact else "improve", residual, changes, t0)
        if residual <= threshold and changes == 0:
            if exact or cfg.precision == "float32":
                converged = True
                break
            exact = True  # mixed: the float32 iteration converged, refine in float64
            continue
        eval_backups += _evaluate(model, values, greedy_pol, cfg, exact, record)
    return SolveResult(
        values=values,
        policy=greedy_pol,
        converged=converged,
        residual=residual,
        improvements=improvements,
        backups=backups,
        eval_backups=eval_backups,
        solve_s=time.perf_counter() - start,
        history=history,
    )
