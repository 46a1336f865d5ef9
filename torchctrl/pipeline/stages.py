"""A tiny make: a stage's stamp ``<stamp_dir>/<name>.json`` records its key (sha256 of its
configuration and its upstream keys) and each output's sha256; a stage with the same key and
unchanged outputs is skipped, else it and everything downstream runs. Outputs of earlier stages
rewritten in place (``amends``) get their new hashes in the owner's stamp."""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torchctrl.io import atomic_write_json, provenance


@dataclass(frozen=True)
class Stage:
    """One step of the pipeline."""

    name: str  #: Short name, also the stamp file's name and what ``force`` names.
    description: str  #: What the stage does, for the progress display.
    config: Mapping[str, Any]  #: Everything the stage's result depends on (JSON-serialisable).
    outputs: Sequence[Path]  #: Files it writes (up to date: each exists with the recorded hash).
    run: Callable[[], Mapping[str, Any]]  #: Does the work; returns a JSON-ready summary.
    depends_on: Sequence[str] = ()  #: Names of earlier stages whose results it reads.
    amends: Sequence[Path] = ()  #: Outputs of earlier stages that it rewrites in place.


@dataclass(frozen=True)
class StageResult:
    """What :func:`run_stages` reports for one stage."""

    name: str  #: The stage's name.
    skipped: bool  #: True when the stage was up to date and did not run.
    seconds: float  #: Wall time of the run (0 when skipped).
    summary: Mapping[str, Any]  #: The stage's summary (from its stamp when skipped).
    reason: str = ""  #: Why the stage ran (empty when skipped).


def stage_key(config: Mapping[str, Any], upstream_keys: Sequence[str]) -> str:
    """sha256 of the canonical JSON of the configuration and the upstream keys."""
    blob = json.dumps(
        {"config": config, "upstream": list(upstream_keys)}, sort_keys=True, default=str
    )
    return hashlib.sha256(blob.encode()).hexdigest()


def file_sha256(path: str | Path) -> str:
    """sha256 of a file's bytes."""
    with open(path, "rb") as handle:
        return hashlib.file_digest(handle, "sha256").hexdigest()


def _read_stamp(path: Path) -> dict[str, Any] | None:
    """The stamp at ``path``, or None when it is missing or unreadable."""
    try:
        stamp = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return stamp if isinstance(stamp, dict) else None


def stale_reason(stage: Stage, key: str, stamp: Mapping[str, Any] | None) -> str:
    """Why ``stage`` must run given its ``stamp`` (empty string: it is up to date)."""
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
        if (stamp := _read_stamp(stamp_path)) is not None:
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
    """Run the stages in order, skipping those that are up to date; ``force`` names stages to
    redo (``"all"``: every one). A stage that runs makes all stages downstream of it run."""
    names = [s.name for s in stages]
    unknown = sorted(set(force) - set(names) - {"all"})
    if unknown:
        raise ValueError(f"force: unknown stage(s) {unknown}; stages: {names}")
    keys: dict[str, str] = {}
    owners: dict[str, str] = {}
    redone: set[str] = set()
    results = []
    for index, stage in enumerate(stages, start=1):
        keys[stage.name] = key = stage_key(stage.config, [keys[d] for d in stage.depends_on])
        stamp_path = stamp_dir / f"{stage.name}.json"
        stamp = _read_stamp(stamp_path)
        upstream = sorted(redone.intersection(stage.depends_on))
        if "all" in force or stage.name in force:
            reason = "forced"
        elif upstream:
            reason = f"upstream {upstream} ran"
        else:
            reason = stale_reason(stage, key, stamp)
        owners.update((str(p), stage.name) for p in stage.outputs)
        prefix = f"[{index}/{len(stages)}] {stage.name}"
        if not reason:
            announce(f"{prefix}: up to date, skipped ({stage.description})")
            results.append(StageResult(stage.name, True, 0.0, (stamp or {}).get("summary", {})))
            continue
        announce(f"{prefix}: {stage.description} ({reason}) …")
        start = time.perf_counter()
        summary = dict(stage.run())
        seconds = time.perf_counter() - start
        missing = [str(p) for p in stage.outputs if not Path(p).is_file()]
        if missing:
            raise RuntimeError(f"stage {stage.name} did not write {missing}")
        hashes = {str(p): file_sha256(p) for p in stage.outputs}
        record = {"key": key, "config": stage.config, "outputs": hashes, "seconds": seconds}
        atomic_write_json(stamp_path, {**record, "summary": summary, **provenance()})
        _record_amended(stage, owners, stamp_dir, announce)
        announce(f"{prefix}: done in {seconds:.1f} s")
        redone.add(stage.name)
        results.append(StageResult(stage.name, False, seconds, summary, reason))
    return results
