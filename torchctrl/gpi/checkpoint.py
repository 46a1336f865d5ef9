"""Solver checkpoints: V, the policy, the grid, the configuration, the scenario and provenance.

A checkpoint is a ``torch.save`` dict written atomically (:func:`torchctrl.io.atomic_write`),
so an interrupted run never leaves half a file. A run resumes from one only if it was made for
the same grid (nodes, actions and period: :meth:`Grid.fingerprint`) and the same scenario;
anything else is refused with a message that says what differs.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from torchctrl.gpi.grid import Grid
from torchctrl.io import atomic_write, provenance
from torchctrl.scenario import ConfigError, Scenario

__all__ = [
    "CHECKPOINT_FORMAT",
    "CheckpointMismatch",
    "save_checkpoint",
    "load_checkpoint",
    "check_compatible",
]

CHECKPOINT_FORMAT = "torchctrl-gpi-checkpoint/1"


class CheckpointMismatch(ConfigError):
    """The checkpoint was made for a different grid or scenario (or is not a GPI checkpoint)."""


def save_checkpoint(
    path: str | Path,
    *,
    values: torch.Tensor,
    policy: torch.Tensor,
    grid: Grid,
    scenario: Scenario,
    config: Mapping[str, Any],
    solve: Mapping[str, Any],
) -> None:
    """Write a checkpoint atomically. ``values`` [N, S + 1] float64, ``policy`` [N, S]."""
    obj = {
        "format": CHECKPOINT_FORMAT,
        "values": values.detach().to("cpu", torch.float64).clone(),
        "policy": policy.detach().to("cpu", torch.int16).clone(),
        "grid": grid.to_dict(),
        "grid_fingerprint": grid.fingerprint(),
        "grid_shape": list(grid.shape) + [grid.period, grid.n_actions],
        "scenario": scenario.to_dict(),
        "config": json.loads(json.dumps(dict(config), default=str)),
        "solve": json.loads(json.dumps(dict(solve), default=str)),
        "provenance": json.loads(json.dumps(provenance(), default=str)),
    }
    atomic_write(path, lambda tmp: torch.save(obj, tmp))


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint (CPU tensors); a file that is not a GPI checkpoint is refused."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointMismatch(f"resume: no checkpoint at {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the same user error
        raise CheckpointMismatch(
            f"resume: {path} is not a readable GPI checkpoint ({exc})"
        ) from exc
    if not isinstance(obj, dict) or obj.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointMismatch(
            f"resume: {path} is not a GPI checkpoint (format {obj.get('format') if isinstance(obj, dict) else None!r}, "
            f"expected {CHECKPOINT_FORMAT!r})"
        )
    return obj


def check_compatible(
    ckpt: Mapping[str, Any], grid: Grid, scenario: Scenario, path: str | Path = "checkpoint"
) -> None:
    """Refuse a checkpoint made for another grid or scenario, saying what differs."""
    if ckpt["grid_fingerprint"] != grid.fingerprint():
        nx, ny, nt, n, a = ckpt["grid_shape"]
        raise CheckpointMismatch(
            f"resume: {path} was solved on a different grid ({nx}×{ny}×{nt}×{n} states, {a} actions, "
            f"fingerprint {ckpt['grid_fingerprint']}); this run uses {grid.describe()} "
            f"(fingerprint {grid.fingerprint()}). Resume only with the same grid."
        )
    theirs, ours = ckpt["scenario"], scenario.to_dict()
    if theirs != ours:
        differing = sorted(k for k in set(theirs) | set(ours) if theirs.get(k) != ours.get(k))
        raise CheckpointMismatch(
            f"resume: {path} was solved for scenario {theirs.get('name')!r}, this run uses "
            f"{ours.get('name')!r}; they differ in {differing}. Resume only with the same scenario."
        )
