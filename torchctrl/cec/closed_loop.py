"""The CEC's closed loop over many noise seeds, one seed per task, on local processes or Ray.

Each CEC row is independent of the others (its own controller and warm start), so a seed's
trajectory is the same whether it runs alone, in a batch, in a pool process or on a Ray actor."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from torchctrl.cec.config import CECConfig
from torchctrl.cec.controller import CECPolicy, Guide, cec_guide
from torchctrl.metrics import timing_stats
from torchctrl.parallel import ParallelConfig, parallel_map
from torchctrl.scenario import Scenario
from torchctrl.sim import Rollout, concat_rollouts, simulate

Solve = tuple[float, int, str]  # (wall ms, solver iterations, status) of one step


def noise_free_cec_rollout(
    scenario: Scenario,
    steps: int | None = None,
    config: CECConfig | None = None,
    guide: Guide = None,
) -> Rollout:
    """A :class:`CECPolicy` (``config``, default the default; ``guide`` if already solved) in
    closed loop on the scenario's plant without noise, for ``steps`` (default: the episode's)
    from the initial state: one row (B = 1)."""
    import torch

    from torchctrl.plant import KinematicPlant
    from torchctrl.sim import closed_loop

    steps = scenario.episode_steps if steps is None else steps
    noise = torch.zeros(1, steps, 3, dtype=torch.float64)
    policy = CECPolicy(scenario, config, record=False, guide=guide)
    return closed_loop(KinematicPlant(scenario), policy, [0], steps, noise=noise)


def _seed_worker(
    args: tuple[list[dict[str, Any]], CECConfig, int | None, list[Guide]],
) -> Callable[[tuple[int, int]], tuple[Rollout, list[Solve]]]:
    """A process's runner of one (scenario index, seed): one CECPolicy (one compiled NLP) per
    scenario and process, built when the process first meets the scenario, with the guide its
    parent solved (:func:`~torchctrl.cec.controller.cec_guide`)."""
    scenarios, steps, guides = [Scenario.from_dict(sc) for sc in args[0]], args[2], args[3]
    policies: dict[int, CECPolicy] = {}

    def run(item: tuple[int, int]) -> tuple[Rollout, list[Solve]]:
        index, seed = item
        if index not in policies:
            policies[index] = CECPolicy(scenarios[index], args[1], guide=guides[index])
        policy = policies[index]
        rollout = simulate(scenarios[index], policy, [seed], steps)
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
    return simulate_cec_scenarios([scenario], config, seeds, parallel, steps, on_seed)[0]


def simulate_cec_scenarios(
    scenarios: Sequence[Scenario],
    config: CECConfig | None,
    seeds: Sequence[int],
    parallel: ParallelConfig | None = None,
    steps: int | None = None,
    on_seed: Callable[[Any], None] | None = None,
) -> list[tuple[Rollout, dict[str, Any]]]:
    """:func:`simulate_cec` of each scenario on the same seeds, all (scenario, seed) tasks in one
    pool (a pool's start, with its solver builds, costs seconds)."""
    config = config or CECConfig()
    guides = [cec_guide(sc, config) for sc in scenarios]
    args = ([sc.to_dict() for sc in scenarios], config, steps, guides)
    where = parallel or ParallelConfig(workers=1)
    items = [(i, int(seed)) for i in range(len(scenarios)) for seed in seeds]
    results = parallel_map(_seed_worker, args, items, where, on_seed)
    out = []
    for i in range(len(scenarios)):
        mine = results[i * len(seeds) : (i + 1) * len(seeds)]
        rollout = concat_rollouts([r for r, _ in mine])
        out.append((rollout, solve_stats([solve for _, row in mine for solve in row])))
    return out
