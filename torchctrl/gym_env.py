"""A Gymnasium ``Env`` over the same plants and noise as :func:`torchctrl.sim.closed_loop`.

Install with the ``gym`` extra (``pip install -e '.[gym]'``, Gymnasium ≥ 1.0). One episode is
one robot (B = 1) of the scenario, on the kinematic plant (:class:`torchctrl.plant.KinematicPlant`)
or on MuJoCo (:class:`torchctrl.mujoco_sim.plant.MujocoPlant`):

* **observation**: a ``Dict`` with ``"state"``, (x, y, θ) float64 ``Box(3)`` (θ unwrapped, as
  the plant integrates it), and ``"k"``, the step index, ``Discrete(T + 1)``;
* **action**: (v, ω), a float32 ``Box`` within the scenario's control bounds (an action
  outside them is clipped, as the closed loop clamps a policy's control);
* **reward**: −L(e_k, u_k), the stage cost of ``docs/problem.md``
  (:func:`torchctrl.model.stage_cost`) on the aligned error e_k = x_k ⊖ r_k of the state the
  action was taken in;
* **terminated**: the step's ``collision`` report (the robot disc touched an obstacle:
  geometric on the kinematic plant, MuJoCo's chassis–obstacle contact on MuJoCo);
* **truncated**: at the episode length T (``scenario.episode_steps``).

``reset(seed=s)`` draws the motion noise :func:`torchctrl.sim.draw_noise` of seed s for the
whole episode, so a policy driven through the Env on seed s follows exactly the trajectory
``closed_loop`` gives it on seed s. Without a seed, the noise seed is drawn from the Env's
``np_random``. ``info`` holds the plant's reports of the step and the ``noise_seed``.
"""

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

__all__ = ["TrackingEnv"]

PlantKind = Literal["kinematic", "mujoco"]


def _make_plant(scenario: Scenario, plant: str, robot: Any) -> Plant:
    if plant == "kinematic":
        return KinematicPlant(scenario)
    if plant == "mujoco":
        from torchctrl.mujoco_sim.plant import MujocoPlant

        return MujocoPlant(scenario, robot)
    raise ConfigError(f"plant: must be 'kinematic' or 'mujoco', got {plant!r}")


class TrackingEnv(gymnasium.Env[dict[str, Any], np.ndarray]):
    """The tracking task as a Gymnasium environment (see the module docstring).

    Args:
        scenario: a :class:`~torchctrl.scenario.Scenario`, a preset name or a scenario file.
        plant: ``"kinematic"`` (the scenario's plant model) or ``"mujoco"``.
        robot: MuJoCo robot parameters (:class:`torchctrl.mujoco_sim.mjcf.RobotConfig`).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self, scenario: Scenario | str = "seed", plant: PlantKind = "kinematic", robot: Any = None
    ) -> None:
        self.scenario = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        self.plant_kind = plant
        self.plant = _make_plant(self.scenario, plant, robot)
        sc = self.scenario
        self.observation_space = spaces.Dict(
            {
                "state": spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float64),
                "k": spaces.Discrete(sc.episode_steps + 1),
            }
        )
        self.action_space = spaces.Box(
            np.array(sc.control_low, dtype=np.float32),
            np.array(sc.control_high, dtype=np.float32),
            dtype=np.float32,
        )
        self._low = np.array(sc.control_low, dtype=np.float64)
        self._high = np.array(sc.control_high, dtype=np.float64)
        self._state = np.array(sc.initial_state, dtype=np.float64)
        self._noise = torch.zeros(sc.episode_steps, 3, dtype=torch.float64)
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
        self._noise_seed = (
            int(seed) if seed is not None else int(self.np_random.integers(2**63 - 1))
        )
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
        return (
            self._obs(),
            reward,
            terminated,
            truncated,
            {**reports, "noise_seed": self._noise_seed},
        )
