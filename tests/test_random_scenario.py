from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from torchctrl.random_scenario import (
    MAX_BLOCKED_FRACTION,
    MAX_TURN_RATE_FACTOR,
    RandomScenarioConfig,
    random_scenario,
    run_random_scenario,
)
from torchctrl.scenario import ConfigError, Scenario, preset, scenario_digest

SEEDS = range(200)


@pytest.fixture(scope="module")
def scenarios() -> list[Scenario]:
    return [random_scenario(seed) for seed in SEEDS]


def _fine(scenario: Scenario, per_step: int = 32) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reference points [n, 2], speed [n] and turn rate [n] on a fine grid over one period."""
    ref, dt = scenario.reference, scenario.dt
    t = np.arange(scenario.period_steps * per_step) * (dt / per_step)
    (ax, ay), (fx, fy), (px, py) = ref.amplitude, ref.frequency, ref.phase
    points = np.stack([ax * np.sin(fx * t + px), ay * np.sin(fy * t + py)], axis=-1)
    vx, vy = ax * fx * np.cos(fx * t + px), ay * fy * np.cos(fy * t + py)
    accx, accy = -ax * fx**2 * np.sin(fx * t + px), -ay * fy**2 * np.sin(fy * t + py)
    speed = np.hypot(vx, vy)
    return points + np.asarray(ref.center), speed, (vx * accy - vy * accx) / speed**2


def test_same_seed_same_scenario_and_seeds_differ(scenarios: list[Scenario]) -> None:
    assert random_scenario(7) == scenarios[7]
    assert scenario_digest(random_scenario(7)) == scenario_digest(scenarios[7])
    assert len({scenario_digest(s) for s in scenarios}) == len(scenarios)
    assert len({s.reference for s in scenarios}) == len(scenarios)
    assert [s.name for s in scenarios[:3]] == ["random-0", "random-1", "random-2"]


def test_every_scenario_is_valid_and_survives_a_file(
    scenarios: list[Scenario], tmp_path: Path
) -> None:
    for scenario in scenarios:
        assert Scenario.from_dict(scenario.to_dict()) == scenario  # validated again
    for scenario in scenarios[:5]:
        path = tmp_path / f"{scenario.name}.toml"
        scenario.to_file(path)
        assert Scenario.from_file(path) == scenario


def test_base_fields_are_kept(scenarios: list[Scenario]) -> None:
    seed = preset("seed")
    for scenario in scenarios:
        kept = scenario.replace(
            name=seed.name,
            reference=seed.reference,
            obstacles=seed.obstacles,
            initial_state=seed.initial_state,
            noise_std=seed.noise_std,
        )
        assert kept == seed
    euler = random_scenario(3, base="course2025")
    assert euler.plant == "euler" and euler.replace(plant="exact") == scenarios[3]
    assert random_scenario(3, base=preset("seed")) == scenarios[3]


def test_reference_has_a_whole_period_within_the_speed_bounds(scenarios: list[Scenario]) -> None:
    for scenario in scenarios:
        ref, period, dt = scenario.reference, scenario.period_steps, scenario.dt
        assert 80 <= period <= 160
        cycles = [f * dt * period / (2 * math.pi) for f in ref.frequency]
        assert all(abs(c - round(c)) < 1e-9 and round(c) >= 1 for c in cycles)
        assert math.gcd(*(round(c) for c in cycles)) == 1  # the curve closes only at the period
        k = np.arange(period, dtype=float)
        for now, later in zip(ref.evaluate(k, dt), ref.evaluate(k + period, dt), strict=True):
            np.testing.assert_allclose(np.cos(now - later), 1.0, atol=1e-9)
        assert all(1.2 <= a <= 2.5 for a in ref.amplitude)
        _, speed, turn_rate = _fine(scenario)
        v_min, v_max = scenario.v_bounds
        assert v_min <= speed.min() and speed.max() <= v_max
        assert np.abs(turn_rate).max() <= MAX_TURN_RATE_FACTOR * scenario.w_bounds[1] * 1.01


def test_obstacle_counts(scenarios: list[Scenario]) -> None:
    counts = Counter(len(s.obstacles) for s in scenarios)
    assert set(counts) == {0, 1, 2, 3, 4} and min(counts.values()) >= 20
    for k in range(5):
        for seed in range(10):
            chosen = random_scenario(seed, obstacles=k)
            assert len(chosen.obstacles) == k and chosen.name == f"random-{seed}-k{k}"
    # the count has its own generator: asking for the drawn count changes only the name
    drawn = len(scenarios[5].obstacles)
    assert random_scenario(5, obstacles=drawn).replace(name="random-5") == scenarios[5]


def test_start_is_on_the_reference_and_clear(scenarios: list[Scenario]) -> None:
    for scenario in scenarios:
        rx, ry, alpha = scenario.reference.evaluate(0.0, scenario.dt)
        x, y, theta = scenario.initial_state
        assert (x, y) == pytest.approx((rx, ry), abs=1e-12)
        assert math.cos(theta - alpha) == pytest.approx(1.0, abs=1e-12)
        for o in scenario.obstacles:
            assert math.hypot(x - o.x, y - o.y) >= o.radius + scenario.robot_radius + 0.5
    roomy = random_scenario(11, obstacles=4, start_clearance=1.5)
    x, y, _ = roomy.initial_state
    for o in roomy.obstacles:
        assert math.hypot(x - o.x, y - o.y) >= o.radius + roomy.robot_radius + 1.5


def test_avoiding_the_obstacles_matters_and_the_path_stays_open(
    scenarios: list[Scenario],
) -> None:
    entered = 0
    for scenario in scenarios:
        table = scenario.reference_table()  # the per-step points a controller tracks
        points, _, _ = _fine(scenario)
        blocked = np.zeros(len(points), dtype=bool)
        rr = scenario.robot_radius
        for i, o in enumerate(scenario.obstacles):
            assert 0.3 <= o.radius <= 0.6
            step_dist = np.hypot(table[:, 0] - o.x, table[:, 1] - o.y)
            assert step_dist.min() < o.radius + rr + 0.5
            fine_dist = np.hypot(points[:, 0] - o.x, points[:, 1] - o.y)
            assert 0.2 - 1e-3 <= fine_dist.min() <= 0.9
            entered += fine_dist.min() < o.radius + rr
            blocked |= fine_dist < o.radius + rr
            for other in scenario.obstacles[i + 1 :]:
                gap = math.hypot(o.x - other.x, o.y - other.y)
                assert gap >= o.radius + other.radius + 2 * rr - 1e-9
        assert blocked.mean() <= MAX_BLOCKED_FRACTION + 0.01
    n_obstacles = sum(len(s.obstacles) for s in scenarios)
    assert entered >= n_obstacles / 2  # most obstacles cut into the reference itself


def test_noise_is_half_to_twice_the_base_with_components_scaled_together(
    scenarios: list[Scenario],
) -> None:
    base = np.array(preset("seed").noise_std)
    scales = []
    for scenario in scenarios:
        ratio = np.array(scenario.noise_std) / base
        np.testing.assert_allclose(ratio, ratio[0], rtol=1e-12)
        scales.append(ratio[0])
    assert 0.5 <= min(scales) and max(scales) <= 2.0
    assert min(scales) < 0.6 and max(scales) > 1.8 and np.mean(np.array(scales) > 1) > 0.3
    quiet = random_scenario(4, noise_scale=0.25)
    np.testing.assert_allclose(quiet.noise_std, 0.25 * base)
    assert quiet.name == "random-4-s0.25" and quiet.obstacles == scenarios[4].obstacles


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "seed"),
        ({"seed": 1, "obstacles": 5}, "obstacles"),
        ({"seed": 1, "obstacles": True}, "obstacles"),
        ({"seed": 1, "noise_scale": "1"}, "noise_scale"),
        ({"seed": 1, "noise_scale": -0.5}, "noise_scale"),
        ({"seed": 1, "start_clearance": float("nan")}, "start_clearance"),
    ],
)
def test_bad_arguments_name_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=rf"^{field}:"):
        random_scenario(**kwargs)
    with pytest.raises(ConfigError, match=rf"^{field}:"):
        RandomScenarioConfig(**kwargs)


def test_config_checks_the_save_path_and_base(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"^save:"):
        RandomScenarioConfig(save=tmp_path / "x.yaml")
    folder = tmp_path / "folder.toml"
    folder.mkdir()
    with pytest.raises(ConfigError, match=r"^save: .* is a directory"):
        RandomScenarioConfig(save=folder)
    with pytest.raises(ConfigError, match=r"^base:"):
        RandomScenarioConfig(base="")
    with pytest.raises(ConfigError, match=r"^preset:"):
        run_random_scenario(RandomScenarioConfig(base="nope"))


def test_run_writes_the_scenario_it_returns(tmp_path: Path) -> None:
    path = tmp_path / "out" / "r.json"
    scenario = run_random_scenario(RandomScenarioConfig(seed=9, obstacles=3, save=path))
    assert scenario == random_scenario(9, obstacles=3)
    assert Scenario.from_file(path) == scenario
    assert run_random_scenario(RandomScenarioConfig(seed=9)) == random_scenario(9)
