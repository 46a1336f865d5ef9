"""Shared fixtures. Scenarios are immutable, so module-level presets are safe to share."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from torchctrl.scenario import Scenario, preset

REPO_ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def seed_scenario() -> Scenario:
    return preset("seed")


@pytest.fixture
def course_scenario() -> Scenario:
    return preset("course2025")


def run_python(code: str, cwd: Path | None = None, timeout: float = 300) -> str:
    """Run ``code`` in a fresh Python process; return stdout (fails the test on error)."""
    env = dict(os.environ)
    env.setdefault("PYTHONWARNINGS", "ignore::DeprecationWarning")
    proc = subprocess.run(
        [sys.executable, "-c", code],
        cwd=cwd or REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )
    assert proc.returncode == 0, f"subprocess failed:\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


def run_cli(
    *args: str, cwd: Path | None = None, timeout: float = 300
) -> subprocess.CompletedProcess[str]:
    """``python3 -m torchctrl.cli ARGS`` in a fresh process, as a user runs it."""
    env = {**os.environ, "PYTHONWARNINGS": "ignore::DeprecationWarning"}
    return subprocess.run(
        [sys.executable, "-m", "torchctrl.cli", *args],
        cwd=cwd or REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )
