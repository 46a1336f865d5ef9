"""Benchmark: single-state and batch calls of exported policy files, timed side by side.

Prints one JSON object. Every file is loaded through the policy contract (plain
``torch.jit.load``) and called in interleaved rounds, so a load burst on a shared machine
hits all files alike: compare a new export against an older one (or against the baseline)
by their ratio, which is meaningful on a noisy machine; the absolute times are not.

* ``single_state_us``: one state per call along a closed loop of the first file's scenario
  (seed 0), 1 torch thread (the setting for a control loop), median / p95 / max.
* ``batch_ms``: ``--batch`` states per call (states near that loop, random k), 1 and 2 threads.
* ``ratio_to_first``: every file's medians over the first file's.

    git show HEAD~1:checkpoints/gpi.pt > /tmp/gpi_before.pt
    python scripts/bench_policies.py /tmp/gpi_before.pt checkpoints/gpi.pt
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Any

import torch

from torchctrl.evaluate import measure_latencies, time_interleaved
from torchctrl.export import load_policy
from torchctrl.io import provenance
from torchctrl.metrics import timing_stats
from torchctrl.sim import simulate


def _batch_ms(
    modules: dict[str, Any], state: torch.Tensor, k: torch.Tensor, calls: int
) -> dict[str, dict[str, float]]:
    timed = time_interleaved({n: (m, [(state, k)]) for n, m in modules.items()}, calls, warmup=5)
    return {name: timing_stats(v, 1e3) for name, v in timed.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+", help="policy files (.pt); the first is the reference")
    parser.add_argument("--calls", type=int, default=3000, help="single-state calls per file")
    parser.add_argument("--batch", type=int, default=4096, help="states per batch call")
    parser.add_argument("--batch-calls", type=int, default=200, help="batch calls per file")
    args = parser.parse_args()

    loaded = {path: load_policy(path) for path in args.files}
    names = {path: f"{i}:{path}" for i, path in enumerate(args.files)}
    first = loaded[args.files[0]]
    scenario = first.scenario
    rollout = simulate(scenario, first.module, [0])
    result: dict[str, Any] = {
        "scenario": scenario.name,
        "files": {names[p]: {"kind": loaded[p].kind} for p in args.files},
        "cpu_count": os.cpu_count(),
        "load_average_1min_at_start": os.getloadavg()[0],
        "provenance": provenance(),
    }
    single = measure_latencies(
        {names[p]: (loaded[p].module, rollout) for p in args.files}, calls=args.calls
    )
    result["single_state_us"] = single
    gen = torch.Generator().manual_seed(0)
    visited = rollout.states[0, :-1].to(torch.float32)
    pick = torch.randint(0, visited.shape[0], (args.batch,), generator=gen)
    state = visited[pick] + 0.05 * torch.randn(args.batch, 3, generator=gen)
    k = pick.to(torch.int64)
    previous = torch.get_num_threads()
    for threads in (1, 2):
        torch.set_num_threads(threads)
        result[f"batch_ms_{threads}thread"] = _batch_ms(
            {names[p]: loaded[p].module for p in args.files}, state, k, args.batch_calls
        )
    torch.set_num_threads(previous)
    ref = names[args.files[0]]
    result["ratio_to_first"] = {
        names[p]: {
            "single_state": single[names[p]]["median"] / single[ref]["median"],
            **{
                f"batch_{t}thread": result[f"batch_ms_{t}thread"][names[p]]["median"]
                / result[f"batch_ms_{t}thread"][ref]["median"]
                for t in (1, 2)
            },
        }
        for p in args.files
    }
    result["load_average_1min_at_end"] = os.getloadavg()[0]
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
