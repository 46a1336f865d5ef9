"""The one closed loop reproduces the recorded trajectories of the loops it replaced."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from torchctrl.export import load_policy
from torchctrl.policies import ProportionalPolicy
from torchctrl.scenario import preset
from torchctrl.sim import simulate

REFERENCE = Path(__file__).parent / "data" / "closed_loop_reference.json"
"""States recorded with the per-plant loops before :func:`torchctrl.sim.closed_loop`
existed (``sim.simulate`` and ``mujoco_sim.evaluate.simulate_mujoco`` at commit fda8256)."""

SHIPPED_MLP = Path(__file__).resolve().parents[1] / "checkpoints" / "mlp.pt"


@pytest.fixture(scope="module")
def recorded() -> dict[str, list]:
    return json.loads(REFERENCE.read_text())


def _policy(kind: str, scenario):
    if kind == "baseline":
        return torch.jit.script(ProportionalPolicy(scenario))
    return load_policy(SHIPPED_MLP).module


@pytest.mark.parametrize("name", ["seed", "course2025"])
@pytest.mark.parametrize("kind", ["baseline", "mlp"])
def test_kinematic_states_match_the_recorded_loop(recorded, name: str, kind: str) -> None:
    scenario = preset(name)
    states = simulate(scenario, _policy(kind, scenario), [0, 5, 17], steps=40).states
    expected = torch.tensor(recorded[f"kinematic/{name}/{kind}"], dtype=torch.float64)
    torch.testing.assert_close(states, expected, atol=1e-12, rtol=0)


@pytest.mark.parametrize(("kind", "seeds", "steps"), [("mlp", [3, 4], 12), ("baseline", [1], 14)])
def test_mujoco_states_match_the_recorded_loop(recorded, kind: str, seeds, steps: int) -> None:
    from torchctrl.mujoco_sim.evaluate import simulate_mujoco

    scenario = preset("seed").replace(episode_steps=steps)
    result = simulate_mujoco(scenario, _policy(kind, scenario), seeds)
    expected = torch.tensor(recorded[f"mujoco/seed/{kind}"], dtype=torch.float64)
    torch.testing.assert_close(result.rollout.states, expected, atol=1e-12, rtol=0)
    assert result.contacts.tolist() == recorded[f"mujoco/seed/{kind}/contacts"]
