"""A tiny make: stages that are skipped when their outputs are up to date.

A stage is up to date when every output file exists and its stamp (``<stamp_dir>/<name>.json``)
records the same *key*: a hash of the stage's configuration and of the keys of the stages it
reads from. Changing a configuration (or re-running an upstream stage with a new configuration)
therefore re-runs exactly what depends on it. Stamps are written atomically after the stage
succeeded, so an interrupted stage runs again next time.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torchctrl.io import atomic_write_json, provenance

__all__ = ["Stage", "StageResult", "run_stages", "stage_key"]


@dataclass(frozen=True)
class Stage:
    """One step of the pipeline."""

    name: str
    """Short name, also the stamp file's name and what ``--force NAME`` names."""
    description: str
    """What the stage does, for the progress display."""
    config: Mapping[str, Any]
    """Everything the stage's result depends on (JSON-serialisable)."""
    outputs: Sequence[Path]
    """Files the stage writes; all must exist for the stage to be up to date."""
    run: Callable[[], Mapping[str, Any]]
    """Does the work; returns a JSON-ready summary stored in the stamp."""
    depends_on: Sequence[str] = field(default_factory=tuple)
    """Names of earlier stages whose results this stage reads."""


@dataclass(frozen=True)
class StageResult:
    name: str
    skipped: bool
    seconds: float
    summary: Mapping[str, Any]


def stage_key(config: Mapping[str, Any], upstream_keys: Sequence[str]) -> str:
    """sha256 of the canonical JSON of the configuration and the upstream keys."""
    blob = json.dumps(
        {"config": config, "upstream": list(upstream_keys)}, sort_keys=True, default=str
    )
    return hashlib.sha256(blob.encode()).hexdigest()


def run_stages(
    stages: Sequence[Stage],
    stamp_dir: Path,
    force: Sequence[str] = (),
    announce: Callable[[str], None] = print,
) -> list[StageResult]:
    """Run the stages in order, skipping those that are up to date.

    ``force`` names stages to redo (``"all"`` redoes every one); a redone stage makes the
    stages that depend on it run again too (their upstream key changes only if its config
    did, so forced downstream stages are also re-run explicitly).
    """
    names = [s.name for s in stages]
    unknown = sorted(set(force) - set(names) - {"all"})
    if unknown:
        raise ValueError(f"force: unknown stage(s) {unknown}; stages: {names}")
    keys: dict[str, str] = {}
    redone: set[str] = set()
    results = []
    for index, stage in enumerate(stages, start=1):
        key = stage_key(stage.config, [keys[d] for d in stage.depends_on])
        keys[stage.name] = key
        stamp_path = stamp_dir / f"{stage.name}.json"
        stamp = json.loads(stamp_path.read_text()) if stamp_path.is_file() else None
        forced = "all" in force or stage.name in force or bool(redone & set(stage.depends_on))
        up_to_date = (
            not forced
            and stamp is not None
            and stamp.get("key") == key
            and all(Path(p).exists() for p in stage.outputs)
        )
        prefix = f"[{index}/{len(stages)}] {stage.name}"
        if up_to_date:
            announce(f"{prefix}: up to date, skipped ({stage.description})")
            summary = stamp.get("summary", {}) if stamp is not None else {}
            results.append(StageResult(stage.name, True, 0.0, summary))
            continue
        announce(f"{prefix}: {stage.description} …")
        start = time.perf_counter()
        summary = dict(stage.run())
        seconds = time.perf_counter() - start
        missing = [str(p) for p in stage.outputs if not Path(p).exists()]
        if missing:
            raise RuntimeError(f"stage {stage.name} did not write {missing}")
        atomic_write_json(
            stamp_path,
            {
                "key": key,
                "config": stage.config,
                "seconds": seconds,
                "summary": summary,
                **provenance(),
            },
        )
        announce(f"{prefix}: done in {seconds:.1f} s")
        redone.add(stage.name)
        results.append(StageResult(stage.name, False, seconds, summary))
    return results
