"""The plant protocol of every closed loop, and the batched kinematic plant.

A plant holds B robots (one per noise seed), x_{k+1} = f(x_k, u_k) + w_k per control period
(``docs/problem.md``); tensors are float64 on the CPU, controls arrive clamped to the bounds. The
closed loop (:func:`torchctrl.sim.closed_loop`) draws the noise and calls the policy.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

from torchctrl.model import dynamics, obstacle_clearance
from torchctrl.scenario import Scenario


@runtime_checkable
class Plant(Protocol):
    """B robots of one scenario, stepped together."""

    scenario: Scenario
    """The task the robots run in (Δ, bounds, obstacles, plant model)."""

    def reset(self, initial_states: torch.Tensor) -> torch.Tensor:
        """Robots at rest at ``initial_states`` [B, 3]; returns the states [B, 3]."""
        ...

    def step(self, controls: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Hold ``controls`` [B, 2] for Δ, then add the noise [B, 3]; returns the states [B, 3]."""
        ...

    def info(self) -> dict[str, torch.Tensor]:
        """[B] tensors about the last step: always ``"collision"`` (bool, the robot disc touched
        an obstacle), plus the plant's own (MuJoCo: penetration depth, tilt)."""
        ...


class KinematicPlant:
    """The scenario's plant model (:func:`torchctrl.model.dynamics`), batched, in float64.

    ``collision`` after a step: the new state's robot disc overlaps an obstacle.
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
