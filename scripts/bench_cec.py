"""Benchmark of the CEC: solve time, failures, tracking, the report's baseline, demos/s.

Prints one JSON object. Measured in the same run:

* the CEC (default configuration: fatrop, warm start) closed-loop over ``--seeds`` noise
  seeds on ``course2025`` (course and aligned metrics, collisions, per-solve times, statuses);
* the report's approach (:class:`torchctrl.cec.report_baseline.ReportCEC`: a new Opti NLP
  every step, cold start, IPOPT) on the first ``--baseline-seeds`` of the same seeds for
  ``--baseline-steps`` steps; ``speedup_vs_baseline`` = its median / the CEC's median on the
  same seeds and steps;
* the warm-start ablation: the CEC cold-started every step, and warm IPOPT instead of fatrop,
  on the first ``--ablation-seeds`` seeds (speed and tracking);
* ``demos_per_s``: labelled states per second of :func:`torchctrl.cec.demos.generate_demos`
  with ``--workers`` processes (wall time including the worker start-up).

Usage: ``python scripts/bench_cec.py [--seeds 100] [--quick]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import numpy as np


def _cec_run(scenario: Any, config: Any, seeds: list[int]) -> tuple[dict[str, Any], Any]:
    from torchctrl.cec import CECPolicy
    from torchctrl.metrics import summarize
    from torchctrl.sim import simulate

    policy = CECPolicy(scenario, config)
    start = time.perf_counter()
    rollout = simulate(scenario, policy, seeds)
    wall = time.perf_counter() - start
    rec = summarize(rollout, "cec")
    ms = policy.solve_times_ms()
    cpu = policy.solve_times_ms(cpu=True)
    iters = np.array([s.iterations for row in policy.solutions for s in row])
    counts = dict(policy.counts)
    out = {
        "seeds": len(seeds),
        "solves": int(ms.size),
        "median_ms": float(np.median(ms)),
        "p95_ms": float(np.percentile(ms, 95)),
        "max_ms": float(ms.max()),
        "cpu_median_ms": float(np.median(cpu)),
        "cpu_p95_ms": float(np.percentile(cpu, 95)),
        "cpu_max_ms": float(cpu.max()),
        "mean_iterations": float(iters.mean()),
        "status_counts": counts,
        "failures": int(sum(v for k, v in counts.items() if k != "ok")),
        "restarts": dict(policy.restarts),
        "course": {m: rec["course"][m] for m in ("err_trans", "err_rot")},
        "aligned": {m: rec["aligned"][m] for m in ("err_trans", "err_rot")},
        "collision_seeds": rec["collisions"]["seeds"],
        "collision_steps": rec["collisions"]["steps"],
        "min_clearance_m": rec["min_clearance_m"]["min"] if rec["min_clearance_m"] else None,
        "wall_s": wall,
    }
    return out, policy


def _args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="course2025")
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--baseline-seeds", type=int, default=1)
    parser.add_argument("--baseline-steps", type=int, default=240)
    parser.add_argument("--ablation-seeds", type=int, default=10)
    parser.add_argument("--demo-episodes", type=int, default=48)
    parser.add_argument("--demo-steps", type=int, default=100)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="small sizes (smoke test)")
    args = parser.parse_args(argv)
    if args.quick:
        args.seeds, args.baseline_steps, args.ablation_seeds = 4, 10, 2
        args.demo_episodes, args.demo_steps = 4, 50
    return args


def _baseline(
    scenario: Any, config: Any, policy: Any, seeds: list[int], steps: int
) -> dict[str, Any]:
    """The report's approach on the same (first) seeds and steps as the CEC's main run."""
    from torchctrl.cec.report_baseline import ReportCEC
    from torchctrl.metrics import summarize
    from torchctrl.sim import simulate

    baseline = ReportCEC(scenario, horizon=config.horizon, discount=config.discount)
    base_rec = summarize(simulate(scenario, baseline, seeds, steps=steps), "report-cec")
    base_ms = np.array(baseline.solve_ms)
    ours_same = np.array(
        [s.solve_ms for row in policy.solutions[: len(seeds)] for s in row[:steps]]
    )
    return {
        "baseline": "report approach: new Opti NLP every step, cold start (zeros), IPOPT, hard constraints",
        "baseline_seeds": seeds,
        "baseline_steps": steps,
        "baseline_median_ms": float(np.median(base_ms)),
        "baseline_p95_ms": float(np.percentile(base_ms, 95)),
        "baseline_failures": int(baseline.counts.get("failed", 0)),
        "baseline_collision_steps": base_rec["collisions"]["steps"],
        "cec_median_ms_same_seeds_steps": float(np.median(ours_same)),
        "speedup_vs_baseline": float(np.median(base_ms) / np.median(ours_same)),
    }


def _brief(run: dict[str, Any]) -> dict[str, Any]:
    keys = ("median_ms", "p95_ms", "cpu_median_ms", "mean_iterations", "failures")
    return {
        **{k: run[k] for k in (*keys, "collision_seeds")},
        "course_err_trans": run["course"]["err_trans"]["mean"],
        "course_err_rot": run["course"]["err_rot"]["mean"],
        "aligned_err_trans": run["aligned"]["err_trans"]["mean"],
        "aligned_err_rot": run["aligned"]["err_rot"]["mean"],
    }


def _ablation(scenario: Any, config: Any, policy: Any, seeds: list[int]) -> dict[str, Any]:
    """Warm-start and solver ablations on the first seeds."""
    from torchctrl.cec import CECConfig

    in_main = [s.solve_ms for row in policy.solutions[: len(seeds)] for s in row]
    cold, _ = _cec_run(scenario, CECConfig(warm_start=False), seeds)
    ipopt, _ = _cec_run(scenario, CECConfig(solver="ipopt", fallback_solver="fatrop"), seeds)
    warm_same, _ = _cec_run(scenario, config, seeds)
    return {
        "ablation_seeds": len(seeds),
        "ablation": {
            "warm_fatrop": _brief(warm_same),
            "cold_fatrop": _brief(cold),
            "warm_ipopt": _brief(ipopt),
            "warm_fatrop_in_main_run_median_ms": float(np.median(in_main)),
        },
    }


def _demos(args: argparse.Namespace, config: Any) -> dict[str, Any]:
    """Labelled states per second of the demonstrations on the workers."""
    from torchctrl.cec.demos import DemoConfig, generate_demos

    demo_cfg = DemoConfig(
        scenario=args.scenario,
        episodes=args.demo_episodes,
        steps=args.demo_steps,
        workers=args.workers,
        cec=config,
    )
    summary = generate_demos(demo_cfg, progress=False).summary
    kept = (
        "samples",
        "episodes",
        "wall_s",
        "workers",
        "worker_cpu_s",
        "states_per_cpu_s",
        "status_counts",
        "solve_ms",
    )
    return {
        "demos_per_s": summary["states_per_s"],
        "demos_projected_per_s": summary["projected_states_per_s"],
        "demos_note": "demos_per_s: measured wall rate with the workers (incl. start-up) on this shared machine; demos_projected_per_s: workers x labelled states per worker CPU-second (dedicated cores)",
        "demos": {k: summary[k] for k in kept},
    }


def main(argv: list[str] | None = None) -> int:
    args = _args(argv)
    import torch

    from torchctrl.cec import CECConfig
    from torchctrl.io import provenance
    from torchctrl.scenario import load_scenario

    torch.set_num_threads(1)
    scenario = load_scenario(args.scenario)
    seeds = list(range(args.seeds))
    config = CECConfig()
    main_run, policy = _cec_run(scenario, config, seeds)
    copied = (
        *("median_ms", "p95_ms", "max_ms"),
        *("cpu_median_ms", "cpu_p95_ms", "cpu_max_ms"),
        *("failures", "status_counts", "restarts", "seeds", "solves", "mean_iterations"),
    )
    result = {
        "bench": "cec",
        "scenario": scenario.name,
        "metric_note": "course: x_{k+1} vs r_k (report Table I); aligned: x_k vs r_k; sums over 240 steps, mean over seeds",
        "config": config.__dict__,
        "timing_note": "median/p95/max_ms: wall time per CEC step (what the targets are on); cpu_*: thread CPU time of the same steps (excludes time the shared machine gave to other processes)",
        **{k: main_run[k] for k in copied},
        "course_err_trans": main_run["course"]["err_trans"],
        "course_err_rot": main_run["course"]["err_rot"],
        "aligned_err_trans": main_run["aligned"]["err_trans"],
        "aligned_err_rot": main_run["aligned"]["err_rot"],
        **{k: main_run[k] for k in ("collision_seeds", "collision_steps", "min_clearance_m")},
        **_baseline(scenario, config, policy, seeds[: args.baseline_seeds], args.baseline_steps),
        **_ablation(scenario, config, policy, seeds[: args.ablation_seeds]),
        **_demos(args, config),
        "provenance": json.loads(json.dumps(provenance(), default=str)),
    }
    json.dump(result, sys.stdout, indent=2, default=str)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
