from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from torchctrl.io import atomic_write, atomic_write_json, provenance


def test_atomic_write_keeps_the_old_file_on_failure(tmp_path: Path) -> None:
    target = tmp_path / "sub" / "out.json"
    atomic_write_json(target, {"a": 1})
    assert target.read_text().strip().startswith("{")
    mode = stat.S_IMODE(os.stat(target).st_mode)
    umask = os.umask(0)
    os.umask(umask)
    assert mode == 0o666 & ~umask

    def half_then_crash(tmp: Path) -> None:
        tmp.write_text("partial")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, half_then_crash)
    assert '"a": 1' in target.read_text()
    assert [p.name for p in target.parent.iterdir()] == ["out.json"]  # no temp file left


def test_provenance_has_version_commit_and_date() -> None:
    info = provenance()
    assert info["torchctrl_version"] and info["date"].endswith("+00:00")
    assert "git_commit" in info
