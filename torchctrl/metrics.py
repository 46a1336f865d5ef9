"""Honest metrics: both tracking metrics, collisions, clearance, effort and controller time.

The tracking metrics of ``docs/problem.md`` sum over the steps k = 0 … T−1 of a rollout, headings
wrapped to [−π, π): ``course`` (the report's Table I) ‖p_{k+1} − r_k‖ and |θ_{k+1} − α_k| (a robot
exactly on the reference scores about 63.0 / 39.0 on the default reference); ``aligned`` ‖p_k − r_k‖
and |θ_k − α_k|. The mean stage cost (1/T) Σ_k L(e_k, u_k), e_k = (p_k − r_k, wrap(θ_k − α_k)),
undiscounted, is what the controllers optimise and a lower bound (:mod:`torchctrl.bound`) bounds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from torchctrl.model import error_state, reference_state, stage_cost, wrap_angle
from torchctrl.scenario import Scenario
from torchctrl.sim import Rollout

Metric = Literal["course", "aligned"]
METRICS: tuple[Metric, ...] = ("course", "aligned")


def _references(states: Tensor, scenario: Scenario) -> Tensor:
    """r_k [T, 3] for checked states [B, T + 1, 3], in the states' dtype."""
    if states.dim() != 3 or states.shape[-1] != 3 or states.shape[1] < 2:
        raise ValueError(f"states: expected [B, T+1, 3] with T ≥ 1, got {tuple(states.shape)}")
    return reference_state(scenario, torch.arange(states.shape[1] - 1)).to(states.dtype)


def tracking_errors(
    states: Tensor, scenario: Scenario, metric: Metric = "course"
) -> tuple[Tensor, Tensor]:
    """(err_trans[B], err_rot[B]) of states ``[B, T + 1, 3]`` (float64) under ``metric``."""
    ref = _references(states, scenario)
    if metric not in METRICS:
        raise ValueError(f"metric: must be one of {METRICS}, got {metric!r}")
    compared = states[:, 1:] if metric == "course" else states[:, :-1]
    err_trans = torch.linalg.vector_norm(compared[..., :2] - ref[:, :2], dim=-1).sum(dim=1)
    err_rot = wrap_angle(compared[..., 2] - ref[:, 2]).abs().sum(dim=1)
    return err_trans, err_rot


def mean_stage_cost_of(states: Tensor, controls: Tensor, scenario: Scenario) -> Tensor:
    """[B] per seed (1/T) Σ_{k=0}^{T−1} L(e_k, u_k) (:func:`torchctrl.model.stage_cost`) of
    states ``[B, T + 1, 3]`` and controls ``[B, T, 2]``, e_k the aligned error of x_k against r_k
    (x_T is not charged), undiscounted."""
    ref = _references(states, scenario)
    expected = (states.shape[0], states.shape[1] - 1, 2)
    if tuple(controls.shape) != expected:
        raise ValueError(
            f"controls: expected {expected} for states {tuple(states.shape)}, "
            f"got {tuple(controls.shape)}"
        )
    error = error_state(states[:, :-1], ref)
    return stage_cost(error, controls.to(states.dtype), scenario.cost).mean(dim=1)


def mean_stage_cost(rollout: Rollout) -> Tensor:
    """[B] mean stage cost of each seed of a rollout (:func:`mean_stage_cost_of`)."""
    return mean_stage_cost_of(rollout.states, rollout.controls, rollout.scenario)


def stats(values: Sequence[float] | np.ndarray | Tensor) -> dict[str, float]:
    """mean, std (sample, ddof = 1; 0 for one value), min, max, median of a 1-D sample."""
    arr = np.asarray(values, dtype=float).ravel()
    return {
        "mean": float(arr.mean()),
        "std": float(arr.std(ddof=1)) if arr.size > 1 else 0.0,
        "min": float(arr.min()),
        "max": float(arr.max()),
        "median": float(np.median(arr)),
    }


def timing_stats(seconds: Sequence[float] | np.ndarray, scale: float) -> dict[str, float]:
    """median, p95, max of timings (in seconds, multiplied by ``scale``: 1e3 for ms) and n."""
    arr = np.asarray(seconds, dtype=float).ravel() * scale
    if arr.size == 0:
        raise ValueError("seconds: need at least one timing")
    return {
        "median": float(np.median(arr)),
        "p95": float(np.percentile(arr, 95)),
        "max": float(arr.max()),
        "n": int(arr.size),
    }


def colliding_seeds(rollout: Rollout) -> torch.Tensor:
    """[B] bool: the seeds whose robot disc entered a keep-out disc after the start (k ≥ 1)."""
    return rollout.collisions[:, 1:].any(dim=1)


def summarize(rollout: Rollout, policy_name: str) -> dict[str, Any]:
    """A JSON-ready record of a rollout: per-seed values and their statistics.

    Keys: ``policy``, ``scenario``, ``plant``, ``seeds``, ``steps``, ``course`` and ``aligned``
    (``err_trans``/``err_rot`` stats, ``per_seed``), ``mean_stage_cost`` (stats, ``per_seed``),
    ``collisions`` (``steps``: colliding states in all seeds, ``seeds``: seeds with ≥ 1,
    ``seed_rate``, ``step_rate``), ``min_clearance_m``, ``effort`` (Σ_k u_kᵀRu_k per seed),
    ``controller_ms`` (per batched call: median, p95, max, n, ``batch``), ``clamped_controls``.
    """
    scenario = rollout.scenario
    record: dict[str, Any] = {
        "policy": policy_name,
        "scenario": scenario.name,
        "plant": scenario.plant,
        "seeds": list(rollout.seeds),
        "steps": int(rollout.controls.shape[1]),
    }
    for metric in METRICS:
        trans, rot = tracking_errors(rollout.states, scenario, metric)
        record[metric] = {
            "err_trans": stats(trans),
            "err_rot": stats(rot),
            "per_seed": {"err_trans": trans.tolist(), "err_rot": rot.tolist()},
        }
    cost = mean_stage_cost(rollout)
    record["mean_stage_cost"] = {**stats(cost), "per_seed": cost.tolist()}
    hits = rollout.collisions[:, 1:]
    per_seed_hits, colliding = hits.sum(dim=1), colliding_seeds(rollout)
    record["collisions"] = {
        "steps": int(hits.sum()),
        "seeds": int(colliding.sum()),
        "seed_rate": float(colliding.double().mean()),
        "step_rate": float(hits.double().mean()),
        "per_seed": per_seed_hits.tolist(),
    }
    clearance = rollout.clearance.min(dim=1).values
    record["min_clearance_m"] = stats(clearance) if math.isfinite(float(clearance.min())) else None
    r = torch.tensor(scenario.cost.R, dtype=torch.float64)
    record["effort"] = stats((rollout.controls.square() * r).sum(dim=(1, 2)))
    ms = timing_stats(rollout.step_time_s.numpy(), 1e3)
    record["controller_ms"] = {**ms, "batch": rollout.batch_size}
    record["clamped_controls"] = rollout.clamped
    return record


def _pm(s: dict[str, float], digits: int = 2) -> str:
    return f"{s['mean']:8.{digits}f} ± {s['std']:6.{digits}f}"


_COLUMNS = ("<12", "<11", ">18", ">18", ">18", ">18", ">18", ">9", ">9", ">8", ">7")


def _row(cells: Sequence[str]) -> str:
    return " ".join(format(cell, spec) for cell, spec in zip(cells, _COLUMNS, strict=True))


def format_table(records: Sequence[dict[str, Any]]) -> str:
    """A plain-text table of :func:`summarize` records, one row per (policy, scenario)."""
    errors = [(metric, err) for metric in METRICS for err in ("err_trans", "err_rot")]
    names = [f"{metric} {err}" for metric, err in errors]
    titles = ["policy", "scenario", "stage cost", *names, "collide", "min clr m"]
    header = _row([*titles, "ms/call", "p95"])
    lines = [header, "-" * len(header)]
    for rec in records:
        clr, ms = rec["min_clearance_m"], rec["controller_ms"]
        cells = [rec["policy"], rec["scenario"], _pm(rec["mean_stage_cost"], 3)]
        cells += [_pm(rec[metric][err]) for metric, err in errors]
        min_clr = clr["min"] if clr else float("inf")
        cells += [f"{rec['collisions']['seeds']}/{len(rec['seeds'])}", f"{min_clr:.3f}"]
        cells += [f"{ms['median']:.3f}", f"{ms['p95']:.3f}"]
        lines.append(_row(cells))
    lines.append(
        "stage cost: mean over the steps of the stage cost on the aligned error; "
        "err: sums over the episode (course: x_{k+1} vs r_k as in the report's Table I; "
        "aligned: x_k vs r_k), mean ± std over seeds; collide: seeds with ≥ 1 collision of "
        "the robot disc; ms/call: controller time per call for the whole batch."
    )
    return "\n".join(lines)
