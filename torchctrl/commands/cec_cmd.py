"""``torchctrl cec``: the receding-horizon CEC closed-loop on both scenarios, with the table."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from torchctrl.cec import CECConfig, CECPolicy
from torchctrl.evaluate import evaluate_policy, print_records, scenarios_from_arg
from torchctrl.io import atomic_write_json, provenance


def add_cec_arguments(parser: argparse.ArgumentParser) -> None:
    """The CEC options shared by ``torchctrl cec`` and ``torchctrl demos``."""
    defaults = CECConfig()
    group = parser.add_argument_group("CEC")
    group.add_argument("--solver", choices=("fatrop", "ipopt"), default=defaults.solver)
    group.add_argument(
        "--fallback-solver", choices=("fatrop", "ipopt", "none"), default=defaults.fallback_solver
    )
    group.add_argument("--horizon", type=int, default=defaults.horizon)
    group.add_argument(
        "--model",
        choices=("exact", "euler", "plant"),
        default=defaults.model,
        help="prediction model (default: the exact sinc arc)",
    )
    group.add_argument(
        "--margin",
        type=float,
        default=defaults.obstacle_margin,
        help="obstacle back-off δ₁ in metres",
    )
    group.add_argument(
        "--margin-growth",
        type=float,
        default=defaults.obstacle_margin_growth,
        help="tightening of δ per horizon stage (metres)",
    )
    group.add_argument(
        "--margin-profile",
        choices=("sqrt", "linear"),
        default=defaults.obstacle_margin_profile,
        help="how δ grows along the horizon: δ₁·√k or δ₁ + (k−1)·growth (capped)",
    )
    group.add_argument(
        "--margin-max",
        type=float,
        default=defaults.obstacle_margin_max,
        help="cap of the back-off δ in metres",
    )
    group.add_argument("--tol", type=float, default=defaults.tol)
    group.add_argument("--max-iter", type=int, default=defaults.max_iter)
    group.add_argument("--cold", action="store_true", help="disable the warm start")
    group.add_argument("--verbose-solver", action="store_true", help="solver output on")


def cec_config_from_args(args: argparse.Namespace) -> CECConfig:
    return CECConfig(
        horizon=args.horizon,
        model=args.model,
        solver=args.solver,
        fallback_solver=args.fallback_solver,
        tol=args.tol,
        max_iter=args.max_iter,
        warm_start=not args.cold,
        obstacle_margin=args.margin,
        obstacle_margin_growth=args.margin_growth,
        obstacle_margin_profile=args.margin_profile,
        obstacle_margin_max=args.margin_max,
        print_level=5 if args.verbose_solver else 0,
    )


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = subparsers.add_parser(
        "cec",
        help="run the receding-horizon CEC (CasADi) closed-loop and print the results table",
        description=(
            "Run the certainty-equivalent controller (one warm-started NLP solve per step, "
            "fatrop or IPOPT) over N noise seeds on each scenario (common random numbers) and "
            "print both tracking metrics, collisions, clearance and solve times. Solver "
            "failures fall back (fallback solver, shifted plan, safe control) and are counted."
        ),
    )
    parser.add_argument("--seeds", type=int, default=20, help="number of noise seeds")
    parser.add_argument("--first-seed", type=int, default=0, help="seeds are first..first+N-1")
    parser.add_argument(
        "--scenario",
        default="both",
        help="'both' (seed and course2025), a preset, a scenario file, or a comma list",
    )
    parser.add_argument("--json", action="store_true", help="print JSON instead of the table")
    parser.add_argument("--out", type=Path, help="also write the JSON records to this file")
    parser.add_argument(
        "--plot", type=Path, help="write trajectory PNGs (PATH with the scenario name added)"
    )
    add_cec_arguments(parser)
    parser.set_defaults(func=run)


def solve_stats(policy: CECPolicy) -> dict[str, Any]:
    """Per-solve timing and status counts of a CECPolicy after a run."""
    ms = policy.solve_times_ms()
    iters = np.array([s.iterations for row in policy.solutions for s in row])
    counts = dict(policy.counts)
    return {
        "solves": int(ms.size),
        "solve_ms": {
            "median": float(np.median(ms)),
            "p95": float(np.percentile(ms, 95)),
            "max": float(ms.max()),
        },
        "iterations": {"median": float(np.median(iters)), "max": int(iters.max())},
        "status_counts": counts,
        "failures": int(sum(v for k, v in counts.items() if k not in ("ok",))),
        "unhandled_failures": 0,
    }


def run(args: argparse.Namespace) -> int:
    if args.seeds < 1:
        raise SystemExit("torchctrl cec: --seeds must be ≥ 1")
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    config = cec_config_from_args(args)
    records, rollouts, scenarios = [], [], scenarios_from_arg(args.scenario)
    for scenario in scenarios:
        policy = CECPolicy(scenario, config)
        start = time.perf_counter()
        recs, rolls = evaluate_policy(("cec", policy), [scenario], seeds, latency_calls=0)
        recs[0]["cec"] = {**solve_stats(policy), "wall_s": time.perf_counter() - start}
        records += recs
        rollouts += rolls
    print_records(records, as_json=args.json)
    if not args.json:
        for rec in records:
            c = rec["cec"]
            print(
                f"{rec['scenario']}: {c['solves']} solves, per solve median "
                f"{c['solve_ms']['median']:.3f} ms, p95 {c['solve_ms']['p95']:.3f} ms, max "
                f"{c['solve_ms']['max']:.1f} ms; statuses {c['status_counts']}"
            )
    if args.out:
        cfg = {
            k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items() if k != "func"
        }
        atomic_write_json(
            args.out,
            {"config": cfg, "cec": config.__dict__, "records": records, "provenance": provenance()},
        )
    if args.plot:
        from torchctrl.plotting import plot_trajectories

        for scenario, rollout in zip(scenarios, rollouts, strict=True):
            target = args.plot.with_name(f"{args.plot.stem}_{scenario.name}{args.plot.suffix}")
            plot_trajectories(scenario, rollout, target, title=f"CEC on {scenario.name}")
            if not args.json:
                print(f"wrote {target}")
    return 0
