"""Solver checkpoints (V, policy, grid, config, scenario, provenance), written atomically; a run
resumes only for the same grid (:meth:`Grid.fingerprint`) and scenario, else says what differs."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from torchctrl.gpi.grid import Grid
from torchctrl.io import atomic_write, provenance
from torchctrl.scenario import ConfigError, Scenario

CHECKPOINT_FORMAT = "torchctrl-gpi-checkpoint/1"


class CheckpointMismatch(ConfigError):
    """The checkpoint was made for a different grid or scenario (or is not a GPI checkpoint)."""


def _plain(data: Mapping[str, Any]) -> dict[str, Any]:
    return json.loads(json.dumps(dict(data), default=str))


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
        "config": _plain(config),
        "solve": _plain(solve),
        "provenance": _plain(provenance()),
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
        msg = f"resume: {path} is not a readable GPI checkpoint ({exc})"
        raise CheckpointMismatch(msg) from exc
    found = obj.get("format") if isinstance(obj, dict) else None
    if found != CHECKPOINT_FORMAT:
        raise CheckpointMismatch(
            f"resume: {path} is not a GPI checkpoint (format {found!r}, "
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
