"""MuJoCo closed loops: any policy on B MuJoCo robots, as the kinematic simulator runs it.

:func:`simulate_mujoco` is :func:`torchctrl.sim.closed_loop` on a
:class:`~torchctrl.mujoco_sim.plant.MujocoPlant`: one policy call per control step serves all
seeds, and the disturbances w_k of :func:`torchctrl.sim.draw_noise` are applied once per
control period as pose perturbations (see :mod:`torchctrl.mujoco_sim.env`). The MuJoCo states
form a :class:`torchctrl.sim.Rollout`, beside MuJoCo's own chassis–obstacle contacts latched
per control step.

This package is a plant: it knows nothing of scores. Scoring sits on top, in
:mod:`torchctrl.evaluate` (:func:`~torchctrl.evaluate.evaluate_mujoco`,
:func:`~torchctrl.evaluate.summarize_mujoco`, :func:`~torchctrl.evaluate.kinematic_gap`,
:func:`~torchctrl.evaluate.format_mujoco_report`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from torchctrl.export import LoadedPolicy
from torchctrl.mujoco_sim.env import MujocoRobot
from torchctrl.mujoco_sim.mjcf import RobotConfig
from torchctrl.mujoco_sim.plant import MujocoPlant
from torchctrl.scenario import ConfigError, Scenario, load_scenario
from torchctrl.sim import Policy, Rollout, StepEvent, closed_loop

__all__ = [
    "TIPPED_DEG",
    "MujocoRollout",
    "simulate_mujoco",
    "check_scenario_matches",
    "resolve_scenario",
]

TIPPED_DEG = 30.0
"""A base tilted more than this (degrees) has tipped over; the evaluator reports the seed."""


@dataclass(frozen=True)
class MujocoRollout:
    """A batched MuJoCo closed-loop run: the kinematic-style record plus the physics extras."""

    rollout: Rollout
    """States, controls, noise, controller time and geometric clearance (MuJoCo states)."""
    contacts: torch.Tensor
    """[B, T] bool: a chassis–obstacle contact existed during control step k (latched)."""
    penetration: torch.Tensor
    """[B, T] deepest chassis–obstacle penetration in step k, metres (0 without contact)."""
    tilt: torch.Tensor
    """[B, T] tilt of the base after control step k, radians (0: upright; a sanity check)."""
    physics_s: float
    """Wall time spent in MuJoCo stepping for the whole batch, seconds (one core)."""
    substeps: int
    """MuJoCo steps per control period."""
    robot: RobotConfig
    """The robot's physical parameters."""


def simulate_mujoco(
    scenario: Scenario,
    policy: Policy,
    seeds: Sequence[int],
    robot: RobotConfig | None = None,
    steps: int | None = None,
    initial_state: Sequence[float] | None = None,
    progress: bool = False,
    on_step: Callable[[int, list[MujocoRobot]], None] | None = None,
) -> MujocoRollout:
    """Run ``policy`` on one MuJoCo robot per seed, in lock step.

    At step k: the policy sees the float32 states [B, 3] and k [B]; its controls (checked
    for shape and finiteness, clamped to the bounds, clamps counted) are held for Δ on each
    robot; then w_k of the seed (:func:`torchctrl.sim.draw_noise`) perturbs the base pose.

    Args:
        scenario: the task.
        policy: ``u[B, 2] = policy(state[B, 3] float32, k[B] int64)``.
        seeds: noise seeds, one robot each.
        robot: physical parameters (default :class:`RobotConfig`).
        steps: episode length T (default ``scenario.episode_steps``).
        initial_state: (x, y, θ) at rest (default the scenario's).
        progress: show a tqdm bar over the steps.
        on_step: called as ``on_step(k, robots)`` after every control step (e.g. rendering).

    Raises:
        SimulationError: the policy returned a wrong shape or a non-finite control.
    """
    plant = MujocoPlant(scenario, robot)
    notify: Callable[[StepEvent], None] | None = None
    if on_step is not None:
        callback = on_step
        notify = lambda event: callback(event.t, plant.robots)  # noqa: E731
    rollout = closed_loop(
        plant,
        policy,
        seeds,
        steps,
        initial_state,
        on_step=notify,
        progress="mujoco" if progress else None,
    )
    return MujocoRollout(
        rollout=rollout,
        contacts=rollout.info["collision"],
        penetration=rollout.info["penetration"],
        tilt=rollout.info["tilt"],
        physics_s=rollout.plant_s,
        substeps=plant.substeps,
        robot=plant.robot,
    )


_MUST_MATCH = ("dt", "reference", "v_bounds", "w_bounds")


def check_scenario_matches(scenario: Scenario, trained_for: Scenario) -> list[str]:
    """Fail if the policy cannot be meant for ``scenario``; return the fields that differ.

    Δ, the reference and the control bounds must match (the policy stores the reference and
    steps it with Δ); other differences (obstacles, noise, plant, cost, ...) are returned.
    """
    a, b = scenario.to_dict(), trained_for.to_dict()
    bad = [key for key in _MUST_MATCH if a[key] != b[key]]
    if bad:
        raise ConfigError(
            f"scenario: {scenario.name!r} differs from the scenario the policy was trained for "
            f"({trained_for.name!r}) in {bad}; a policy tracks its own reference with its own Δ"
        )
    return sorted(key for key in a if key not in ("name",) and a[key] != b[key])


def resolve_scenario(spec: str | None, loaded: LoadedPolicy) -> Scenario:
    """``None``/``"policy"``: the scenario in the policy's meta.json; else a preset or file."""
    if spec is None or spec == "policy":
        return loaded.scenario
    return load_scenario(spec)
