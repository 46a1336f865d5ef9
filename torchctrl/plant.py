"""The plant protocol of every closed loop, and the batched kinematic plant.

A plant holds B robots (one per noise seed) and advances them one control period at a time:

* ``reset(initial_states [B, 3]) -> states [B, 3]`` puts robot b at rest at its (x, y, θ);
* ``step(controls [B, 2], noise [B, 3]) -> states [B, 3]`` holds u_k = (v, ω) for Δ and adds
  the motion noise w_k, so that x_{k+1} = f(x_k, u_k) + w_k (``docs/problem.md``);
* ``info() -> {name: [B] tensor}`` says what happened during the last step. Every plant
  reports ``"collision"`` (bool): the robot disc touched an obstacle in that step. Other
  entries are the plant's own (MuJoCo: penetration depth, tilt).

All tensors are float64 on the CPU (``collision`` is bool). Controls arrive already clamped to
the scenario's bounds. A plant knows nothing of policies, noise seeds or scores: the closed
loop (:func:`torchctrl.sim.closed_loop`) draws the noise and calls the policy; the metrics
(:mod:`torchctrl.metrics`) score the recorded states.

:class:`KinematicPlant` is the scenario's plant model (:func:`torchctrl.model.dynamics`,
``"exact"`` or ``"euler"``); the MuJoCo plant is
:class:`torchctrl.mujoco_sim.plant.MujocoPlant`.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

from torchctrl.model import dynamics, obstacle_clearance
from torchctrl.scenario import Scenario

__all__ = ["Plant", "KinematicPlant"]


@runtime_checkable
class Plant(Protocol):
    """B robots of one scenario, stepped together (see the module docstring)."""

    scenario: Scenario
    """The task the robots run in (Δ, bounds, obstacles, plant model)."""

    def reset(self, initial_states: torch.Tensor) -> torch.Tensor:
        """Robots at rest at ``initial_states`` [B, 3]; returns the states [B, 3]."""
        ...

    def step(self, controls: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Apply ``controls`` [B, 2] for Δ, then the noise [B, 3]; returns the states [B, 3]."""
        ...

    def info(self) -> dict[str, torch.Tensor]:
        """[B] tensors about the last step; always ``"collision"`` (bool)."""
        ...


class KinematicPlant:
    """The scenario's kinematic plant x_{k+1} = f(x_k, u_k) + w_k, batched, in float64.

    ``collision`` after a step is the geometric check of the new state: the robot disc
    overlaps an obstacle (centre distance < obstacle radius + robot radius).
    """

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self._states = torch.empty(0, 3, dtype=torch.float64)

    @property
    def states(self) -> torch.Tensor:
        """[B, 3] float64 current states (the policy sees them rounded to float32)."""
        return self._states

    def reset(self, initial_states: torch.Tensor) -> torch.Tensor:
        self._states = torch.as_tensor(initial_states, dtype=torch.float64).clone()
        return self._states

    def step(self, controls: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        sc = self.scenario
        self._states = dynamics(self._states, controls, sc.dt, sc.plant, noise)
        return self._states

    def info(self) -> dict[str, torch.Tensor]:
        clear = obstacle_clearance(self._states[:, 0], self._states[:, 1], self.scenario)
        if not clear:
            return {"collision": torch.zeros(self._states.shape[0], dtype=torch.bool)}
        return {"collision": torch.stack(clear, dim=-1).min(dim=-1).values < 0}
