"""What the evaluating commands (``eval``, ``cec``) share: their options and their outputs."""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from torchctrl.io import atomic_write_json, provenance
from torchctrl.scenario import Scenario
from torchctrl.sim import Rollout


def add_evaluation_arguments(parser: argparse.ArgumentParser, default_seeds: int) -> None:
    """--seeds, --first-seed, --scenario, --json, --out, --plot."""
    parser.add_argument("--seeds", type=int, default=default_seeds, help="number of noise seeds")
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


def evaluation_seeds(args: argparse.Namespace, command: str) -> list[int]:
    """The seeds first_seed … first_seed + seeds − 1; fails clearly for --seeds < 1."""
    if args.seeds < 1:
        raise SystemExit(f"torchctrl {command}: --seeds must be ≥ 1")
    return list(range(args.first_seed, args.first_seed + args.seeds))


def write_outputs(
    args: argparse.Namespace,
    scenarios: Sequence[Scenario],
    records: Sequence[dict[str, Any]],
    rollouts: Sequence[Rollout],
    extra: Mapping[str, Any] | None = None,
) -> None:
    """``--out``: the records with the command's configuration and provenance;
    ``--plot``: one trajectory PNG per scenario."""
    if args.out:
        config = {
            k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items() if k != "func"
        }
        atomic_write_json(
            args.out,
            {
                "config": config,
                **dict(extra or {}),
                "records": list(records),
                "provenance": provenance(),
            },
        )
    if args.plot:
        from torchctrl.plotting import plot_trajectories

        for scenario, rollout, record in zip(scenarios, rollouts, records, strict=True):
            target = args.plot.with_name(f"{args.plot.stem}_{scenario.name}{args.plot.suffix}")
            plot_trajectories(
                scenario, rollout, target, title=f"{record['policy']} on {scenario.name}"
            )
            if not args.json:
                print(f"wrote {target}")
