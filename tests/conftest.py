"""Shared fixtures and helpers (imported by several test modules: ``from tests.conftest import
...``). Scenarios are immutable, so module-level presets are safe to share."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import torch

from torchctrl.scenario import LissajousReference, Scenario, preset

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


# --------------------------------------------------------------------------- GPI: a tiny MDP
PERIOD = 4
"""Reference period of :func:`tiny_scenario` (so dense matrices stay small)."""


def tiny_scenario(noise=(0.04, 0.04, 0.004), plant="exact") -> Scenario:
    """The seed task with a 4-step reference period (so dense matrices stay small)."""
    dt = 0.5
    a = 2 * math.pi / (PERIOD * dt)
    ref = LissajousReference(frequency=(a, 3 * a), period_steps=PERIOD, amplitude=(1.0, 1.0))
    return preset("seed").replace(reference=ref, noise_std=tuple(noise), plant=plant, name="tiny")


def tiny_grid() -> Any:
    """A 5 × 5 × 4 grid with 2 × 2 actions over ±2 m."""
    from torchctrl.gpi import GridConfig

    return GridConfig(
        x_points=5,
        y_points=5,
        theta_bins=4,
        x_range=(-2.0, 2.0),
        y_range=(-2.0, 2.0),
        v_actions=2,
        w_actions=2,
    )


def tiny_model(noise=(0.04, 0.04, 0.004), grid=None, mdp=None, plant="exact") -> Any:
    """The transition model of :func:`tiny_scenario` on :func:`tiny_grid` (or ``grid``)."""
    from torchctrl.gpi import Grid, MDPConfig, build_transitions

    sc = tiny_scenario(noise, plant)
    return build_transitions(sc, Grid(grid or tiny_grid(), sc), mdp or MDPConfig())


# --------------------------------------------------------------------------- distillation
def small_network() -> Any:
    """A small MLP configuration (4 reference points ahead, two hidden layers of 16)."""
    from torchctrl.distill.config import NetworkConfig

    return NetworkConfig(ref_offsets=(0, 1, 3, 6), hidden=(16, 16))


def random_mlp_policy(scenario: Scenario, config: Any = None, scale: float = 1.0) -> Any:
    """An MLPPolicy with seeded random weights and a non-trivial normalisation (weights scaled
    by ``scale`` so that the output saturates for a large one); ``config`` defaults to
    :func:`small_network`."""
    from torchctrl.distill.network import MLPPolicy

    torch.manual_seed(0)
    policy = MLPPolicy(scenario, config or small_network()).eval()
    with torch.no_grad():
        states = torch.randn(500, 3) * torch.tensor([2.0, 2.0, 3.0])
        policy.set_normalisation(policy.features(states, torch.randint(0, 100, (500,))))
        for p in policy.net.parameters():
            p.mul_(scale)
    return policy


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
