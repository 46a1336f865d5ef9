"""B MuJoCo robots (one shared model) as a :class:`torchctrl.plant.Plant`; ``info`` per row:
``collision`` (bool), ``penetration`` (float64 m, the deepest), ``tilt`` (float64 rad)."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import numpy as np
import torch

from torchctrl.mujoco_sim.env import MujocoRobot
from torchctrl.mujoco_sim.mjcf import RobotConfig
from torchctrl.scenario import Scenario


class MujocoPlant:
    """One MuJoCo robot per batch row; :meth:`reset` adds or drops robots to match the batch."""

    def __init__(
        self, scenario: Scenario, robot: RobotConfig | None = None, markers: bool = True
    ) -> None:
        self.scenario = scenario
        self.robot = robot or RobotConfig()
        self.robots = [MujocoRobot(scenario, self.robot, markers=markers)]
        self.substeps = self.robots[0].substeps
        """MuJoCo steps per control period."""
        self.commands = np.zeros((1, 2))
        """[B, 2] the controls of the step in progress (or of the last one)."""
        self.on_substep: Callable[[int, int], None] | None = None
        """Called as ``on_substep(row, substep)`` after every MuJoCo step (rendering)."""
        self._info: dict[str, torch.Tensor] = {}

    def reset(self, initial_states: torch.Tensor) -> torch.Tensor:
        states = torch.as_tensor(initial_states, dtype=torch.float64)
        batch = int(states.shape[0])
        del self.robots[batch:]
        while len(self.robots) < batch:
            self.robots.append(self.robots[0].clone())
        for bot, x0 in zip(self.robots, states.tolist(), strict=True):
            bot.reset(x0)
        self.commands = np.zeros((batch, 2))
        return torch.tensor(np.stack([bot.state for bot in self.robots]))

    def step(self, controls: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        u = controls.detach().to(torch.float64).numpy()
        w = noise.detach().to(torch.float64).numpy()
        self.commands = u
        hook = self.on_substep
        steps = [
            bot.step(u[b], w[b], on_substep=None if hook is None else partial(hook, b))
            for b, bot in enumerate(self.robots)
        ]
        infos = [info for _, info in steps]
        self._info = {
            "collision": torch.tensor([i.contact for i in infos], dtype=torch.bool),
            "penetration": torch.tensor([i.max_penetration for i in infos], dtype=torch.float64),
            "tilt": torch.tensor([bot.tilt for bot in self.robots], dtype=torch.float64),
        }
        return torch.from_numpy(np.stack([state for state, _ in steps]))

    def info(self) -> dict[str, torch.Tensor]:
        return self._info
