"""The CEC's closed loop over many noise seeds, one seed per task, on local processes or Ray.

Each CEC row is independent of the others (its own controller and warm start), so a seed's
trajectory is the same whether it runs alone, in a batch, in a pool process or on a Ray actor."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from torchctrl.cec.config import CECConfig
from torchctrl.cec.controller import CECPolicy
from torchctrl.metrics import timing_stats
from torchctrl.parallel import ParallelConfig, parallel_map
from torchctrl.scenario import Scenario
from torchctrl.sim import Rollout, concat_rollouts, simulate

Solve = tuple[float, int, str]  # (wall ms, solver iterations, status) of one step


def _seed_worker(
    args: tuple[dict[str, Any], CECConfig, int | None],
) -> Callable[[int], tuple[Rollout, list[Solve]]]:
    """A process's runner of one seed: one CECPolicy (one compiled NLP) per process."""
    scenario, steps = Scenario.from_dict(args[0]), args[2]
    policy = CECPolicy(scenario, args[1])

    def run(seed: int) -> tuple[Rollout, list[Solve]]:
        rollout = simulate(scenario, policy, [seed], steps)
        row = policy.solutions[0]
        return rollout, [(s.solve_ms, s.iterations, s.status) for s in row]

    return run


def solve_stats(solves: Sequence[Solve]) -> dict[str, Any]:
    """Per-solve timing (ms: median, p95, max, n), iterations, status counts and ``failures``
    (solves whose status is not ``ok``) of a run's steps."""
    ms = np.array([s[0] for s in solves], dtype=float)
    iterations = np.array([s[1] for s in solves])
    counts = dict(Counter(s[2] for s in solves))
    return {
        "solves": int(ms.size),
        "solve_ms": timing_stats(ms, 1.0),
        "iterations": {"median": float(np.median(iterations)), "max": int(iterations.max())},
        "status_counts": counts,
        "failures": int(sum(v for k, v in counts.items() if k != "ok")),
    }


def simulate_cec(
    scenario: Scenario,
    config: CECConfig | None,
    seeds: Sequence[int],
    parallel: ParallelConfig | None = None,
    steps: int | None = None,
    on_seed: Callable[[Any], None] | None = None,
) -> tuple[Rollout, dict[str, Any]]:
    """(rollout of every seed in order, :func:`solve_stats`) of the CEC on the scenario's
    kinematic plant (``steps``: default the episode), a task per seed where ``parallel`` says
    (default: in this process)."""
    args = (scenario.to_dict(), config or CECConfig(), steps)
    where = parallel or ParallelConfig(workers=1)
    results = parallel_map(_seed_worker, args, [int(s) for s in seeds], where, on_seed)
    rollout = concat_rollouts([r for r, _ in results])
    return rollout, solve_stats([solve for _, row in results for solve in row])
