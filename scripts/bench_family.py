"""The family network over random scenarios it was not trained on: export time, colliding
seeds, mean stage cost and its ratio to each scenario's perfect-information bound.

For each of ``--scenarios`` random scenarios (``random_scenario(first_scenario + i)``; the
family trains on seeds from 100 000 up) it exports ``--state`` for the scenario (timed, median
of ``--export-repeats``), runs it over ``--seeds`` noise seeds on the scenario's own plant,
and solves the bound with ``--bound-draws`` draws (0: skip it). The export puts the network
behind the safety shield (``--shield.*``); ``--bare`` also evaluates it without.
``--policy NAME=FILE`` adds a scenario's own policy file (e.g. the pipeline's ``mlp.pt`` for
``seed``) to compare with on that scenario. Prints one JSON object.

    python scripts/bench_family.py --scenarios 10 --seeds 100 --bound-draws 2
    python scripts/bench_family.py --preset seed --policy seed=checkpoints/mlp.pt
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import tyro

from torchctrl.bound import BoundConfig, compute_bound, gap_to_bound
from torchctrl.distill.family import export_family
from torchctrl.export import load_policy
from torchctrl.metrics import colliding_seeds, mean_stage_cost
from torchctrl.policies.shield import ShieldConfig
from torchctrl.random_scenario import random_scenario
from torchctrl.scenario import Scenario, load_scenario, require_int
from torchctrl.sim import simulate


@dataclass(frozen=True)
class BenchFamilyConfig:
    """What to export the family network for, and how much to evaluate."""

    state: Path = Path("checkpoints/family.state.pt")
    """The family network."""
    scenarios: int = 10
    """Random scenarios ``random_scenario(first_scenario + i)``."""
    first_scenario: int = 0
    """Seed of the first one."""
    preset: tuple[str, ...] = ()
    """Presets or scenario files to add (e.g. ``seed``)."""
    seeds: int = 100
    """Evaluation noise seeds 0 … seeds − 1 per scenario."""
    bound_draws: int = 2
    """Draws of each scenario's clairvoyant bound (0: no bound)."""
    export_repeats: int = 3
    """Exports timed per scenario (the median is reported)."""
    policy: tuple[str, ...] = ()
    """``SCENARIO_NAME=FILE.pt``: a scenario's own policy file, evaluated on the same seeds."""
    shield: ShieldConfig = field(default_factory=ShieldConfig)
    """The safety shield the export puts around the network."""
    bare: bool = False
    """Also evaluate the network exported without the shield (``"bare"`` in each row)."""

    def __post_init__(self) -> None:
        for name, low in (("scenarios", 0), ("first_scenario", 0), ("seeds", 1)):
            require_int(getattr(self, name), name, low)
        require_int(self.bound_draws, "bound_draws", 0)
        require_int(self.export_repeats, "export_repeats", 1)


def _evaluate(scenario: Scenario, path: Path, seeds: list[int]) -> dict[str, float | int]:
    rollout = simulate(scenario, load_policy(path), seeds)
    cost = mean_stage_cost(rollout)
    return {"colliding_seeds": int(colliding_seeds(rollout).sum()),
            "mean_stage_cost": float(cost.mean()),
            "max_over_median_seed_cost": float(cost.max() / cost.median())}  # fmt: skip


def main(config: BenchFamilyConfig) -> dict:
    scenarios = [random_scenario(config.first_scenario + i) for i in range(config.scenarios)]
    scenarios += [load_scenario(spec) for spec in config.preset]
    own = dict(item.split("=", 1) for item in config.policy)
    seeds = list(range(config.seeds))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for scenario in scenarios:
            out = Path(tmp) / f"{scenario.name}.pt"
            times = []
            for _ in range(config.export_repeats):
                start = time.perf_counter()
                export_family(config.state, scenario, out, config.shield)
                times.append(time.perf_counter() - start)
            row = {"scenario": scenario.name, "obstacles": len(scenario.obstacles),
                   "noise_std": scenario.noise_std[0], "export_s": statistics.median(times),
                   "family": _evaluate(scenario, out, seeds)}  # fmt: skip
            if config.bare:
                export_family(config.state, scenario, out, None, pt2=False)
                row["bare"] = _evaluate(scenario, out, seeds)
            if scenario.name in own:
                row["own"] = _evaluate(scenario, Path(own[scenario.name]), seeds)
            if config.bound_draws:
                bound = compute_bound(BoundConfig(draws=config.bound_draws), scenario)
                row["bound"] = bound.to_dict()["clairvoyant"]["mean_stage_cost"]["mean"]
                for key in ("family", "bare", "own"):
                    if key in row:
                        row[key]["cost_over_bound"] = gap_to_bound(
                            row[key]["mean_stage_cost"], bound
                        )
            rows.append(row)
            print(json.dumps(row), flush=True)
    family = [row["family"] for row in rows]
    ratios = [f["cost_over_bound"] for f in family if "cost_over_bound" in f]
    return {
        "state": str(config.state),
        "seeds": config.seeds,
        "scenarios": rows,
        "summary": {
            "colliding_seeds": sum(f["colliding_seeds"] for f in family),
            "scenarios_with_a_colliding_seed": sum(f["colliding_seeds"] > 0 for f in family),
            "max_cost_over_bound": max(ratios) if ratios else None,
            "median_cost_over_bound": statistics.median(ratios) if ratios else None,
            "max_export_s": max(row["export_s"] for row in rows),
        },
    }


if __name__ == "__main__":
    print(json.dumps(main(tyro.cli(BenchFamilyConfig)), indent=1))
