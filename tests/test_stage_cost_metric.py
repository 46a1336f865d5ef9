"""The mean stage cost metric and the shared timing statistics (torchctrl.metrics)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchctrl.metrics import (
    format_table,
    mean_stage_cost,
    mean_stage_cost_of,
    summarize,
    timing_stats,
)
from torchctrl.model import reference_state
from torchctrl.policies import ProportionalPolicy
from torchctrl.scenario import CostWeights, Scenario, preset
from torchctrl.sim import Rollout, simulate


def _rollout(scenario: Scenario, states: torch.Tensor, controls: torch.Tensor) -> Rollout:
    batch, steps = controls.shape[:2]
    return Rollout(
        scenario=scenario,
        seeds=tuple(range(batch)),
        states=states,
        controls=controls,
        noise=torch.zeros(batch, steps, 3, dtype=torch.float64),
        step_time_s=torch.full((steps,), 1e-3, dtype=torch.float64),
        clamped=0,
    )


def test_hand_computed_cost_on_the_reference(seed_scenario: Scenario) -> None:
    """States exactly on the reference; three known controls; one offset state.

    Seed weights Q = diag(8, 8), q = 5, R = diag(1, 1), T = 4:
    row 0: u_1 = (0.5, −1) → 1.25; x_2 shifted by (0.1, −0.2) → 8·0.05 = 0.4;
    x_3 turned by π/2 → 5·(1 − cos π/2)² = 5; the final state x_4 is not charged
    (moving it far away changes nothing). Row 1: u_0 = (1, 0) only → 1.
    """
    steps = 4
    ref = reference_state(seed_scenario, torch.arange(steps + 1))  # [5, 3]
    states = ref.expand(2, steps + 1, 3).clone()
    controls = torch.zeros(2, steps, 2, dtype=torch.float64)
    controls[0, 1] = torch.tensor([0.5, -1.0], dtype=torch.float64)
    states[0, 2, :2] += torch.tensor([0.1, -0.2], dtype=torch.float64)
    states[0, 3, 2] += math.pi / 2
    states[0, 4, :2] += 10.0
    controls[1, 0] = torch.tensor([1.0, 0.0], dtype=torch.float64)
    cost = mean_stage_cost(_rollout(seed_scenario, states, controls))
    assert cost.tolist() == pytest.approx([(1.25 + 0.4 + 5.0) / 4, 1.0 / 4], abs=1e-12)
    # heading errors are compared modulo 2π: a full turn costs nothing
    states[1, 1, 2] += 2 * math.pi
    assert float(mean_stage_cost(_rollout(seed_scenario, states, controls))[1]) == pytest.approx(
        0.25, abs=1e-12
    )


def _numpy_loop(states: np.ndarray, controls: np.ndarray, scenario: Scenario) -> np.ndarray:
    """The same quantity written out step by step, independently of torchctrl.model."""
    (qx, qy), q, (rv, rw) = scenario.cost.Q, scenario.cost.q, scenario.cost.R
    table = scenario.reference_table()
    out = np.zeros(states.shape[0])
    for b in range(states.shape[0]):
        total = 0.0
        for k in range(controls.shape[1]):
            rx, ry, alpha = table[k % scenario.period_steps]
            x, y, th = states[b, k]
            v, w = controls[b, k]
            heading = 1.0 - math.cos(th - alpha)
            total += qx * (x - rx) ** 2 + qy * (y - ry) ** 2 + q * heading**2
            total += rv * v**2 + rw * w**2
        out[b] = total / controls.shape[1]
    return out


@pytest.mark.parametrize("name", ["seed", "course2025"])
def test_matches_a_per_step_numpy_loop(name: str) -> None:
    """A real closed loop (proportional policy, 3 seeds, 150 steps: past one period)."""
    scenario = preset(name).replace(cost=CostWeights((3.0, 7.0), 2.5, (0.4, 1.5)))
    rollout = simulate(scenario, ProportionalPolicy(scenario), [0, 1, 2], steps=150)
    expected = _numpy_loop(rollout.states.numpy(), rollout.controls.numpy(), scenario)
    got = mean_stage_cost(rollout).numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-12)
    assert got.min() > 0


def test_summarize_record_and_table(seed_scenario: Scenario) -> None:
    rollout = simulate(seed_scenario, ProportionalPolicy(seed_scenario), [3, 4], steps=30)
    rec = summarize(rollout, "p")
    per_seed = mean_stage_cost(rollout)
    msc = rec["mean_stage_cost"]
    assert set(rec["course"]["err_trans"]) <= set(msc)
    assert msc["per_seed"] == pytest.approx(per_seed.tolist())
    assert msc["mean"] == pytest.approx(float(per_seed.mean()))
    assert msc["std"] == pytest.approx(float(per_seed.std()))
    table = format_table([rec])
    assert "stage cost" in table
    assert f"{msc['mean']:.3f}" in table.splitlines()[2]


def test_shape_errors(seed_scenario: Scenario) -> None:
    states = torch.zeros(2, 5, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match="controls"):
        mean_stage_cost_of(states, torch.zeros(2, 5, 2), seed_scenario)
    with pytest.raises(ValueError, match="states"):
        mean_stage_cost_of(states[:, :1], torch.zeros(2, 0, 2), seed_scenario)


def test_timing_stats() -> None:
    seconds = np.arange(1, 101) * 1e-3  # 1 … 100 ms
    out = timing_stats(seconds, 1e3)
    assert out == pytest.approx({"median": 50.5, "p95": 95.05, "max": 100.0, "n": 100})
    assert timing_stats([2.0], 1.0) == {"median": 2.0, "p95": 2.0, "max": 2.0, "n": 1}
    with pytest.raises(ValueError, match="seconds"):
        timing_stats([], 1.0)
