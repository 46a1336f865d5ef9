"""Shared fixtures and helpers (imported by several test modules: ``from tests.conftest import
...``). Scenarios are immutable, so module-level presets are safe to share."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchctrl.distill.config import NetworkConfig
from torchctrl.distill.network import MLPPolicy
from torchctrl.gpi import Grid, GridConfig, MDPConfig, TransitionModel, build_transitions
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
GPI_PERIOD = 4
"""Reference period of :func:`gpi_tiny_scenario` (so that dense matrices stay small)."""

GPI_TINY_GRID = GridConfig(
    x_points=5,
    y_points=5,
    theta_bins=4,
    x_range=(-2.0, 2.0),
    y_range=(-2.0, 2.0),
    v_actions=2,
    w_actions=2,
)


def gpi_tiny_scenario(noise=(0.04, 0.04, 0.004), plant="exact") -> Scenario:
    """The seed task with a 4-step reference period."""
    dt = 0.5
    a = 2 * math.pi / (GPI_PERIOD * dt)
    ref = LissajousReference(frequency=(a, 3 * a), period_steps=GPI_PERIOD, amplitude=(1.0, 1.0))
    return preset("seed").replace(reference=ref, noise_std=tuple(noise), plant=plant, name="tiny")


def gpi_tiny_model(
    noise=(0.04, 0.04, 0.004), grid=GPI_TINY_GRID, mdp=None, plant="exact"
) -> TransitionModel:
    """The MDP of :func:`gpi_tiny_scenario` on :data:`GPI_TINY_GRID`."""
    sc = gpi_tiny_scenario(noise, plant)
    return build_transitions(sc, Grid(grid, sc), mdp or MDPConfig())


# --------------------------------------------------------------------------- MLP: random weights
SMALL_NETWORK = NetworkConfig(ref_offsets=(0, 1, 3, 6), hidden=(16, 16))


def random_mlp_policy(
    scenario: Scenario, config: NetworkConfig = SMALL_NETWORK, scale: float = 1.0
) -> MLPPolicy:
    """A policy with seeded random weights and a non-trivial normalisation (weights scaled
    by ``scale`` so that the output saturates for a large one)."""
    torch.manual_seed(0)
    policy = MLPPolicy(scenario, config).eval()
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
