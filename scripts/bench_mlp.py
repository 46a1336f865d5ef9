"""Latency of the distilled MLP policy vs the CEC's per-step solve, measured in the same run.

Prints one JSON object (times: median and p95):

* ``single_state_us``: one state per call, 1 torch thread, on the states of a closed-loop
  rollout: the TorchScript file (``mlp.pt``, loaded through the policy contract), the
  ``torch.export`` program beside it (``mlp.pt2``, no input validation, run as the FX
  module that ``torch.export.load(...).module()`` returns) and, to attribute the cost, the
  same architecture with random weights: an empty TorchScript call, the TrackingPolicy base
  class alone (input checks, NaN guard and clamp around a trivial ``act``), the unfused
  MLPPolicy and the fused one (the exported form). Measured in interleaved blocks.
* ``batch4096_ms_{1,2}thread``: a batch of 4096 states per call.
* ``cec_step_ms``: the CEC's warm-started per-step solve along its own closed loop (the
  baseline), same machine, same run.

Usage: ``python scripts/bench_mlp.py [--policy checkpoints/mlp.pt] [--calls 3000]``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchctrl.cec import CECController
from torchctrl.distill.config import NetworkConfig
from torchctrl.distill.network import FusedMLPPolicy, MLPPolicy, load_pt2
from torchctrl.evaluate import time_interleaved
from torchctrl.export import load_policy
from torchctrl.metrics import timing_stats
from torchctrl.model import dynamics
from torchctrl.policies.base import TrackingPolicy
from torchctrl.scenario import Scenario
from torchctrl.sim import simulate


class _BaseOnly(TrackingPolicy):
    """The base class's forward (checks, NaN guard, clamp) around a trivial act."""

    def act(self, state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        return state[:, :2]


class _Nothing(torch.nn.Module):
    def forward(self, state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        return state


def _interleaved(
    candidates: dict[str, tuple[Any, list[tuple[torch.Tensor, torch.Tensor]]]], calls: int
) -> dict[str, list[float]]:
    """:func:`torchctrl.evaluate.time_interleaved` in 10 rounds, after up to 400 warm-up calls."""
    return time_interleaved(candidates, calls, rounds=10, warmup=2 * min(200, calls))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--policy", type=Path, default=Path("checkpoints/mlp.pt"))
    parser.add_argument("--calls", type=int, default=3000, help="single-state calls")
    parser.add_argument("--batch-calls", type=int, default=200, help="batch calls")
    parser.add_argument("--cec-steps", type=int, default=240, help="CEC solves")
    args = parser.parse_args()

    loaded = load_policy(args.policy)
    scenario = loaded.scenario
    policy = loaded.module
    pt2, _ = load_pt2(args.policy.with_suffix(".pt2"))
    torch.set_num_threads(1)
    rollout = simulate(scenario, policy, [0])
    visited = rollout.states[0, :-1].to(torch.float32)
    singles = [(visited[i : i + 1], torch.tensor([i])) for i in range(visited.shape[0])]
    gen = torch.Generator().manual_seed(0)
    big = visited[torch.randint(0, visited.shape[0], (4096,), generator=gen)]
    big = big + 0.05 * torch.randn(4096, 3, generator=gen)
    batch = [(big, torch.randint(0, 240, (4096,), generator=gen))]

    result: dict[str, Any] = {
        "policy": str(args.policy),
        "cpu_count": os.cpu_count(),
        "load_average_1min_at_start": os.getloadavg()[0],
        "torch": torch.__version__,
    }
    net = loaded.meta["training"].get("network", {})
    cfg = NetworkConfig(
        ref_offsets=tuple(net.get("ref_offsets", NetworkConfig().ref_offsets)),
        hidden=tuple(net.get("hidden", NetworkConfig().hidden)),
        activation=net.get("activation", NetworkConfig().activation),
    )
    plain = MLPPolicy(scenario, cfg).eval()
    components = {
        "empty_torchscript_call": _Nothing(),
        "base_class_only": _BaseOnly(scenario),
        "mlp_unfused_random_weights": plain,
        "mlp_fused_random_weights": FusedMLPPolicy(plain),
    }
    singles_candidates: dict[str, tuple[Any, list[tuple[torch.Tensor, torch.Tensor]]]] = {
        "mlp.pt": (policy, singles),
        "mlp.pt2": (pt2, singles),
    }
    for name, module in components.items():
        singles_candidates[name] = (torch.jit.freeze(torch.jit.script(module.eval())), singles)
    single = _interleaved(singles_candidates, args.calls)
    result["single_state_us"] = {name: timing_stats(v, 1e6) for name, v in single.items()}
    for threads in (1, 2):
        torch.set_num_threads(threads)
        timed = _interleaved({"mlp.pt": (policy, batch), "mlp.pt2": (pt2, batch)}, args.batch_calls)
        result[f"batch4096_ms_{threads}thread"] = {
            name: timing_stats(v, 1e3) for name, v in timed.items()
        }
    torch.set_num_threads(1)

    cec = CECController(Scenario.from_dict(loaded.meta["scenario"]))
    x = np.array(scenario.initial_state)
    solve_s = []
    for k in range(args.cec_steps):
        start = time.perf_counter()
        sol = cec.solve(x, k)
        solve_s.append(time.perf_counter() - start)
        x = np.asarray(dynamics(x, sol.u, scenario.dt, scenario.plant), dtype=float)
    result["cec_step_ms"] = timing_stats(solve_s, 1e3)
    mlp_single = result["single_state_us"]["mlp.pt"]["median"]
    result["speedup_single_median"] = result["cec_step_ms"]["median"] * 1e3 / mlp_single
    best_batch = min(result[f"batch4096_ms_{t}thread"]["mlp.pt"]["median"] for t in (1, 2))
    result["targets"] = {
        "single_us_median_le_50": mlp_single <= 50.0,
        "batch4096_ms_median_le_2": best_batch <= 2.0,
    }
    result["load_average_1min_at_end"] = os.getloadavg()[0]
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
