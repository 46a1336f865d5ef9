"""Benchmark of the pools behind the pipeline's CEC work, on one scenario and its other-plant twin.

Prints one JSON object. Each entry runs the earlier way (``baseline``) and the pooled one in the
same run, alternating, ``--repeats`` times, and gives their wall seconds (median and p95), the
ratio baseline ÷ pooled of the medians, and whether the two give the same results, bit for bit:

* ``reference_scores``: the distillation's CEC reference summary on ``--eval-seeds`` seeds ×
  both scenarios, in this process (``closed_loop_summary`` of a batched CECPolicy) against
  ``cec_summary`` on ``--workers`` processes;
* ``mujoco_cec``: the CEC in MuJoCo on ``--mujoco-seeds`` seeds, batched in this process
  against ``simulate_mujoco_cec`` on the workers;
* ``dagger``: ``--rounds`` DAgger rounds of ``--dagger-seeds`` seeds × both scenarios, a pool
  per round (``collect_dagger(parallel=…)``, as before) against one ``dagger_pool`` for all.

The learner is ``--learner`` (a policy file, e.g. a pipeline's ``mlp_distilled.pt``; default the
course's baseline controller). Usage: ``python scripts/bench_pools.py [--scenario S] [--quick]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch


def _timed(run: Callable[[], Any]) -> tuple[float, Any]:
    start = time.perf_counter()
    out = run()
    return time.perf_counter() - start, out


def _compare(
    baseline: Callable[[], Any], pooled: Callable[[], Any], same: Callable[[Any, Any], bool], n: int
) -> dict[str, Any]:
    """Alternate the two ``n`` times: wall seconds (median, p95), ratio, equal results."""
    times: dict[str, list[float]] = {"baseline": [], "pooled": []}
    equal = True
    for _ in range(n):
        t_base, base = _timed(baseline)
        t_pool, pool = _timed(pooled)
        times["baseline"].append(t_base)
        times["pooled"].append(t_pool)
        equal = equal and same(base, pool)
    stats = {
        name: {"median_s": float(np.median(ts)), "p95_s": float(np.percentile(ts, 95)), "n": n}
        for name, ts in times.items()
    }
    ratio = stats["baseline"]["median_s"] / stats["pooled"]["median_s"]
    return {**stats, "baseline_over_pooled": ratio, "same_results": equal}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="seed", help="preset or scenario file")
    parser.add_argument("--learner", default="baseline", help="DAgger's learner (a policy file)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--eval-seeds", type=int, default=16)
    parser.add_argument("--mujoco-seeds", type=int, default=10)
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--dagger-seeds", type=int, default=12)
    parser.add_argument("--quick", action="store_true", help="a 40-step episode, fewer seeds")
    args = parser.parse_args(argv)

    from torchctrl.cec import CECPolicy
    from torchctrl.distill.config import DistillConfig
    from torchctrl.distill.data import collect_dagger, dagger_pool
    from torchctrl.distill.train import cec_summary, closed_loop_summary
    from torchctrl.evaluate import other_plant_twin
    from torchctrl.io import provenance
    from torchctrl.mujoco_sim.evaluate import simulate_mujoco, simulate_mujoco_cec
    from torchctrl.parallel import ParallelConfig
    from torchctrl.scenario import load_scenario
    from torchctrl.sim import as_policy

    scenario = load_scenario(args.scenario)
    if args.quick:
        scenario = scenario.replace(episode_steps=40)
        args.eval_seeds, args.mujoco_seeds, args.rounds, args.dagger_seeds = 4, 2, 2, 2
    scenarios = [scenario, other_plant_twin(scenario)]
    teacher = DistillConfig().teacher()
    where = ParallelConfig(workers=args.workers)
    eval_seeds = list(range(30_000, 30_000 + args.eval_seeds))
    mujoco_seeds = list(range(args.mujoco_seeds))
    learner = as_policy(args.learner, scenario).policy
    out: dict[str, Any] = {
        "scenario": scenario.name,
        "guide": teacher.guide_mode(scenario),
        "workers": args.workers,
        "provenance": provenance(),
    }

    def reference_here() -> Any:
        pairs = [(sc, CECPolicy(sc, teacher, record=False)) for sc in scenarios]
        return closed_loop_summary("cec", pairs, eval_seeds)

    def same_summary(a: Any, b: Any) -> bool:
        rows = zip(a["rollouts"], b["rollouts"], strict=True)
        return a["per_scenario"] == b["per_scenario"] and all(
            torch.equal(x.states, y.states) for x, y in rows
        )

    out["reference_scores"] = _compare(
        reference_here,
        lambda: cec_summary(scenarios, teacher, eval_seeds, where),
        same_summary,
        args.repeats,
    )

    def mujoco_here() -> Any:
        return simulate_mujoco(scenario, CECPolicy(scenario, record=False), mujoco_seeds)

    out["mujoco_cec"] = _compare(
        mujoco_here,
        lambda: simulate_mujoco_cec(scenario, None, mujoco_seeds, where),
        lambda a, b: (
            torch.equal(a.rollout.states, b.rollout.states) and torch.equal(a.contacts, b.contacts)
        ),
        args.repeats,
    )

    def rounds(pool: Any) -> list[Any]:
        labels = []
        for r in range(args.rounds):
            seeds = list(
                range(20_000 + r * args.dagger_seeds, 20_000 + (r + 1) * args.dagger_seeds)
            )
            options = {"pool": pool} if pool is not None else {"parallel": where}
            data, _ = collect_dagger(scenarios, learner, seeds, 0.0, teacher, False, **options)
            labels.append(data)
        return labels

    def one_pool() -> list[Any]:
        with dagger_pool(scenarios, 0.0, teacher, where) as pool:
            return rounds(pool)

    def same_labels(a: list[Any], b: list[Any]) -> bool:
        return all(
            torch.equal(x.states, y.states) and torch.equal(x.controls, y.controls)
            for x, y in zip(a, b, strict=True)
        )

    out["dagger"] = _compare(lambda: rounds(None), one_pool, same_labels, args.repeats)
    out["dagger"].update(rounds=args.rounds, seeds_per_round=args.dagger_seeds)
    json.dump(out, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
