"""The Gymnasium adapter: the env checker, and the same trajectory as the closed loop."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from torchctrl.export import load_policy  # noqa: E402
from torchctrl.gym_env import TrackingEnv  # noqa: E402
from torchctrl.model import error_state, reference_state, stage_cost  # noqa: E402
from torchctrl.plant import KinematicPlant  # noqa: E402
from torchctrl.policies import ProportionalPolicy  # noqa: E402
from torchctrl.scenario import ConfigError, preset  # noqa: E402
from torchctrl.sim import closed_loop  # noqa: E402

SHIPPED_MLP = Path(__file__).resolve().parents[1] / "checkpoints" / "mlp.pt"


def _drive(env: TrackingEnv, policy, seed: int) -> tuple[np.ndarray, list[float], list[dict]]:
    """States x_0 … x_t, rewards and infos of one episode of ``policy`` through ``env``."""
    obs, _ = env.reset(seed=seed)
    states, rewards, infos = [obs["state"]], [], []
    done = False
    while not done:
        state = torch.tensor(obs["state"], dtype=torch.float32)[None]
        u = policy(state, torch.tensor([int(obs["k"])], dtype=torch.int64))
        obs, reward, terminated, truncated, info = env.step(u[0].numpy())
        states.append(obs["state"])
        rewards.append(reward)
        infos.append(info)
        done = terminated or truncated
    return np.stack(states), rewards, infos


def _checked(env: TrackingEnv) -> list[str]:
    """check_env on ``env``; returns the warnings it gave (failures raise)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    return [str(w.message) for w in caught]


@pytest.mark.parametrize("plant", ["kinematic", "mujoco"])
def test_env_checker_passes(plant: str) -> None:
    env = TrackingEnv(preset("seed").replace(episode_steps=6), plant=plant)
    messages = _checked(env)
    # The checker's only advice: (v, ω) stay in physical units (not rescaled to [−1, 1]), and
    # the state is unbounded (θ is unwrapped, positions are not boxed in).
    advice = ("symmetric and normalized", "value is -infinity", "value is infinity")
    assert all(any(a in m for a in advice) for m in messages), messages
    assert env.observation_space["state"].shape == (3,)
    assert env.observation_space["k"].n == 7
    np.testing.assert_allclose(env.action_space.low, preset("seed").control_low, rtol=1e-6)


def test_kinematic_env_follows_the_closed_loop_exactly() -> None:
    scenario = preset("seed")
    policy = load_policy(SHIPPED_MLP).module
    states, rewards, infos = _drive(TrackingEnv(scenario), policy, seed=11)
    rollout = closed_loop(KinematicPlant(scenario), policy, [11])
    assert states.shape == (scenario.episode_steps + 1, 3)  # truncated at T, no collision
    np.testing.assert_array_equal(states, rollout.states[0].numpy())
    # reward: minus the stage cost on the aligned error of the state the action was taken in
    k = torch.arange(scenario.episode_steps)
    error = error_state(rollout.states[0, :-1], reference_state(scenario, k))
    cost = stage_cost(error, rollout.controls[0], scenario.cost)
    np.testing.assert_allclose(rewards, (-cost).numpy(), rtol=1e-12, atol=1e-12)
    assert all(info["noise_seed"] == 11 and not info["collision"] for info in infos)


def test_collision_terminates_the_episode() -> None:
    scenario = preset("seed")
    policy = torch.jit.script(ProportionalPolicy(scenario))  # drives through the obstacles
    states, _, infos = _drive(TrackingEnv(scenario), policy, seed=2)
    rollout = closed_loop(KinematicPlant(scenario), policy, [2])
    first = int(rollout.info["collision"][0].nonzero()[0])
    assert len(infos) == first + 1 and infos[-1]["collision"]
    np.testing.assert_array_equal(states, rollout.states[0, : first + 2].numpy())


def test_mujoco_env_follows_the_mujoco_loop() -> None:
    from torchctrl.mujoco_sim.evaluate import simulate_mujoco

    scenario = preset("seed").replace(episode_steps=8)
    policy = load_policy(SHIPPED_MLP).module
    states, _, infos = _drive(TrackingEnv(scenario, plant="mujoco"), policy, seed=4)
    result = simulate_mujoco(scenario, policy, [4])
    np.testing.assert_array_equal(states, result.rollout.states[0].numpy())
    assert [i["penetration"] for i in infos] == result.penetration[0].tolist()


def test_unseeded_reset_and_bad_input() -> None:
    env = TrackingEnv("seed")
    _, info = env.reset()
    assert isinstance(info["noise_seed"], int)
    with pytest.raises(ValueError, match="^action:"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ConfigError, match="^plant:"):
        TrackingEnv("seed", plant="euler")  # type: ignore[arg-type]
