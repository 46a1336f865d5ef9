"""Tests of the predictive safety shield: identity without obstacles, the selection rule against
a brute-force search on the model written once, and a blind policy kept clear in closed loop."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from torchctrl.cec.config import CECConfig
from torchctrl.model import dynamics, error_state, obstacle_clearance, reference_state, stage_cost
from torchctrl.policies import ProportionalPolicy
from torchctrl.policies.shield import ShieldConfig, ShieldedPolicy
from torchctrl.scenario import ConfigError, preset
from torchctrl.sim import simulate


def test_without_obstacles_the_shield_is_the_identity() -> None:
    scenario = preset("seed").replace(obstacles=[])
    base = ProportionalPolicy(scenario)
    shielded = torch.jit.script(ShieldedPolicy(base, scenario))
    states = torch.tensor(scenario.initial_state).repeat(6, 1) + 0.3 * torch.randn(6, 3)
    k = torch.arange(6)
    with torch.no_grad():
        torch.testing.assert_close(shielded(states.float(), k), base(states.float(), k))


def _brute_force(scenario, base, config, state, k):
    """Every sequence of the module docstring rolled out with torchctrl.model in float64:
    [(first control, cost J, worst slack)], sequence 0 first."""
    margins = config.margins(scenario)
    low, high = np.array(scenario.control_low), np.array(scenario.control_high)
    proposal = np.clip(base.act(torch.tensor([state], dtype=torch.float32), torch.tensor([k]))
                       .double().numpy()[0], low, high)  # fmt: skip
    sequences = [(proposal, 1)]
    sequences += [(a, n) for n in config.hold_steps for a in config.primitives(scenario)]
    out = []
    for first, hold in sequences:
        x, cost, worst = np.array(state, dtype=float), 0.0, np.inf
        for h in range(config.horizon):
            if h < hold:
                u = first
            else:
                xt = torch.tensor(x[None], dtype=torch.float32)
                u = base.act(xt, torch.tensor([k + h])).double().numpy()[0]
            u = np.clip(u, low, high)
            x = dynamics(x, u, scenario.dt, scenario.plant)
            e = error_state(x, reference_state(scenario, k + h + 1))
            cost += float(stage_cost(e, u, scenario.cost))
            clearance = float(min(obstacle_clearance(x[0], x[1], scenario)))
            worst = min(worst, clearance - margins[h])
        out.append([np.asarray(first, dtype=float), cost, worst, x])
    if config.terminal_set:  # room to circle at (v_min, ±ω_max) for ever from the last state
        circling = _circling_clearance(scenario, np.stack([row[3] for row in out]))
        for row, room in zip(out, circling, strict=True):
            row[2] = min(row[2], room - margins[-1])
    return [tuple(row[:3]) for row in out]


def _circling_clearance(scenario, states, points=720):
    """[S]: for each state, the better of circling at (v_min, +ω_max) or (v_min, −ω_max): the
    least clearance over one whole circle, traced by ``points`` small steps of the exact plant."""
    turn = max(abs(scenario.control_low[1]), scenario.control_high[1])
    step = 2 * np.pi / turn / points
    best = np.full(len(states), -np.inf)
    for w in (turn, -turn):
        x, least = states.copy(), np.full(len(states), np.inf)
        u = np.tile([scenario.control_low[0], w], (len(states), 1))
        for _ in range(points):
            x = dynamics(x, u, step, "exact")
            least = np.minimum(least, np.min(obstacle_clearance(x[:, 0], x[:, 1], scenario), 0))
        best = np.maximum(best, least)
    return best


@pytest.mark.parametrize(("keep", "terminal"), [(False, True), (True, True), (False, False)])
def test_the_choice_is_the_brute_force_rule(keep: bool, terminal: bool) -> None:
    scenario = preset("seed")
    base = ProportionalPolicy(scenario)
    config = ShieldConfig(
        horizon=4,
        speeds=2,
        turn_rates=3,
        hold_steps=(1, 4),
        keep_safe_proposal=keep,
        terminal_set=terminal,
    )
    shielded = ShieldedPolicy(base, scenario, config)
    gen = np.random.default_rng(0)
    centre = np.array([1.0, 2.0])  # the obstacle at (1, 2), keep-out radius 0.8
    cases = {"rule 1 or 2": 0, "rule 3": 0}
    for _ in range(40):
        angle, reach = gen.uniform(0, 2 * np.pi), gen.uniform(0.85, 1.6)
        state = [*(centre + reach * np.array([np.cos(angle), np.sin(angle)])), gen.uniform(-4, 4)]
        k = int(gen.integers(0, 100))
        table = _brute_force(scenario, base, config, state, k)
        with torch.no_grad():
            chosen = shielded(torch.tensor([state], dtype=torch.float32), torch.tensor([k]))[0]
        chosen = chosen.double().numpy()
        safe = [row for row in table if row[2] >= 0]
        if keep and table[0][2] >= 0:
            expected = [table[0]]
        elif safe:
            best = min(row[1] for row in safe)
            expected = [row for row in safe if row[1] <= best * (1 + 1e-4) + 1e-6]
        else:
            top = max(row[2] for row in table)
            expected = [row for row in table if row[2] >= top - 1e-5]
        cases["rule 1 or 2" if safe else "rule 3"] += 1
        assert any(np.allclose(chosen, row[0], atol=1e-5) for row in expected), (state, k)
    assert cases["rule 1 or 2"] >= 5 and cases["rule 3"] >= 1, cases  # both branches were hit


def test_margins_are_the_cec_back_off_and_grow_with_the_noise() -> None:
    scenario = preset("seed")
    config = ShieldConfig(horizon=5, collision_risk=1e-4, risk_horizon=2)
    cec = CECConfig(horizon=5, collision_risk=1e-4, risk_horizon=2)
    assert config.margins(scenario) == cec.margins(scenario)
    louder = scenario.replace(noise_std=tuple(2 * s for s in scenario.noise_std))
    assert all(b > a for a, b in zip(config.margins(scenario), config.margins(louder), strict=True))
    grid = config.primitives(scenario)
    assert grid.shape == (config.speeds * config.turn_rates, 2)
    assert set(itertools.chain(grid[:, 0].round(9))) >= {0.1, 1.0}


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("horizon", 0),
        ("collision_risk", 0.7),
        ("hold_steps", ()),
        ("hold_steps", (0,)),
        ("speeds", 0),
    ],
)
def test_bad_fields_are_refused_by_name(field: str, value) -> None:
    with pytest.raises(ConfigError, match=f"^{field}"):
        ShieldConfig(**{field: value})


def test_the_shield_keeps_a_blind_policy_clear_of_the_obstacles() -> None:
    """The course's proportional controller drives through both obstacles of ``seed``; behind the
    shield, 8 noise seeds of the whole episode keep the robot disc clear."""
    scenario = preset("seed")
    base = ProportionalPolicy(scenario)
    seeds = list(range(8))
    with torch.no_grad():
        bare = simulate(scenario, base, seeds)
        shielded = simulate(scenario, torch.jit.script(ShieldedPolicy(base, scenario)), seeds)
    assert bool((bare.clearance < 0).any(dim=1).all())
    assert float(shielded.clearance.min()) > 0.0
