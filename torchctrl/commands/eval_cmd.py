"""``torchctrl eval``: a policy in the batched kinematic simulator, on both scenarios."""

from __future__ import annotations

import argparse

from torchctrl.commands._evaluation import (
    add_evaluation_arguments,
    evaluation_seeds,
    write_outputs,
)
from torchctrl.evaluate import BUILTIN_POLICIES, evaluate_policy, print_records, scenarios_from_arg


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
    add_evaluation_arguments(parser, default_seeds=100)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    seeds = evaluation_seeds(args, "eval")
    scenarios = scenarios_from_arg(args.scenario)
    records, rollouts = evaluate_policy(args.policy, scenarios, seeds)
    print_records(records, as_json=args.json)
    write_outputs(args, scenarios, records, rollouts)
    return 0
