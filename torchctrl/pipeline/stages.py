"""A tiny make: stages that are skipped when their outputs are up to date.

A stage's stamp (``<stamp_dir>/<name>.json``) records its *key* (a sha256 of the stage's
configuration and of the keys of the stages it reads from) and the sha256 of every output
file it wrote. A stage is up to date when its stamp records the same key and every output
exists with the recorded hash. A stage that is not up to date runs again, and so does every
stage downstream of it. So a changed configuration, a deleted output, or an output replaced or
edited by hand re-runs exactly what depends on it. Stamps are written atomically after the
stage succeeded, so an interrupted stage runs again next time.

A stage may rewrite outputs of an earlier stage in place (``amends``: the evaluation stage
records its metrics in the policy files' ``meta.json``). Their new hashes are then recorded
in the owning stage's stamp, so that this expected edit does not make the owner stale.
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

__all__ = ["Stage", "StageResult", "run_stages", "stage_key", "file_sha256", "stale_reason"]


@dataclass(frozen=True)
class Stage:
    """One step of the pipeline."""

    name: str
    """Short name, also the stamp file's name and what ``force`` names."""
    description: str
    """What the stage does, for the progress display."""
    config: Mapping[str, Any]
    """Everything the stage's result depends on (JSON-serialisable): its configuration."""
    outputs: Sequence[Path]
    """Files the stage writes; each must exist with its recorded hash for the stage to be up
    to date."""
    run: Callable[[], Mapping[str, Any]]
    """Does the work; returns a JSON-ready summary stored in the stamp."""
    depends_on: Sequence[str] = field(default_factory=tuple)
    """Names of earlier stages whose results this stage reads."""
    amends: Sequence[Path] = field(default_factory=tuple)
    """Outputs of earlier stages that this stage rewrites in place."""


@dataclass(frozen=True)
class StageResult:
    """What :func:`run_stages` reports for one stage."""

    name: str
    """The stage's name."""
    skipped: bool
    """True when the stage was up to date and did not run."""
    seconds: float
    """Wall time of the run (0 when skipped)."""
    summary: Mapping[str, Any]
    """The stage's summary (from its stamp when skipped)."""
    reason: str = ""
    """Why the stage ran (empty when skipped)."""


def stage_key(config: Mapping[str, Any], upstream_keys: Sequence[str]) -> str:
    """sha256 of the canonical JSON of the configuration and the upstream keys."""
    blob = json.dumps(
        {"config": config, "upstream": list(upstream_keys)}, sort_keys=True, default=str
    )
    return hashlib.sha256(blob.encode()).hexdigest()


def file_sha256(path: str | Path) -> str:
    """sha256 of a file's bytes, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _hashes(paths: Sequence[Path]) -> dict[str, str]:
    return {str(p): file_sha256(p) for p in paths}


def _read_stamp(path: Path) -> dict[str, Any] | None:
    """The stamp at ``path``, or None when it is missing or unreadable (then the stage runs)."""
    try:
        stamp = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return stamp if isinstance(stamp, dict) else None


def stale_reason(stage: Stage, key: str, stamp: Mapping[str, Any] | None) -> str:
    """Why ``stage`` must run given its ``stamp`` (empty string: it is up to date).

    Stale: no stamp, a different key, or an output that is missing or whose sha256 differs
    from the one recorded.
    """
    if stamp is None:
        return "no stamp"
    if stamp.get("key") != key:
        return "configuration changed"
    recorded = stamp.get("outputs")
    if not isinstance(recorded, Mapping):
        return "stamp records no output hashes"
    for path in stage.outputs:
        if not Path(path).is_file():
            return f"{path} is missing"
        if recorded.get(str(path)) != file_sha256(path):
            return f"{path} changed since the stage wrote it"
    return ""


def _record_amended(
    stage: Stage, owners: Mapping[str, str], stamp_dir: Path, announce: Callable[[str], None]
) -> None:
    """After ``stage`` rewrote ``stage.amends``, store their hashes in their owners' stamps."""
    for path in stage.amends:
        owner = owners.get(str(path))
        if owner is None:
            raise ValueError(f"stage {stage.name}: amends {path}, which no earlier stage writes")
        stamp_path = stamp_dir / f"{owner}.json"
        stamp = _read_stamp(stamp_path)
        if stamp is None:
            continue
        stamp.setdefault("outputs", {})[str(path)] = file_sha256(path)
        atomic_write_json(stamp_path, stamp)
    if stage.amends:
        announce(f"  {stage.name} updated {', '.join(str(p) for p in stage.amends)}")


def run_stages(
    stages: Sequence[Stage],
    stamp_dir: Path,
    force: Sequence[str] = (),
    announce: Callable[[str], None] = print,
) -> list[StageResult]:
    """Run the stages in order, skipping those that are up to date (see the module docstring).

    ``force`` names stages to redo (``"all"`` redoes every one). A stage that runs makes every
    stage that depends on it, directly or through others, run too.
    """
    names = [s.name for s in stages]
    unknown = sorted(set(force) - set(names) - {"all"})
    if unknown:
        raise ValueError(f"force: unknown stage(s) {unknown}; stages: {names}")
    keys: dict[str, str] = {}
    owners: dict[str, str] = {}
    redone: set[str] = set()
    results = []
    for index, stage in enumerate(stages, start=1):
        key = stage_key(stage.config, [keys[d] for d in stage.depends_on])
        keys[stage.name] = key
        stamp_path = stamp_dir / f"{stage.name}.json"
        stamp = _read_stamp(stamp_path)
        if "all" in force or stage.name in force:
            reason = "forced"
        elif redone & set(stage.depends_on):
            reason = f"upstream {sorted(redone & set(stage.depends_on))} ran"
        else:
            reason = stale_reason(stage, key, stamp)
        owners.update((str(p), stage.name) for p in stage.outputs)
        prefix = f"[{index}/{len(stages)}] {stage.name}"
        if not reason:
            announce(f"{prefix}: up to date, skipped ({stage.description})")
            summary = stamp.get("summary", {}) if stamp is not None else {}
            results.append(StageResult(stage.name, True, 0.0, summary))
            continue
        announce(f"{prefix}: {stage.description} ({reason}) …")
        start = time.perf_counter()
        summary = dict(stage.run())
        seconds = time.perf_counter() - start
        missing = [str(p) for p in stage.outputs if not Path(p).is_file()]
        if missing:
            raise RuntimeError(f"stage {stage.name} did not write {missing}")
        record = {"key": key, "config": stage.config, "outputs": _hashes(stage.outputs)}
        stamp_body = {**record, "seconds": seconds, "summary": summary, **provenance()}
        atomic_write_json(stamp_path, stamp_body)
        _record_amended(stage, owners, stamp_dir, announce)
        announce(f"{prefix}: done in {seconds:.1f} s")
        redone.add(stage.name)
        results.append(StageResult(stage.name, False, seconds, summary, reason))
    return results
