"""The one closed loop reproduces the recorded trajectories of the loops it replaced."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from torchctrl.export import load_policy
from torchctrl.policies import ProportionalPolicy
from torchctrl.scenario import preset
from torchctrl.sim import closed_loop, simulate

REFERENCE = Path(__file__).parent / "data" / "closed_loop_reference.json"
"""States recorded with the per-plant loops before :func:`torchctrl.sim.closed_loop`
existed (``sim.simulate`` and ``mujoco_sim.evaluate.simulate_mujoco`` at commit fda8256)."""

SHIPPED_MLP = Path(__file__).parent / "data" / "mlp_reference.pt"
"""The mlp.pt the reference states were recorded with (shipped before the loops were merged)."""

RECORDED_ATOL = 1e-5
"""Metres / radians. The policies run in float32, and torch's float32 kernels differ in the last
bit between CPU instruction sets (the states were recorded on another CPU than e.g. an AVX2-only
one), so the recorded states are matched to within 1e-5, not bit for bit: a change of semantics
(a shifted noise index, a missed clamp, another plant) moves a state by centimetres within a
step or two. :func:`test_closed_loop_is_the_plain_loop_bit_for_bit` checks the loop exactly."""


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
    torch.testing.assert_close(states, expected, atol=RECORDED_ATOL, rtol=0)


@pytest.mark.parametrize("name", ["seed", "course2025"])
@pytest.mark.parametrize("kind", ["baseline", "mlp"])
def test_closed_loop_is_the_plain_loop_bit_for_bit(name: str, kind: str) -> None:
    from torchctrl.model import dynamics
    from torchctrl.sim import draw_noise

    scenario = preset(name)
    policy, seeds, steps = _policy(kind, scenario), [0, 5, 17], 40
    states = simulate(scenario, policy, seeds, steps=steps).states
    noise = torch.stack([draw_noise(scenario, s, steps) for s in seeds])
    low = torch.tensor(scenario.control_low, dtype=torch.float64)
    high = torch.tensor(scenario.control_high, dtype=torch.float64)
    x = torch.tensor(scenario.initial_state, dtype=torch.float64).expand(len(seeds), 3)
    plain = [x]
    for k in range(steps):  # x_{k+1} = f(x_k, clamp(π(float32 x_k, k))) + w_k
        u = policy(x.float(), torch.full((len(seeds),), k, dtype=torch.int64)).double()
        x = dynamics(x, torch.clamp(u, low, high), scenario.dt, scenario.plant, noise[:, k])
        plain.append(x)
    torch.testing.assert_close(states, torch.stack(plain, dim=1), atol=1e-12, rtol=0)


@pytest.mark.parametrize(("kind", "seeds", "steps"), [("mlp", [3, 4], 12), ("baseline", [1], 14)])
def test_mujoco_states_match_the_recorded_loop(recorded, kind: str, seeds, steps: int) -> None:
    from torchctrl.mujoco_sim.evaluate import simulate_mujoco

    scenario = preset("seed").replace(episode_steps=steps)
    result = simulate_mujoco(scenario, _policy(kind, scenario), seeds)
    expected = torch.tensor(recorded[f"mujoco/seed/{kind}"], dtype=torch.float64)
    contacts = recorded[f"mujoco/seed/{kind}/contacts"]
    assert result.contacts.tolist() == contacts
    # through the last contact: leaving one amplifies a last-bit difference to millimetres
    touched = [t for row in contacts for t, hit in enumerate(row) if hit]
    until = max(touched) + 1 if touched else steps + 1
    torch.testing.assert_close(
        result.rollout.states[:, :until], expected[:, :until], atol=RECORDED_ATOL, rtol=0
    )


def test_both_plants_follow_the_protocol_and_report_collisions() -> None:
    from torchctrl.mujoco_sim.plant import MujocoPlant
    from torchctrl.plant import KinematicPlant, Plant

    scenario = preset("seed").replace(episode_steps=14)
    policy = _policy("baseline", scenario)  # drives into an obstacle around step 6
    for plant in (KinematicPlant(scenario), MujocoPlant(scenario)):
        assert isinstance(plant, Plant)
        run = closed_loop(plant, policy, [1])
        assert run.info["collision"].shape == (1, 14) and bool(run.info["collision"].any())
    kinematic = closed_loop(KinematicPlant(scenario), policy, [1])
    assert torch.equal(kinematic.info["collision"], kinematic.collisions[:, 1:])


def test_closed_loop_options_and_bad_input() -> None:
    from torchctrl.plant import KinematicPlant
    from torchctrl.sim import StepEvent, draw_noise

    scenario = preset("seed")
    policy = _policy("baseline", scenario)
    events: list[StepEvent] = []
    x0 = torch.tensor([[0.0, 0.0, 0.0], [1.0, -1.0, 0.5]], dtype=torch.float64)
    noise = torch.zeros(2, 5, 3, dtype=torch.float64)
    run = closed_loop(
        KinematicPlant(scenario), policy, [0, 1], 5, x0, first_step=7, noise=noise,
        on_step=events.append,
    )  # fmt: skip
    assert (
        torch.equal(run.states[:, 0], x0) and run.first_step == 7 and torch.equal(run.noise, noise)
    )
    assert [e.k for e in events] == [7, 8, 9, 10, 11] and [e.t for e in events] == list(range(5))
    assert torch.equal(events[-1].next_states, run.states[:, -1])
    # with the default noise, a seed's row sees draw_noise of that seed
    assert torch.equal(closed_loop(KinematicPlant(scenario), policy, [3], 5).noise[0],
                       draw_noise(scenario, 3, 5))  # fmt: skip
    with pytest.raises(ValueError, match="^noise:"):
        closed_loop(KinematicPlant(scenario), policy, [0], 5, noise=noise)
    with pytest.raises(ValueError, match="^initial_states:"):
        closed_loop(KinematicPlant(scenario), policy, [0], 5, x0)
