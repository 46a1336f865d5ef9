"""GPI's derived range and margins against the fixed ones; prints one JSON line per policy and
scenario (course/aligned errors, mean stage cost, colliding seeds, minimum clearance).

Runs (all γ = 0.9, the pipeline's setting; noise seeds 0 … N − 1 on the evaluation scenarios):
``1.25`` (the shipped ±1.25 m grid), ``auto`` (``GridConfig.xy_range="auto"``) on seed and
course2025; ``2x-fixed`` (today's 0.06 / 0.08 m margins), ``2x-derived`` (margins z·σ) and
``2x-derived-auto`` on the seed scenario with twice its noise (σ = 0.08, 0.08, 0.008).

Usage: python scripts/bench_gpi_margins.py RUN [--seeds 50] [--mdp-sigmas Z]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
from pathlib import Path

import torch

from torchctrl import metrics
from torchctrl.evaluate import scenarios_from_arg
from torchctrl.export import load_policy
from torchctrl.gpi import GpiConfig, GridConfig, MDPConfig, SolverConfig, train
from torchctrl.scenario import Scenario, preset
from torchctrl.sim import simulate


def mean_stage_cost(path: str, scenario: Scenario, seeds: int) -> float:
    """The stage cost on the aligned error and the applied control, mean over steps and seeds."""
    rollout = simulate(scenario, load_policy(path).module, list(range(seeds)))
    return float(metrics.mean_stage_cost(rollout).mean())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("run", choices=("1.25", "auto", "2x-fixed", "2x-derived", "2x-derived-auto"))
    p.add_argument("--seeds", type=int, default=50)
    p.add_argument("--mdp-sigmas", type=float, default=None, help="MDPConfig.margin_sigmas")
    args = p.parse_args()
    torch.set_num_threads(1)
    tmp = Path(tempfile.mkdtemp(prefix="gpi_margins_"))
    noisy = dataclasses.replace(preset("seed"), noise_std=(0.08, 0.08, 0.008), name="seed2x")
    noisy.to_file(tmp / "seed2x.toml")
    twice = {"scenario": str(tmp / "seed2x.toml"), "eval_scenarios": str(tmp / "seed2x.toml")}
    default = {"scenario": "seed", "eval_scenarios": "both"}
    runs = {
        "1.25": {**default, "grid": GridConfig(xy_range=1.25)},
        "auto": {**default, "grid": GridConfig(xy_range="auto")},
        "2x-fixed": {
            **twice,
            "grid": GridConfig(xy_range=1.25),
            "mdp": MDPConfig(collision_margin=0.06),
            "lookahead_margin": 0.08,
        },
        "2x-derived": {**twice, "grid": GridConfig(xy_range=1.25)},
        "2x-derived-auto": {**twice, "grid": GridConfig(xy_range="auto")},
    }
    changes = runs[args.run]
    if args.mdp_sigmas is not None:
        changes["mdp"] = MDPConfig(margin_sigmas=args.mdp_sigmas)
    config = GpiConfig(
        solver=SolverConfig(gamma=0.9),
        eval_seeds=args.seeds,
        compare_lookahead=False,
        verify=False,
        progress=False,
        out=str(tmp / "gpi.pt"),
        logdir=str(tmp / "runs"),
        **changes,
    )
    summary = train(config)
    for sc in scenarios_from_arg(config.eval_scenarios):
        m = summary["metrics"]["lookahead"][sc.name]
        row = {
            "run": args.run,
            "mdp_sigmas": args.mdp_sigmas,
            "scenario": sc.name,
            "seeds": args.seeds,
            "course_err_trans": round(m["course"]["err_trans"]["mean"], 2),
            "aligned_err_trans": round(m["aligned"]["err_trans"]["mean"], 2),
            "mean_stage_cost": round(mean_stage_cost(config.out, sc, args.seeds), 4),
            "colliding_seeds": m["collisions"]["seeds"],
            "min_clearance_m": round(m["min_clearance_m"]["min"], 4),
        }
        print(json.dumps(row))


if __name__ == "__main__":
    main()
