"""``torchctrl cec``: the receding-horizon CEC closed-loop on both scenarios, with the table."""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from torchctrl.cec import CECConfig, CECPolicy
from torchctrl.commands._evaluation import (
    add_evaluation_arguments,
    evaluation_seeds,
    write_outputs,
)
from torchctrl.evaluate import evaluate_policy, print_records, scenarios_from_arg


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
    add_evaluation_arguments(parser, default_seeds=20)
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
    seeds = evaluation_seeds(args, "cec")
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
    write_outputs(args, scenarios, records, rollouts, extra={"cec": config.__dict__})
    return 0
