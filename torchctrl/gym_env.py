"""A Gymnasium ``Env`` (the ``gym`` extra): one robot on the kinematic plant or MuJoCo, with the
noise of :func:`torchctrl.sim.closed_loop`. Observation ``{"state": (x, y, θ) float64 Box(3),
"k": Discrete(T + 1)}``; action (v, ω), a float32 Box of the bounds (clipped); reward −L(e_k, u_k)
on e_k = x_k ⊖ r_k; terminated on a ``collision``, truncated at T. ``reset(seed=s)`` draws seed
s's noise (:func:`torchctrl.sim.draw_noise`): a policy follows its ``closed_loop`` trajectory."""

from __future__ import annotations

from typing import Any, Literal

import gymnasium
import numpy as np
import torch
from gymnasium import spaces

from torchctrl.model import error_state, reference_state, stage_cost
from torchctrl.plant import KinematicPlant, Plant
from torchctrl.scenario import ConfigError, Scenario, load_scenario
from torchctrl.sim import draw_noise

PlantKind = Literal["kinematic", "mujoco"]


class TrackingEnv(gymnasium.Env[dict[str, Any], np.ndarray]):
    """The tracking task on ``scenario`` (Scenario, preset or file) and ``plant`` (``"mujoco"``
    with ``robot``, a RobotConfig)."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self, scenario: Scenario | str = "seed", plant: PlantKind = "kinematic", robot: Any = None
    ) -> None:
        self.scenario = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        if plant == "mujoco":
            from torchctrl.mujoco_sim.plant import MujocoPlant

            self.plant: Plant = MujocoPlant(self.scenario, robot)
        elif plant == "kinematic":
            self.plant = KinematicPlant(self.scenario)
        else:
            raise ConfigError(f"plant: must be 'kinematic' or 'mujoco', got {plant!r}")
        sc, steps = self.scenario, self.scenario.episode_steps
        state = spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float64)
        self.observation_space = spaces.Dict({"state": state, "k": spaces.Discrete(steps + 1)})
        self._low = np.array(sc.control_low, dtype=np.float64)
        self._high = np.array(sc.control_high, dtype=np.float64)
        self.action_space = spaces.Box(self._low.astype(np.float32), self._high.astype(np.float32))
        self._state = np.array(sc.initial_state, dtype=np.float64)
        self._noise = torch.zeros(steps, 3, dtype=torch.float64)
        self._noise_seed = 0
        self._k = 0
        self._done = True

    def _obs(self) -> dict[str, Any]:
        return {"state": self._state.copy(), "k": np.int64(self._k)}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Robot at rest at the scenario's initial state, noise of ``seed`` (see the module)."""
        super().reset(seed=seed)
        sc = self.scenario
        self._noise_seed = int(seed if seed is not None else self.np_random.integers(2**63 - 1))
        self._noise = draw_noise(sc, self._noise_seed, sc.episode_steps)
        x0 = torch.tensor([sc.initial_state], dtype=torch.float64)
        self._state = self.plant.reset(x0)[0].numpy().copy()
        self._k = 0
        self._done = False
        return self._obs(), {"noise_seed": self._noise_seed}

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        """Hold (v, ω) for Δ, add the step's noise; reward −L(e_k, u_k)."""
        if self._done:
            raise RuntimeError("step: the episode has ended; call reset() first")
        u = np.asarray(action, dtype=np.float64).reshape(-1)
        if u.shape != (2,) or not np.isfinite(u).all():
            raise ValueError(f"action: expected 2 finite values (v, ω), got {action!r}")
        u = np.clip(u, self._low, self._high)
        sc = self.scenario
        error = error_state(self._state, reference_state(sc, self._k))
        reward = -float(stage_cost(error, u, sc.cost))
        controls = torch.from_numpy(u)[None]
        self._state = self.plant.step(controls, self._noise[self._k][None])[0].numpy().copy()
        self._k += 1
        reports = {key: value[0].item() for key, value in self.plant.info().items()}
        terminated = bool(reports["collision"])
        truncated = not terminated and self._k >= sc.episode_steps
        self._done = terminated or truncated
        info = {**reports, "noise_seed": self._noise_seed}
        return self._obs(), reward, terminated, truncated, info
