"""Policy files (``docs/policy.md``): TorchScript ``u[B, 2] = policy(state[B, 3] float32, k[B]
int64)`` with a ``meta.json`` (``format``, ``kind``, ``scenario``, ``training``, ``metrics``)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from torchctrl.io import atomic_write, provenance
from torchctrl.scenario import Scenario

POLICY_FORMAT = "torchctrl-policy/1"
"""The contract version written to and required from ``meta.json``."""

_REQUIRED_META = ("format", "kind", "scenario", "training", "metrics")


class PolicyFileError(ValueError):
    """A file does not follow the exported-policy contract."""


@dataclass(frozen=True)
class LoadedPolicy:
    """A policy file loaded through the contract alone."""

    module: torch.jit.ScriptModule
    """The TorchScript policy."""
    meta: dict[str, Any]
    """The parsed ``meta.json``."""
    path: Path
    """Where it was loaded from."""

    @property
    def kind(self) -> str:
        return str(self.meta["kind"])

    @property
    def scenario(self) -> Scenario:
        """The scenario the policy was trained for, rebuilt from its metadata."""
        return Scenario.from_dict(self.meta["scenario"])

    def __call__(self, state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        return self.module(state, k)  # type: ignore[no-any-return]


def policy_meta(
    kind: str,
    scenario: Scenario,
    training: Mapping[str, Any],
    metrics: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The ``meta.json`` content; ``training`` gets the provenance (version, commit, date)."""
    return {
        "format": POLICY_FORMAT,
        "kind": kind,
        "scenario": scenario.to_dict(),
        "training": {**dict(training), **provenance()},
        "metrics": dict(metrics or {}),
    }


def save_policy(
    module: torch.nn.Module | torch.jit.ScriptModule,
    path: str | Path,
    meta: Mapping[str, Any],
    freeze: bool = True,
) -> torch.jit.ScriptModule:
    """Script (and freeze) ``module``, write it with ``meta.json`` atomically; returns it."""
    missing = [key for key in _REQUIRED_META if key not in meta]
    if missing:
        raise PolicyFileError(f"meta: missing key(s) {missing}")
    scripted = module if isinstance(module, torch.jit.ScriptModule) else torch.jit.script(module)
    scripted = scripted.eval()
    if freeze:
        scripted = torch.jit.freeze(scripted)
    extra = {"meta.json": json.dumps(meta, indent=2, default=str)}
    atomic_write(path, lambda tmp: torch.jit.save(scripted, str(tmp), _extra_files=extra))
    return scripted


def load_policy(path: str | Path) -> LoadedPolicy:
    """Load a policy file on the CPU and check its ``meta.json``; an unusable file raises a
    one-line :class:`PolicyFileError` that starts with the path."""
    path = Path(path)
    if not path.is_file():
        what = "is a directory, not a policy file" if path.is_dir() else "no such policy file"
        raise PolicyFileError(f"{path}: {what}")
    extra = {"meta.json": ""}
    try:
        module = torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
    except Exception as exc:  # torch raises RuntimeError, ValueError, … for a corrupt file
        reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0].split(". ")[0]
        raise PolicyFileError(
            f"{path}: not a TorchScript file (truncated or another format: {reason})"
        ) from None
    if not extra["meta.json"]:
        raise PolicyFileError(f"{path}: no meta.json inside; not a torchctrl policy file")
    try:
        meta = json.loads(extra["meta.json"])
    except ValueError as exc:
        raise PolicyFileError(f"{path}: meta.json is not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        kind = type(meta).__name__
        raise PolicyFileError(f"{path}: meta.json must hold a JSON object, got a {kind}")
    if meta.get("format") != POLICY_FORMAT:
        found = meta.get("format")
        raise PolicyFileError(f"{path}: format {found!r}, this torchctrl reads {POLICY_FORMAT!r}")
    missing = [key for key in _REQUIRED_META if key not in meta]
    if missing:
        raise PolicyFileError(f"{path}: meta.json lacks {missing}")
    try:
        Scenario.from_dict(meta["scenario"])
    except (ValueError, TypeError, KeyError, AttributeError) as exc:  # ConfigError: ValueError
        raise PolicyFileError(f"{path}: meta.json scenario: {exc}") from None
    return LoadedPolicy(module=module, meta=meta, path=path)


def update_policy_metrics(path: str | Path, metrics: Mapping[str, Any]) -> None:
    """Rewrite a policy file's ``metrics`` (merged), keeping the module as it is, atomically."""
    loaded = load_policy(path)
    meta = {**loaded.meta, "metrics": {**loaded.meta["metrics"], **dict(metrics)}}
    extra = {"meta.json": json.dumps(meta, indent=2, default=str)}
    atomic_write(path, lambda tmp: torch.jit.save(loaded.module, str(tmp), _extra_files=extra))
