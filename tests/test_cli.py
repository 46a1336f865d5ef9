"""The command line, as a user runs it (in a subprocess)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from tests.conftest import REPO_ROOT


def _cli(*args: str, cwd: Path = REPO_ROOT) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONWARNINGS": "ignore::DeprecationWarning"}
    return subprocess.run(
        [sys.executable, "-m", "torchctrl.cli", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )


def test_help_lists_every_command() -> None:
    proc = _cli("--help")
    assert proc.returncode == 0
    for command in ("pipeline", "eval", "gpi", "cec", "demos", "distill", "mujoco", "scenario"):
        assert command in proc.stdout


def test_eval_json_and_plot(tmp_path: Path) -> None:
    plot = tmp_path / "traj.png"
    out = tmp_path / "eval.json"
    proc = _cli("eval", "--seeds", "3", "--json", "--out", str(out), "--plot", str(plot))
    assert proc.returncode == 0, proc.stderr
    records = json.loads(proc.stdout)
    assert [r["scenario"] for r in records] == ["seed", "course2025"]
    assert all(r["seeds"] == [0, 1, 2] for r in records)
    saved = json.loads(out.read_text())
    assert saved["records"][0]["course"] == records[0]["course"]
    assert saved["provenance"]["torchctrl_version"]
    from matplotlib.image import imread

    for name in ("seed", "course2025"):
        image = imread(tmp_path / f"traj_{name}.png")
        assert image.shape[0] > 300 and float(np.std(image[..., :3])) > 0.05


def test_table_output_and_config_errors(tmp_path: Path) -> None:
    proc = _cli("eval", "--seeds", "2", "--scenario", "course2025")
    assert proc.returncode == 0, proc.stderr
    assert "baseline" in proc.stdout and "course err_trans" in proc.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text('base = "seed"\nnoise_std = [-1.0, 0.0, 0.0]\n')
    proc = _cli("eval", "--seeds", "2", "--scenario", str(bad))
    assert proc.returncode == 2
    assert "noise_std" in proc.stderr
    proc = _cli("scenario", "seed", "--save", str(tmp_path / "mine.toml"))
    assert proc.returncode == 0 and (tmp_path / "mine.toml").exists()
    proc = _cli("eval", "--scenario", "nonexistent")
    assert proc.returncode == 2 and "unknown scenario preset" in proc.stderr
