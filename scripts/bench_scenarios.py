"""Every method over random scenarios: collisions, mean stage cost, gap to the bound, time.

For each of ``--scenarios`` random scenarios (``torchctrl scenario random --seed i`` for
i = first_scenario, …) this runs the whole pipeline in its quick (reduced) configuration —
GPI on a 13 × 13 × 12 grid, a short distillation and fine-tuning, a 2-draw bound — and
evaluates baseline, CEC, GPI and both MLPs on ``--seeds`` noise seeds of the scenario and of
its other-plant twin (common random numbers). The reduced configuration is honest: the same
code as the full run, smaller sizes, and the report of each run says it is a quick one.

Per method it reports, over all scenarios: colliding seeds, the realised per-step collision
frequency against the CEC's design risk ε (``CECConfig.collision_risk``) and their margin
ε − frequency, the mean stage cost and its ratios to the perfect-information bound and to
the safety reference (``torchctrl.bound.safety_reference``: what the margin costs), the
largest max/median seed-cost ratio (a seed that swings round the far side of an obstacle
pays several times the median), and the stage times. Prints one JSON object.

``--backend ray`` runs the scenarios as Ray tasks (``--address`` or ``RAY_ADDRESS`` joins a
cluster); ``local`` runs ``--workers`` processes. Each scenario is one task.

    python scripts/bench_scenarios.py --scenarios 10 --seeds 50
    python scripts/bench_scenarios.py --backend ray --workers 2
"""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal

import tyro

from torchctrl.parallel import ParallelConfig, parallel_map
from torchctrl.scenario import require_int


@dataclass(frozen=True)
class BenchScenariosConfig:
    """The benchmark's sizes and where it runs."""

    scenarios: int = 10
    """Random scenarios (``random_scenario(first_scenario + i)``)."""
    first_scenario: int = 0
    """Seed of the first random scenario."""
    seeds: int = 50
    """Evaluation noise seeds per scenario (0 … seeds − 1)."""
    out: Path = Path("runs/bench_scenarios")
    """Where each scenario's pipeline writes its files."""
    backend: Literal["local", "ray"] = "local"
    """``local`` processes or ``ray`` tasks (one scenario each)."""
    workers: int = 1
    """Scenarios run at the same time."""
    address: str | None = None
    """Ray only: the cluster to join."""

    def __post_init__(self) -> None:
        require_int(self.scenarios, "scenarios", 1)
        require_int(self.first_scenario, "first_scenario", 0)
        require_int(self.seeds, "seeds", 2)
        ParallelConfig(self.backend, self.workers, self.address)  # validates these three


def _method_summary(
    record: dict[str, Any], bound: float | None, safety: float | None = None
) -> dict[str, Any]:
    per_seed = record["mean_stage_cost"]["per_seed"]
    cost = statistics.fmean(per_seed)
    return {
        "colliding_seeds": record["collisions"]["seeds"],
        "collision_step_rate": record["collisions"]["step_rate"],
        "mean_stage_cost": cost,
        "cost_over_bound": cost / bound if bound else None,
        "cost_over_safety_reference": cost / safety if safety else None,
        "max_over_median_seed_cost": max(per_seed) / statistics.median(per_seed),
        "per_call_ms": record["controller_ms"]["median"],
    }


def bench_worker(config: BenchScenariosConfig) -> Callable[[int], dict[str, Any]]:
    """The per-process worker: one quick pipeline per scenario seed."""

    def run(index: int) -> dict[str, Any]:
        from torchctrl.cec.config import CECConfig
        from torchctrl.distill.config import DistillConfig
        from torchctrl.pipeline.config import PipelineConfig
        from torchctrl.pipeline.run import run_pipeline
        from torchctrl.random_scenario import random_scenario

        scenario = random_scenario(index)
        where = config.out / scenario.name
        where.mkdir(parents=True, exist_ok=True)
        path = where / "scenario.toml"
        scenario.to_file(path)
        pipeline = PipelineConfig(
            scenario=str(path),
            quick=True,
            seeds=config.seeds,
            mujoco_seeds=0,
            checkpoints=str(where / "checkpoints"),
            results=str(where / "results"),
            logdir=str(where / "tb"),
            distill=replace(DistillConfig(), workers=1),  # one process per scenario task
            progress=False,
        )
        start = time.perf_counter()
        stages = run_pipeline(pipeline, announce=lambda _line: None)
        results = json.loads((where / "results" / "results.json").read_text())
        bounds = results.get("bounds") or {}
        methods: dict[str, dict[str, Any]] = {}
        for rec in results["kinematic"]:
            record = bounds.get(rec["scenario"], {})
            mean = record.get("clairvoyant", {}).get("mean_stage_cost", {}).get("mean")
            safety = (record.get("safety_reference") or {}).get("mean_stage_cost")
            methods[f"{rec['method']}/{rec['scenario']}"] = _method_summary(rec, mean, safety)
        return {
            "scenario": scenario.name,
            "obstacles": len(scenario.obstacles),
            "noise_std": list(scenario.noise_std),
            "period": scenario.period_steps,
            "design_risk": CECConfig().collision_risk,
            "methods": methods,
            "stage_s": {s.name: s.seconds for s in stages},
            "wall_s": time.perf_counter() - start,
        }

    return run


def aggregate(runs: list[dict[str, Any]], seeds: int) -> dict[str, Any]:
    """Per method (over all scenarios, own plant and twin): the benchmark's figures."""
    by_method: dict[str, list[dict[str, Any]]] = {}
    for run in runs:
        for key, summary in run["methods"].items():
            by_method.setdefault(key.split("/")[0], []).append(summary)
    risk = runs[0]["design_risk"]
    out: dict[str, Any] = {}
    for method, rows in by_method.items():
        ratios = [r["cost_over_bound"] for r in rows if r["cost_over_bound"] is not None]
        beyond = [r["cost_over_safety_reference"] for r in rows]
        beyond = [r for r in beyond if r is not None]
        step_rate = statistics.fmean(r["collision_step_rate"] for r in rows)
        out[method] = {
            "colliding_seeds": sum(r["colliding_seeds"] for r in rows),
            "of_seeds": seeds * len(rows),
            "collision_step_rate": step_rate,
            "design_risk": risk,
            "risk_margin": risk - step_rate,
            "mean_stage_cost_median": statistics.median(r["mean_stage_cost"] for r in rows),
            "cost_over_bound_median": statistics.median(ratios) if ratios else None,
            "cost_over_bound_max": max(ratios) if ratios else None,
            "cost_over_safety_reference_median": statistics.median(beyond) if beyond else None,
            "cost_over_safety_reference_max": max(beyond) if beyond else None,
            "max_over_median_seed_cost_max": max(r["max_over_median_seed_cost"] for r in rows),
            "per_call_ms_median": statistics.median(r["per_call_ms"] for r in rows),
        }
    return out


def main(config: BenchScenariosConfig) -> dict[str, Any]:
    start = time.perf_counter()
    items = list(range(config.first_scenario, config.first_scenario + config.scenarios))
    runs = parallel_map(
        bench_worker,
        config,
        items,
        ParallelConfig(config.backend, config.workers, config.address),
    )
    stage_s = [run["stage_s"] for run in runs]
    result = {
        "config": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(config).items()},
        "methods": aggregate(runs, config.seeds),
        "stage_s_median": {
            name: statistics.median(s[name] for s in stage_s) for name in stage_s[0]
        },
        "scenario_wall_s": {
            "median": statistics.median(r["wall_s"] for r in runs),
            "max": max(r["wall_s"] for r in runs),
        },
        "scenarios": runs,
        "total_s": time.perf_counter() - start,
    }
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main(tyro.cli(BenchScenariosConfig))
