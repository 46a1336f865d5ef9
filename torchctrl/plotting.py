"""Trajectory and noise-sweep figures (Matplotlib, imported lazily on the Agg back-end)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchctrl.scenario import Scenario


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg back-end (imported on first use)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | Path) -> Path:
    """Lay out ``fig``, write it as a PNG at ``path`` (parents created) and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    pyplot().close(fig)
    return path


def plot_trajectories(
    scenario: Scenario,
    states: Any,
    path: str | Path,
    title: str | None = None,
    max_paths: int = 5,
    labels: Sequence[str] | None = None,
) -> Path:
    """Reference, the first ``max_paths`` paths of a Rollout or states [B, T + 1, 3] / [T + 1, 3]
    (``labels`` per row), obstacles with the robot-radius margin, collisions; returns the PNG."""
    plt = pyplot()
    seeds, states = (states.seeds, states.states) if hasattr(states, "states") else (None, states)
    arr = states.detach().cpu().numpy() if isinstance(states, torch.Tensor) else np.asarray(states)
    arr = arr[None] if arr.ndim == 2 else arr
    if arr.ndim != 3 or arr.shape[-1] != 3:
        raise ValueError(f"states: expected [B, T+1, 3] or [T+1, 3], got {arr.shape}")
    if labels is None:
        labels = [f"seed {s}" for s in seeds] if seeds is not None else None
        labels = labels or [f"run {row}" for row in range(arr.shape[0])]
    fig, ax = plt.subplots(figsize=(7, 7))
    ref = scenario.reference_table()
    closed = np.vstack([ref, ref[:1]])
    ax.plot(closed[:, 0], closed[:, 1], "k-", lw=1.5, label="reference")
    keep_out = dict(fill=False, ls="--", color="0.35")
    for obs in scenario.obstacles:
        ax.add_patch(plt.Circle((obs.x, obs.y), obs.radius, color="0.35", alpha=0.8))
        ax.add_patch(plt.Circle((obs.x, obs.y), obs.radius + scenario.robot_radius, **keep_out))
    collided_label = False  # states inside a keep-out circle: red crosses, labelled once
    for row in range(min(max_paths, arr.shape[0])):
        xy = arr[row, :, :2]
        ax.plot(xy[:, 0], xy[:, 1], "-", lw=1.0, alpha=0.85, label=labels[row])
        hit = np.zeros(len(xy), dtype=bool)
        for obs in scenario.obstacles:
            hit |= np.hypot(xy[:, 0] - obs.x, xy[:, 1] - obs.y) < obs.radius + scenario.robot_radius
        if hit.any():
            label = None if collided_label else "collision"
            ax.plot(xy[hit, 0], xy[hit, 1], "rx", ms=7, mew=2, label=label)
            collided_label = True
    ax.plot(*scenario.initial_state[:2], "g^", ms=9, label="start")
    ax.set(aspect="equal", xlabel="x [m]", ylabel="y [m]")
    ax.grid(alpha=0.3)
    ax.set_title(title or f"{scenario.name}: closed-loop trajectories")
    ax.legend(loc="upper right", fontsize=8, framealpha=0.85)
    note = f"scenario {scenario.name}; obstacles (grey) with the {scenario.robot_radius} m "
    ax.text(0.01, 0.01, note + "robot-radius margin (dashed)", transform=ax.transAxes, fontsize=7)
    return save_figure(fig, path)


def plot_noise_sweep(sweep: Mapping[str, Any], path: str | Path) -> Path:
    """Mean stage cost (± std) and % seeds with a collision against the noise scale, one line per
    policy of a :func:`torchctrl.robustness.noise_sweep` result; returns the path written."""
    plt = pyplot()
    scales, n = sweep["scales"], max(1, len(sweep["seeds"]))
    fig, (cost_ax, hit_ax) = plt.subplots(1, 2, figsize=(11, 4.2))
    for name, row in sweep["policies"].items():
        cost, std = np.asarray(row["mean_stage_cost"]), np.asarray(row["std"])
        (line,) = cost_ax.plot(scales, cost, "o-", label=name)
        cost_ax.fill_between(scales, cost - std, cost + std, color=line.get_color(), alpha=0.15)
        hit_ax.plot(scales, 100.0 * np.asarray(row["colliding_seeds"]) / n, "o-", label=name)
    cost_ax.set(ylabel="mean stage cost (± std over seeds)", yscale="log")
    hit_ax.set(ylabel="seeds with a collision [%]")
    for ax in (cost_ax, hit_ax):
        ax.set(xlabel="noise scale (× the scenario's σ)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"scenario {sweep['scenario']}: robustness to the noise level ({n} seeds)")
    return save_figure(fig, path)
