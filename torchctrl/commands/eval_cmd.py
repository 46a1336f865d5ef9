"""``torchctrl eval``: a policy in the batched kinematic simulator, on both scenarios."""

from __future__ import annotations

import argparse
from pathlib import Path

from torchctrl.evaluate import BUILTIN_POLICIES, evaluate_policy, print_records, scenarios_from_arg
from torchctrl.io import atomic_write_json, provenance
from torchctrl.plotting import plot_trajectories


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = subparsers.add_parser(
        "eval",
        help="evaluate a policy (built-in or exported .pt file) in the kinematic simulator",
        description=(
            "Run a policy closed-loop over N noise seeds (the same noise for every policy: "
            "common random numbers) and print both tracking metrics (course and aligned), "
            "collisions of the robot disc, clearance, effort and controller time."
        ),
    )
    parser.add_argument(
        "--policy",
        default="baseline",
        help=f"built-in {list(BUILTIN_POLICIES)} or a path to an exported policy file",
    )
    parser.add_argument("--seeds", type=int, default=100, help="number of noise seeds")
    parser.add_argument("--first-seed", type=int, default=0, help="seeds are first..first+N-1")
    parser.add_argument(
        "--scenario",
        default="both",
        help="'both' (seed and course2025), a preset, a scenario file, or a comma list",
    )
    parser.add_argument("--json", action="store_true", help="print JSON instead of the table")
    parser.add_argument("--out", type=Path, help="also write the JSON record to this file")
    parser.add_argument(
        "--plot", type=Path, help="write trajectory PNGs (PATH with the scenario name added)"
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.seeds < 1:
        raise SystemExit("torchctrl eval: --seeds must be ≥ 1")
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    scenarios = scenarios_from_arg(args.scenario)
    records, rollouts = evaluate_policy(args.policy, scenarios, seeds)
    print_records(records, as_json=args.json)
    if args.out:
        config = {
            k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items() if k != "func"
        }
        atomic_write_json(
            args.out, {"config": config, "records": records, "provenance": provenance()}
        )
    if args.plot:
        for scenario, rollout, record in zip(scenarios, rollouts, records, strict=True):
            target = args.plot.with_name(f"{args.plot.stem}_{scenario.name}{args.plot.suffix}")
            plot_trajectories(
                scenario, rollout, target, title=f"{record['policy']} on {scenario.name}"
            )
            if not args.json:
                print(f"wrote {target}")
    return 0
