"""Distil the CEC into an MLP, export it, compare it with the CEC (``torchctrl distill``)."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torchctrl.distill.config import DistillConfig
from torchctrl.scenario import ConfigError

_ERRORS = ("err_trans", "err_rot")
_STATS = ("mean", "std", "min", "max")


@dataclass
class DistillOutcome:
    """What :func:`train_and_export` wrote and measured."""

    pt: Path  # the TorchScript policy file
    pt2: Path  # the torch.export program beside it
    state: Path  # the unfused network and its configuration (re-export, fine-tuning)
    train_s: float  # seconds of data collection, training and export
    description: str  # one line: samples, parameters, selected phase, run directory
    records: list[tuple[dict[str, Any], dict[str, Any]]] = field(default_factory=list)  # MLP, CEC
    metrics: dict[str, Any] = field(default_factory=dict)  # meta.json "metrics" per scenario
    total_s: float = 0.0  # seconds including the summary evaluation


def ratio_line(mine: dict[str, Any], cec: dict[str, Any]) -> str:
    """One printed line: the MLP's course-metric errors against the CEC's, and its collisions."""
    parts = []
    for metric in _ERRORS:
        a, b = mine["course"][metric]["mean"], cec["course"][metric]["mean"]
        parts.append(f"{metric} {a:.2f} vs {b:.2f} ({100 * (a / b - 1):+.1f} %)")
    hits = f"MLP seeds with a collision: {mine['collisions']['seeds']}/{len(mine['seeds'])}"
    return f"  {mine['scenario']:<11} MLP vs CEC, course metric: {', '.join(parts)}; {hits}"


def summary_metrics(mlp: dict[str, Any], cec: dict[str, Any]) -> dict[str, Any]:
    """What goes into meta.json ``metrics`` for one scenario."""

    def brief(rec: dict[str, Any]) -> dict[str, Any]:
        out: dict[str, Any] = {
            metric: {key: {s: rec[metric][key][s] for s in _STATS} for key in _ERRORS}
            for metric in ("course", "aligned")
        }
        out["collision_seeds"] = rec["collisions"]["seeds"]
        clr = rec["min_clearance_m"]
        out["min_clearance_m"] = clr["min"] if clr else None
        if "latency_us" in rec:
            out["latency_us"] = rec["latency_us"]
        return out

    ratio = {key: mlp["course"][key]["mean"] / cec["course"][key]["mean"] for key in _ERRORS}
    out = {"seeds": f"{mlp['seeds'][0]}..{mlp['seeds'][-1]}", "n_seeds": len(mlp["seeds"])}
    out["simulator"] = "torchctrl.sim (kinematic, common random numbers)"
    return out | {"mlp": brief(mlp), "cec": brief(cec), "course_ratio_mlp_over_cec": ratio}


def _training_record(config: DistillConfig, result: Any) -> dict[str, Any]:
    """The exported file's ``training`` meta: config, data, phases, held-out evaluations."""
    phase = result.phases[result.selected]
    return {
        "config": config.to_dict(),
        "data": {"samples": len(result.data), "episodes": result.data.n_episodes},
        "phases": [p.__dict__ for p in result.phases],
        "selected_phase": phase.name,
        "held_out_eval": [
            {"phase": p.name, **e["per_scenario"]}
            for p, e in zip(result.phases, result.evals, strict=True)
        ],
        "cec_held_out_eval": result.cec_eval["per_scenario"],
        "timings_s": result.timings_s,
        "run_dir": str(result.run_dir),
    }


def train_and_export(
    config: DistillConfig,
    demo_paths: Sequence[str | Path] | None,
    out: str | Path,
    logdir: str | Path,
    summary_seeds: int = 100,
    progress: bool = True,
    save_data: str | Path | None = None,
    first_seed: int = 0,
) -> DistillOutcome:
    """Distil (on ``demo_paths`` or fresh demonstrations), export ``out`` (+ ``.pt2``,
    ``.state.pt``), then score MLP and CEC on ``summary_seeds`` seeds from ``first_seed``."""
    import torch

    from torchctrl.cec import CECPolicy
    from torchctrl.distill.data import load_demonstrations
    from torchctrl.distill.finetune import mlp_state_payload
    from torchctrl.distill.network import export_mlp, export_pt2
    from torchctrl.distill.train import check_compatible, distill
    from torchctrl.evaluate import evaluate_policy
    from torchctrl.export import load_policy, update_policy_metrics
    from torchctrl.io import atomic_write
    from torchctrl.scenario import load_scenario

    if summary_seeds < 0:
        raise ConfigError(f"summary_seeds: must be ≥ 0, got {summary_seeds}")
    scenarios = [load_scenario(s) for s in config.scenarios]
    start = time.perf_counter()
    demos = None
    if demo_paths:
        missing = [str(p) for p in demo_paths if not Path(p).is_file()]
        if missing:
            hint = "generate them with 'torchctrl demos' or collect them"
            raise ConfigError(f"demos: no such demonstration file(s) {missing}; {hint}")
        demos, demo_scenarios = load_demonstrations(list(demo_paths))
        check_compatible(scenarios + demo_scenarios)
    result = distill(config, demos, logdir, progress=progress)
    policy = result.policy
    phase = result.phases[result.selected]
    training = _training_record(config, result)
    pt, pt2 = export_mlp(policy, out, scenarios[0], training)
    state = pt.with_suffix(".state.pt")
    atomic_write(state, lambda tmp: torch.save(mlp_state_payload(policy), str(tmp)))
    if save_data:
        result.data.save(save_data)
    description = (
        f"{len(result.data)} labelled states, {policy.n_parameters} parameters, "
        f"selected phase {phase.name!r} (TensorBoard: {result.run_dir})"
    )
    outcome = DistillOutcome(pt, pt2, state, time.perf_counter() - start, description)
    if summary_seeds:
        seeds = list(range(first_seed, first_seed + summary_seeds))
        mlp_records, _ = evaluate_policy(str(pt), scenarios, seeds)
        for sc, mine in zip(scenarios, mlp_records, strict=True):
            teacher = ("cec", CECPolicy(sc, record=False))
            (cec,), _ = evaluate_policy(teacher, [sc], seeds, latency_calls=100)
            outcome.records.append((mine, cec))
            outcome.metrics[sc.name] = summary_metrics(mine, cec)
        update_policy_metrics(pt, outcome.metrics)
        export_pt2(policy, pt2, load_policy(pt).meta)  # same metadata (with the metrics)
    outcome.total_s = time.perf_counter() - start
    return outcome
