"""MuJoCo closed loops (:func:`torchctrl.sim.closed_loop` on a MujocoPlant); scoring: evaluate."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from torchctrl.mujoco_sim.mjcf import RobotConfig
from torchctrl.mujoco_sim.plant import MujocoPlant
from torchctrl.scenario import ConfigError, Scenario
from torchctrl.sim import Policy, Rollout, closed_loop, concat_rollouts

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


def concat_mujoco_rollouts(runs: Sequence[MujocoRollout]) -> MujocoRollout:
    """The rows of ``runs`` (one scenario and robot) as one MujocoRollout, in order; the physics
    time is summed (:func:`torchctrl.sim.concat_rollouts`)."""
    first = runs[0]
    rows = {key: torch.cat([getattr(r, key) for r in runs]) for key in _MUJOCO_BATCHED}
    physics_s = sum(r.physics_s for r in runs)
    rollout = concat_rollouts([r.rollout for r in runs])
    return MujocoRollout(
        rollout, **rows, physics_s=physics_s, substeps=first.substeps, robot=first.robot
    )


_MUJOCO_BATCHED = ("contacts", "penetration", "tilt")


def _cec_seed_worker(
    args: tuple[dict[str, Any], Any, RobotConfig | None, int | None, Any],
) -> Callable[[int], MujocoRollout]:
    """A process's runner of one seed in MuJoCo: one CECPolicy (one compiled NLP) per process,
    with the guide its parent solved (:func:`~torchctrl.cec.controller.cec_guide`)."""
    from torchctrl.cec import CECPolicy

    spec, config, robot, steps, guide = args
    scenario = Scenario.from_dict(spec)
    policy = CECPolicy(scenario, config, record=False, guide=guide)
    return lambda seed: simulate_mujoco(scenario, policy, [seed], robot, steps)


def simulate_mujoco_cec(
    scenario: Scenario,
    config: Any,
    seeds: Sequence[int],
    parallel: Any = None,
    robot: RobotConfig | None = None,
    steps: int | None = None,
) -> MujocoRollout:
    """:func:`simulate_mujoco` of the CEC (``config``: a ``CECConfig``, None for the default), a
    task per seed where ``parallel`` (a :class:`~torchctrl.parallel.ParallelConfig`) says. Each
    row has its own controller and its own MuJoCo robot, so the rows are the batched run's, bit
    for bit. The guide, where the config uses one, is solved once here (cached per process:
    after the kinematic runs of the same scenario and config it costs nothing) and handed to
    the workers, so that no worker solves it again."""
    from torchctrl.cec import CECConfig
    from torchctrl.cec.controller import cec_guide
    from torchctrl.parallel import ParallelConfig, parallel_map

    config = config or CECConfig()
    args = (scenario.to_dict(), config, robot, steps, cec_guide(scenario, config))
    where = parallel or ParallelConfig(workers=1)
    return concat_mujoco_rollouts(
        parallel_map(_cec_seed_worker, args, [int(s) for s in seeds], where)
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
