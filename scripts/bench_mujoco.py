"""Benchmark: wall time of one 240-step MuJoCo episode on one core (target ≤ 5 s).

Runs the exported course baseline (or ``--policy FILE``) for ``--episodes`` single-seed
episodes on the MuJoCo robot and, as the baseline measured in the same run, in the kinematic
simulator. Prints one JSON object: per-episode seconds (median, p95, max) for both, the share
spent in MuJoCo stepping, and MuJoCo steps per second.

    python scripts/bench_mujoco.py [--episodes 5] [--policy checkpoints/gpi.pt]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from torchctrl.export import load_policy, policy_meta, save_policy
from torchctrl.io import provenance
from torchctrl.metrics import timing_stats
from torchctrl.mujoco_sim.evaluate import simulate_mujoco
from torchctrl.policies import ProportionalPolicy
from torchctrl.scenario import load_scenario
from torchctrl.sim import simulate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--policy", type=Path, help="policy file (default: exported baseline)")
    parser.add_argument("--scenario", default="seed")
    args = parser.parse_args()
    torch.set_num_threads(1)
    scenario = load_scenario(args.scenario)
    with tempfile.TemporaryDirectory() as tmp:
        path = args.policy
        if path is None:
            path = Path(tmp) / "baseline.pt"
            save_policy(ProportionalPolicy(scenario), path, policy_meta("baseline", scenario, {}))
        policy = load_policy(path).module
        simulate_mujoco(scenario.replace(episode_steps=5), policy, [0])  # warm-up
        mj_s, physics_s, kin_s = [], [], []
        for seed in range(args.episodes):
            start = time.perf_counter()
            result = simulate_mujoco(scenario, policy, [seed])
            mj_s.append(time.perf_counter() - start)
            physics_s.append(result.physics_s)
            start = time.perf_counter()
            simulate(scenario, policy, [seed])
            kin_s.append(time.perf_counter() - start)
        substeps = result.substeps * scenario.episode_steps
    out = {
        "benchmark": "mujoco_episode",
        "policy": str(args.policy or "baseline (exported)"),
        "scenario": scenario.name,
        "steps": scenario.episode_steps,
        "mujoco_substeps_per_episode": substeps,
        "timestep_s": result.robot.timestep,
        "threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "mujoco_episode_s": timing_stats(mj_s, 1.0),
        "mujoco_physics_s": timing_stats(physics_s, 1.0),
        "mujoco_steps_per_s": float(substeps / np.median(physics_s)),
        "baseline_kinematic_episode_s": timing_stats(kin_s, 1.0),
        "target_s": 5.0,
        "meets_target": bool(np.percentile(mj_s, 95) <= 5.0),
        "provenance": provenance(),
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
