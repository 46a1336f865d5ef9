"""Benchmark: the batched closed-loop simulator against a plain per-seed loop.

Prints one JSON object. Both runs simulate the same seeds with the same policy in the same
process, so the ratio (``speedup_vs_loop``) is meaningful on a noisy machine; absolute times
are not. Each variant is repeated and the median and p95 wall times are reported.

    python scripts/bench_sim.py --seeds 100 --repeats 5
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from torchctrl.io import provenance
from torchctrl.policies import ProportionalPolicy
from torchctrl.scenario import load_scenario
from torchctrl.sim import simulate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="course2025")
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    scenario = load_scenario(args.scenario)
    policy = torch.jit.script(ProportionalPolicy(scenario))
    seeds = list(range(args.seeds))

    def batched() -> torch.Tensor:
        return simulate(scenario, policy, seeds).states

    def loop() -> torch.Tensor:
        return torch.cat([simulate(scenario, policy, [s]).states for s in seeds])

    batched(), loop()  # warm-up (TorchScript profiling runs)
    times: dict[str, list[float]] = {"batched": [], "loop": []}
    for _ in range(args.repeats):
        for name, fn in (("batched", batched), ("loop", loop)):
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    same = bool(torch.allclose(batched(), loop(), rtol=0, atol=1e-12))
    med = {k: float(np.median(v)) for k, v in times.items()}
    steps = args.seeds * scenario.episode_steps
    print(
        json.dumps(
            {
                "scenario": scenario.name,
                "seeds": args.seeds,
                "steps_per_seed": scenario.episode_steps,
                "batched_median_s": med["batched"],
                "batched_p95_s": float(np.percentile(times["batched"], 95)),
                "loop_median_s": med["loop"],
                "loop_p95_s": float(np.percentile(times["loop"], 95)),
                "batched_steps_per_s": steps / med["batched"],
                "speedup_vs_loop": med["loop"] / med["batched"],
                "same_trajectories": same,
                "torch_threads": torch.get_num_threads(),
                **provenance(),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
