"""MuJoCo closed loops (:func:`torchctrl.sim.closed_loop` on a MujocoPlant); scoring: evaluate."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from torchctrl.mujoco_sim.mjcf import RobotConfig
from torchctrl.mujoco_sim.plant import MujocoPlant
from torchctrl.scenario import ConfigError, Scenario
from torchctrl.sim import Policy, Rollout, closed_loop

TIPPED_DEG = 30.0
"""A base tilted more than this (degrees) has tipped over; the evaluator reports the seed."""


@dataclass(frozen=True)
class MujocoRollout:
    """A batched MuJoCo closed-loop run: the kinematic-style record plus the physics extras."""

    rollout: Rollout  # the MuJoCo states, controls, noise, controller times, clearances
    contacts: torch.Tensor  # [B, T] bool: a chassis–obstacle contact during step k (latched)
    penetration: torch.Tensor  # [B, T] its deepest penetration in step k, m (0: no contact)
    tilt: torch.Tensor  # [B, T] tilt of the base after step k, rad (0: upright)
    physics_s: float  # wall time of the MuJoCo stepping for the whole batch, s
    substeps: int  # MuJoCo steps per control period
    robot: RobotConfig


def simulate_mujoco(
    scenario: Scenario,
    policy: Policy,
    seeds: Sequence[int],
    robot: RobotConfig | None = None,
    steps: int | None = None,
    progress: bool = False,
) -> MujocoRollout:
    """Run ``policy`` on one MuJoCo robot per seed in lock step (``torchctrl.sim.closed_loop``)."""
    plant = MujocoPlant(scenario, robot)
    rollout = closed_loop(plant, policy, seeds, steps, progress="mujoco" if progress else None)
    contacts, depth, tilt = (rollout.info[key] for key in ("collision", "penetration", "tilt"))
    return MujocoRollout(
        rollout, contacts, depth, tilt, rollout.plant_s, plant.substeps, plant.robot
    )


_MUST_MATCH = ("dt", "reference", "v_bounds", "w_bounds")


def check_scenario_matches(scenario: Scenario, trained_for: Scenario) -> list[str]:
    """The fields (obstacles, noise, plant, ...) in which ``scenario`` differs from the one the
    policy was trained for; Δ, the reference and the bounds must match (ConfigError)."""
    a, b = scenario.to_dict(), trained_for.to_dict()
    bad = [key for key in _MUST_MATCH if a[key] != b[key]]
    if bad:
        raise ConfigError(
            f"scenario: {scenario.name!r} differs from the scenario the policy was trained for "
            f"({trained_for.name!r}) in {bad}; a policy tracks its own reference with its own Δ"
        )
    return sorted(key for key in a if key not in ("name",) and a[key] != b[key])
