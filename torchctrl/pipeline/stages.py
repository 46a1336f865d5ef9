"""A tiny make: a stage's stamp ``<stamp_dir>/<name>.json`` records its key (sha256 of its
configuration and its upstream keys) and each output's sha256; a stage with the same key and
unchanged outputs is skipped, else it and everything downstream runs. Outputs of earlier stages
rewritten in place (``amends``) get their new hashes in the owner's stamp. A ``background`` stage
runs in a process of its own, at a lower CPU priority, while the stages after it run: it uses the
cores they leave idle, and a stage that depends on it waits for it."""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import signal
import sys
import time
import traceback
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
    #: Run in a process of its own (``run`` must pickle), niced by :data:`BACKGROUND_NICENESS`,
    #: while the later stages run; those that depend on it wait for it, the others do not.
    background: bool = False


BACKGROUND_NICENESS = 19
"""How much lower a background stage's CPU priority is (``os.nice``; at 19 Linux's scheduler gives
it about 1.5 % of a core that a foreground process also wants, and all of an idle one: the
foreground stages run almost as fast as alone)."""


def _background_main(run: Callable[[], Mapping[str, Any]], conn: Any) -> None:
    """A background stage's process: niced, and a SIGTERM exits through the stage's cleanup
    (its worker pools close); sends ``("ok", summary, seconds)`` or ``("error", text, 0)``."""
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    try:
        os.nice(BACKGROUND_NICENESS)
    except OSError:  # not permitted here: run at the same priority
        pass
    start = time.perf_counter()
    try:
        conn.send(("ok", dict(run()), time.perf_counter() - start))
    except BaseException as exc:  # noqa: BLE001 - reported to the parent, which raises
        conn.send(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}", 0.0))
    finally:
        conn.close()


class _BackgroundRun:
    """One background stage's process and the pipe its result comes back on."""

    def __init__(self, stage: Stage) -> None:
        context = mp.get_context("spawn")
        self.stage, (self._receive, send) = stage, context.Pipe(duplex=False)
        # not a daemon: the stage may start worker pools of its own
        self._process = context.Process(target=_background_main, args=(stage.run, send))
        self._process.start()
        send.close()
        self.started = time.perf_counter()

    def result(self) -> tuple[dict[str, Any], float]:
        """Wait for the stage: (summary, seconds); a failure raises ``RuntimeError``."""
        try:
            kind, payload, seconds = self._receive.recv()
        except EOFError:
            kind, payload, seconds = "error", "its process ended without a result", 0.0
        self._process.join()
        if kind != "ok":
            raise RuntimeError(f"stage {self.stage.name} (in the background) failed: {payload}")
        return payload, seconds

    def stop(self) -> None:
        """Terminate the process (when the pipeline fails or is interrupted)."""
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(timeout=30)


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


def read_stamp(path: Path) -> dict[str, Any] | None:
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
        if (stamp := read_stamp(stamp_path)) is not None:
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
    redo (``"all"``: every one). A stage that runs makes all stages downstream of it run. A
    ``background`` stage that must run starts in its own process; a stage depending on it, or
    the end of the list, waits for it. If any stage fails, the background ones are stopped.
    Inside a daemonic process (a pool's worker, which may not start processes) background
    stages run in turn like the others."""
    names = [s.name for s in stages]
    unknown = sorted(set(force) - set(names) - {"all"})
    if unknown:
        raise ValueError(f"force: unknown stage(s) {unknown}; stages: {names}")
    keys: dict[str, str] = {}
    owners: dict[str, str] = {}
    redone: set[str] = set()
    results: dict[str, StageResult] = {}
    running: dict[str, tuple[_BackgroundRun, str, str]] = {}
    can_start_processes = not mp.current_process().daemon

    def finish(
        stage: Stage,
        summary: dict[str, Any],
        seconds: float,
        reason: str,
        prefix: str,
        background: bool = False,
    ) -> None:
        missing = [str(p) for p in stage.outputs if not Path(p).is_file()]
        if missing:
            raise RuntimeError(f"stage {stage.name} did not write {missing}")
        hashes = {str(p): file_sha256(p) for p in stage.outputs}
        record = {"key": keys[stage.name], "config": stage.config, "outputs": hashes}
        record["seconds"] = seconds
        atomic_write_json(
            stamp_dir / f"{stage.name}.json", {**record, "summary": summary, **provenance()}
        )
        _record_amended(stage, owners, stamp_dir, announce)
        where = " (in the background)" if background else ""
        announce(f"{prefix}: done in {seconds:.1f} s{where}")
        results[stage.name] = StageResult(stage.name, False, seconds, summary, reason)

    def wait_for(name: str) -> None:
        job, reason, prefix = running.pop(name)
        summary, seconds = job.result()
        finish(job.stage, summary, seconds, reason, prefix, background=True)

    try:
        for index, stage in enumerate(stages, start=1):
            keys[stage.name] = key = stage_key(stage.config, [keys[d] for d in stage.depends_on])
            stamp = read_stamp(stamp_dir / f"{stage.name}.json")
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
                summary = (stamp or {}).get("summary", {})
                results[stage.name] = StageResult(stage.name, True, 0.0, summary)
                continue
            for name in [d for d in stage.depends_on if d in running]:
                announce(f"{prefix}: waiting for {name} …")
                wait_for(name)
            redone.add(stage.name)
            if stage.background and can_start_processes:
                announce(f"{prefix}: {stage.description} ({reason}), in the background …")
                running[stage.name] = (_BackgroundRun(stage), reason, prefix)
                continue
            announce(f"{prefix}: {stage.description} ({reason}) …")
            start = time.perf_counter()
            summary = dict(stage.run())
            finish(stage, summary, time.perf_counter() - start, reason, prefix)
        for name in list(running):
            wait_for(name)
    finally:
        for job, *_ in running.values():
            job.stop()
    return [results[name] for name in names]
