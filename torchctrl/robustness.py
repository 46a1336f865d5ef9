"""Robustness to the noise level: every policy's cost and colliding seeds against a noise scale.

At scale s seed b's noise is s·w^(b) (:func:`torchctrl.sim.draw_noise` draws σ·ε from the seed
alone): every policy and scale sees the same draws (common random numbers)."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from torchctrl.metrics import colliding_seeds, mean_stage_cost
from torchctrl.parallel import ParallelConfig, parallel_map
from torchctrl.scenario import Scenario, load_scenario
from torchctrl.sim import as_policy, simulate

DEFAULT_SCALES = (0.5, 0.75, 1.0, 1.25, 1.5, 2.0)  # multiples of the scenario's σ


def scaled(scenario: Scenario, scale: float) -> Scenario:
    """``scenario`` with its noise standard deviations multiplied by ``scale``."""
    return dataclasses.replace(scenario, noise_std=tuple(scale * s for s in scenario.noise_std))


def noise_sweep(
    policies: Mapping[str, Any] | Sequence[Any],
    scenario: Scenario | str,
    seeds: Sequence[int],
    scales: Sequence[float] = DEFAULT_SCALES,
) -> dict[str, Any]:
    """Each policy (name → what :func:`torchctrl.sim.as_policy` takes, or a sequence) on the
    kinematic plant at each scale, same ``seeds``: ``{"scenario", "seeds", "scales", "policies":
    {name: {"mean_stage_cost": [S], "std": [S], "colliding_seeds": [S]}}}`` (over the seeds)."""
    scenario = load_scenario(scenario) if isinstance(scenario, str) else scenario
    items = policies.items() if isinstance(policies, Mapping) else [(None, p) for p in policies]
    out: dict[str, Any] = {"scenario": scenario.name, "seeds": [int(s) for s in seeds]}
    out |= {"scales": [float(s) for s in scales], "policies": {}}
    for name, spec in items:
        named = as_policy(spec, scenario, name)
        row: dict[str, list[Any]] = {"mean_stage_cost": [], "std": [], "colliding_seeds": []}
        for scale in scales:
            with torch.no_grad():
                rollout = simulate(scaled(scenario, scale), named.policy, seeds)
            cost = mean_stage_cost(rollout)
            row["mean_stage_cost"].append(float(cost.mean()))
            row["std"].append(float(cost.std()) if cost.numel() > 1 else 0.0)
            row["colliding_seeds"].append(int(colliding_seeds(rollout).sum()))
        out["policies"][named.name] = row
    return out


def _sweep_worker(
    args: tuple[Mapping[str, Any], tuple[int, ...], tuple[float, ...]],
) -> Callable[[dict[str, Any]], dict[str, Any]]:
    """A process's runner of :func:`noise_sweep` on one scenario (given as its dict)."""
    policies, seeds, scales = args
    return lambda spec: noise_sweep(policies, Scenario.from_dict(spec), seeds, scales)


def noise_sweeps(
    policies: Mapping[str, Any],
    scenarios: Sequence[Scenario | str],
    seeds: Sequence[int],
    figures: str | Path | None = None,
    scales: Sequence[float] = DEFAULT_SCALES,
    relative_to: str | Path | None = None,
    parallel: ParallelConfig | None = None,
) -> list[dict[str, Any]]:
    """:func:`noise_sweep` per scenario; with ``figures`` each plot goes to
    ``figures/noise_sweep_<scenario>.png``, named in ``figure`` (relative to ``relative_to``).
    With ``parallel`` the scenarios run a scenario a task on its processes (``policies`` must
    then pickle: names and policy files), each on one torch thread: the sweeps of a serial call
    on one thread, bit for bit (a network's floats depend on the thread count)."""
    from torchctrl.plotting import plot_noise_sweep

    loaded = [load_scenario(sc) if isinstance(sc, str) else sc for sc in scenarios]
    if parallel is None:
        sweeps = [noise_sweep(policies, scenario, seeds, scales) for scenario in loaded]
    else:
        args = (dict(policies), tuple(int(s) for s in seeds), tuple(float(s) for s in scales))
        specs = [scenario.to_dict() for scenario in loaded]
        sweeps = parallel_map(_sweep_worker, args, specs, parallel)
    for sweep in sweeps if figures is not None else ():
        path = plot_noise_sweep(sweep, Path(figures) / f"noise_sweep_{sweep['scenario']}.png")
        sweep["figure"] = os.path.relpath(path, relative_to) if relative_to else str(path)
    return sweeps
