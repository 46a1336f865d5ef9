"""The batched simulator, common random numbers, and the metrics."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tests.conftest import run_python
from torchctrl.metrics import format_table, summarize, tracking_errors
from torchctrl.model import reference_state
from torchctrl.policies import ProportionalPolicy
from torchctrl.scenario import Scenario
from torchctrl.sim import SimulationError, draw_noise, simulate


def _reference_states(scenario: Scenario) -> torch.Tensor:
    k = torch.arange(scenario.episode_steps + 1)
    return reference_state(scenario, k)[None]  # [1, T+1, 3]


def test_metrics_on_the_exact_reference(seed_scenario: Scenario) -> None:
    """A robot exactly on the reference: course metric ≈ 63.0 / 39.0, aligned ≈ 0."""
    states = _reference_states(seed_scenario)
    trans, rot = tracking_errors(states, seed_scenario, "course")
    assert float(trans) == pytest.approx(63.0, abs=0.1)
    assert float(rot) == pytest.approx(39.0, abs=0.1)
    trans, rot = tracking_errors(states, seed_scenario, "aligned")
    assert float(trans) < 1e-9 and float(rot) < 1e-9
    with pytest.raises(ValueError, match="metric"):
        tracking_errors(states, seed_scenario, "nope")  # type: ignore[arg-type]


def test_closed_loop_position_replay_scores_63_and_0(seed_scenario: Scenario) -> None:
    """Zero noise, wide bounds, and a policy that puts the robot on r_{k+1} at every step.

    The exact plant reaches any point in one step (chord direction θ + ωΔ/2, chord length
    Δ·v·sinc(ωΔ/2)), so positions follow the reference exactly; the sim's and the metric's
    step indexing must line up for course err_trans = 63.0 and aligned err_trans = 0.
    """
    start = reference_state(seed_scenario, 0)
    scenario = seed_scenario.replace(
        noise_std=(0.0, 0.0, 0.0),
        v_bounds=(0.0, 100.0),
        w_bounds=(-100.0, 100.0),
        initial_state=tuple(float(v) for v in start),
    )
    dt = scenario.dt

    def replay(state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        target = reference_state(scenario, k + 1)[:, :2]
        s = state.double()
        chord = target - s[:, :2]
        direction = torch.atan2(chord[:, 1], chord[:, 0])
        half = torch.remainder(direction - s[:, 2] + torch.pi, 2 * torch.pi) - torch.pi
        w = 2 * half / dt
        v = torch.linalg.vector_norm(chord, dim=1) / (dt * torch.sinc(half / torch.pi))
        return torch.stack([v, w], dim=1)

    rollout = simulate(scenario, replay, seeds=[0])
    assert rollout.clamped == 0
    trans, _ = tracking_errors(rollout.states, scenario, "course")
    assert float(trans) == pytest.approx(63.0, abs=0.1)
    trans, _ = tracking_errors(rollout.states, scenario, "aligned")
    assert float(trans) < 1e-4


def test_batched_equals_per_seed_loop(course_scenario: Scenario) -> None:
    policy = ProportionalPolicy(course_scenario)
    seeds = [3, 1, 4, 15, 92]
    batched = simulate(course_scenario, policy, seeds, steps=60)
    for row, seed in enumerate(seeds):
        single = simulate(course_scenario, policy, [seed], steps=60)
        torch.testing.assert_close(batched.states[row], single.states[0], rtol=0, atol=1e-12)
        torch.testing.assert_close(batched.controls[row], single.controls[0], rtol=0, atol=1e-12)


def test_common_random_numbers_and_noise_statistics(seed_scenario: Scenario) -> None:
    a = draw_noise(seed_scenario, 7, 240)
    assert torch.equal(a, draw_noise(seed_scenario, 7, 240))
    assert not torch.equal(a, draw_noise(seed_scenario, 8, 240))
    big = torch.cat([draw_noise(seed_scenario, s, 240) for s in range(50)])
    np.testing.assert_allclose(big.std(dim=0).numpy(), seed_scenario.noise_std, rtol=0.05)
    # two different controllers on the same seeds see the same disturbances
    r1 = simulate(seed_scenario, ProportionalPolicy(seed_scenario), [5, 6], steps=20)
    r2 = simulate(
        seed_scenario, ProportionalPolicy(seed_scenario, k_v=1.0, k_w=0.3), [5, 6], steps=20
    )
    assert torch.equal(r1.noise, r2.noise) and not torch.equal(r1.states, r2.states)


def test_same_seed_same_result_in_a_new_process(seed_scenario: Scenario) -> None:
    code = (
        "import json\n"
        "from torchctrl.scenario import preset\n"
        "from torchctrl.policies import ProportionalPolicy\n"
        "from torchctrl.sim import simulate\n"
        "s = preset('seed')\n"
        "r = simulate(s, ProportionalPolicy(s), [11, 12], steps=50)\n"
        "print(json.dumps(r.states.tolist()))\n"
    )
    other = torch.tensor(json.loads(run_python(code)), dtype=torch.float64)
    here = simulate(seed_scenario, ProportionalPolicy(seed_scenario), [11, 12], steps=50)
    torch.testing.assert_close(other, here.states, rtol=0, atol=0)


def test_bad_controller_output_is_an_error(seed_scenario: Scenario) -> None:
    def nan_policy(state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        u = torch.full((state.shape[0], 2), 0.5)
        if int(k[0]) == 3:
            u[1, 0] = float("nan")
        return u

    with pytest.raises(SimulationError, match=r"non-finite control at step 3 for seeds \[21\]"):
        simulate(seed_scenario, nan_policy, [20, 21], steps=10)
    with pytest.raises(SimulationError, match=r"shape \(2,\)"):
        simulate(seed_scenario, lambda s, k: torch.zeros(2), [0, 1], steps=3)
    with pytest.raises(ValueError, match="seeds"):
        simulate(seed_scenario, nan_policy, [], steps=3)


def test_out_of_bound_controls_are_clamped_and_counted(seed_scenario: Scenario) -> None:
    rollout = simulate(seed_scenario, lambda s, k: torch.tensor([[5.0, -3.0]]), [0], steps=4)
    assert rollout.clamped == 8
    assert torch.all(rollout.controls[0] == torch.tensor([1.0, -1.0], dtype=torch.float64))


def test_collisions_and_clearance(seed_scenario: Scenario) -> None:
    """Drive straight from (−3.5, −2) heading +x at 1 m/s: through the obstacle at (−2, −2)."""
    scenario = seed_scenario.replace(noise_std=(0.0, 0.0, 0.0), initial_state=(-3.5, -2.0, 0.0))
    rollout = simulate(scenario, lambda s, k: torch.tensor([[1.0, 0.0]]), [0], steps=8)
    x = rollout.states[0, :, 0]
    expected_hit = (x - -2.0).abs() < 0.8
    assert torch.equal(rollout.collisions[0], expected_hit)
    assert float(rollout.clearance[0, 3]) == pytest.approx(abs(-2.0 - -2.0) - 0.8)  # x = −2
    record = summarize(rollout, "straight")
    assert record["collisions"]["steps"] == int(expected_hit[1:].sum()) > 0
    assert record["collisions"]["seeds"] == 1 and record["min_clearance_m"]["min"] == pytest.approx(
        -0.8
    )


def test_baseline_on_course2025_matches_the_course(course_scenario: Scenario) -> None:
    """The course's baseline scores err_trans in the hundreds and err_rot ≈ 45."""
    rollout = simulate(course_scenario, ProportionalPolicy(course_scenario), range(100))
    record = summarize(rollout, "baseline")
    trans, rot = record["course"]["err_trans"], record["course"]["err_rot"]
    assert 140 <= trans["mean"] <= 700, trans
    assert rot["mean"] == pytest.approx(45.0, abs=2.0), rot
    assert len(record["course"]["per_seed"]["err_trans"]) == 100
    table = format_table([record])
    assert "baseline" in table and "course2025" in table
    json.dumps(record)  # JSON-ready


def test_first_rows_is_the_run_of_the_first_seeds() -> None:
    from torchctrl.scenario import preset
    from torchctrl.sim import first_rows

    scenario = preset("seed")
    policy = ProportionalPolicy(scenario)
    whole, part = (
        simulate(scenario, policy, [4, 5, 6], steps=30),
        simulate(scenario, policy, [4, 5], steps=30),
    )
    rows = first_rows(whole, 2)
    assert rows.seeds == (4, 5) and rows.batch_size == 2
    for name in ("states", "controls", "noise", "clearance"):
        assert torch.equal(getattr(rows, name), getattr(part, name)), name
    assert summarize(rows, "p")["course"] == summarize(part, "p")["course"]
    torch.testing.assert_close(rows.step_time_s, whole.step_time_s * 2 / 3)
    with pytest.raises(ValueError, match="n: must be in 1 … 3"):
        first_rows(whole, 4)
