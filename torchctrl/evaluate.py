"""Evaluate a policy in the batched kinematic simulator, on one or more scenarios.

The front door of every closed-loop summary: ``evaluate_policy`` runs a policy on the same
seeds (common random numbers) in each scenario and returns :func:`torchctrl.metrics.summarize`
records, plus a single-state latency measurement (what one robot pays per control step).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchctrl.export import load_policy
from torchctrl.metrics import format_table, summarize
from torchctrl.policies import ProportionalPolicy
from torchctrl.scenario import Scenario, load_scenario
from torchctrl.sim import Policy, Rollout, simulate

__all__ = [
    "BUILTIN_POLICIES",
    "resolve_policy",
    "measure_latency",
    "measure_latencies",
    "time_interleaved",
    "evaluate_policy",
    "scenarios_from_arg",
]

BUILTIN_POLICIES = ("baseline",)
"""Policy names that need no file (built from the scenario being evaluated)."""


def scenarios_from_arg(spec: str) -> list[Scenario]:
    """``"both"`` → [seed, course2025]; else a comma list of presets or scenario files."""
    if spec == "both":
        return [load_scenario("seed"), load_scenario("course2025")]
    return [load_scenario(part.strip()) for part in spec.split(",") if part.strip()]


def resolve_policy(spec: str, scenario: Scenario) -> tuple[str, Policy]:
    """A (display name, policy) from ``"baseline"`` or a path to an exported policy file."""
    if spec == "baseline":
        return "baseline", torch.jit.script(ProportionalPolicy(scenario))
    path = Path(spec)
    if path.suffix == ".pt" or path.exists():
        loaded = load_policy(path)
        return f"{loaded.kind}:{path.stem}", loaded.module
    raise ValueError(
        f"policy: {spec!r} is neither a built-in policy {list(BUILTIN_POLICIES)} nor a file"
    )


def _latency_inputs(rollout: Rollout) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Single-state inputs (state [1, 3] float32, k [1]) along the first seed's closed loop."""
    states = rollout.states[0, :-1].to(torch.float32)
    return [
        (states[k : k + 1], torch.tensor([k], dtype=torch.int64)) for k in range(states.shape[0])
    ]


def _summary(seconds: list[float], threads: int) -> dict[str, float]:
    us = np.asarray(seconds) * 1e6
    return {
        "median": float(np.median(us)),
        "p95": float(np.percentile(us, 95)),
        "max": float(us.max()),
        "threads": float(threads),
    }


def time_interleaved(
    candidates: Mapping[str, tuple[Callable[..., Any], Sequence[tuple[torch.Tensor, ...]]]],
    calls: int,
    rounds: int = 10,
    warmup: int = 100,
) -> dict[str, list[float]]:
    """Wall time in seconds of each call: name → (function, its argument tuples), each
    function called ``calls`` times on its arguments in turn, in ``rounds`` interleaved
    blocks (so a load burst on a shared machine hits every candidate alike), after ``warmup``
    untimed calls each (TorchScript profiling runs, warm caches). Runs under ``no_grad``."""
    samples: dict[str, list[float]] = {name: [] for name in candidates}
    position = dict.fromkeys(candidates, 0)
    per_round = max(1, calls // rounds)
    with torch.no_grad():
        for fn, inputs in candidates.values():
            for i in range(warmup):
                fn(*inputs[i % len(inputs)])
        for _ in range(rounds):
            for name, (fn, inputs) in candidates.items():
                # a tight loop on locals: the bookkeeping between calls stays small
                out, first, count = samples[name], position[name], len(inputs)
                clock = time.perf_counter
                for j in range(per_round):
                    args = inputs[(first + j) % count]
                    start = clock()
                    fn(*args)
                    out.append(clock() - start)
                position[name] = first + per_round
    return samples


def measure_latencies(
    items: Mapping[str, tuple[Policy, Rollout]],
    calls: int = 1000,
    rounds: int = 10,
    warmup: int = 100,
    threads: int = 1,
) -> dict[str, dict[str, float]]:
    """Single-state call latency in µs (median, p95, max) of several policies, interleaved.

    ``items``: name → (policy, a rollout whose first seed's states are replayed in step
    order), timed by :func:`time_interleaved`. Measured with ``threads`` torch threads
    (default 1, the setting for a single-state control loop: intra-op threads only add
    wake-up costs to a call this small, and on a 2-core machine their spinning competes with
    the caller); the previous setting is restored afterwards. Each record includes ``threads``.
    """
    candidates = {
        name: (policy, _latency_inputs(rollout)) for name, (policy, rollout) in items.items()
    }
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        samples = time_interleaved(candidates, calls, rounds=rounds, warmup=warmup)
    finally:
        torch.set_num_threads(previous)
    return {name: _summary(v, threads) for name, v in samples.items()}


def measure_latency(
    policy: Policy, rollout: Rollout, calls: int = 1000, warmup: int = 100, threads: int = 1
) -> dict[str, float]:
    """Single-state call latency in µs (median, p95, max) on states visited in ``rollout``
    (:func:`measure_latencies` for one policy, in one block)."""
    return measure_latencies(
        {"policy": (policy, rollout)}, calls=calls, rounds=1, warmup=warmup, threads=threads
    )["policy"]


def evaluate_policy(
    spec: str | tuple[str, Policy],
    scenarios: Sequence[Scenario],
    seeds: Sequence[int],
    latency_calls: int = 1000,
) -> tuple[list[dict[str, Any]], list[Rollout]]:
    """Run a policy on each scenario with the same seeds; records and rollouts.

    ``spec`` is ``"baseline"``, a policy file path, or an already-built (name, policy) pair.
    Each record gets ``latency_us`` (single-state calls) unless ``latency_calls`` is 0.
    """
    records, rollouts = [], []
    for scenario in scenarios:
        name, policy = resolve_policy(spec, scenario) if isinstance(spec, str) else spec
        rollout = simulate(scenario, policy, seeds)
        record = summarize(rollout, name)
        if latency_calls > 0:
            record["latency_us"] = measure_latency(policy, rollout, calls=latency_calls)
        records.append(record)
        rollouts.append(rollout)
    return records, rollouts


def print_records(records: Sequence[dict[str, Any]], as_json: bool = False) -> None:
    """Print records as the results table (or as JSON)."""
    if as_json:
        print(json.dumps(list(records), indent=2))
    else:
        print(format_table(records))
