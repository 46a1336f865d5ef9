from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from torchctrl.scenario import (
    PRESETS,
    ConfigError,
    CostWeights,
    LissajousReference,
    Obstacle,
    Scenario,
    load_scenario,
    preset,
)


def test_presets_match_problem_md() -> None:
    seed = preset("seed")
    assert seed.dt == 0.5 and seed.episode_steps == 240
    assert seed.initial_state == pytest.approx((1.3, 0.0, math.pi / 2))
    assert seed.v_bounds == (0.1, 1.0) and seed.w_bounds == (-1.0, 1.0)
    assert seed.noise_std == (0.04, 0.04, 0.004)
    assert seed.plant == "exact" and seed.robot_radius == 0.3
    assert seed.cost == CostWeights((8.0, 8.0), 5.0, (1.0, 1.0))
    assert seed.obstacle_array().tolist() == [[-2, -2, 0.5], [1, 2, 0.5]]
    assert seed.period_steps == 100
    course = preset("course2025")
    assert course.plant == "euler"
    assert course.replace(name="seed", plant="exact") == seed


def test_unknown_preset_names_known_ones() -> None:
    with pytest.raises(ConfigError, match=r"preset: unknown scenario preset 'nope'.*course2025"):
        preset("nope")
    with pytest.raises(ConfigError, match="preset"):
        load_scenario("nope")


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"noise_std": (-0.01, 0.04, 0.004)}, "noise_std"),
        ({"noise_std": (0.04, 0.04)}, "noise_std"),
        ({"robot_radius": -0.3}, "robot_radius"),
        ({"v_bounds": (1.0, 0.1)}, "v_bounds"),
        ({"v_bounds": (0.5, 0.5)}, "v_bounds"),
        ({"w_bounds": (1.0, -1.0)}, "w_bounds"),
        ({"w_bounds": (float("nan"), 1.0)}, "w_bounds"),
        ({"dt": 0.0}, "dt"),
        ({"dt": 0.3}, "reference.period_steps"),  # 100 steps of 0.3 s: not whole cycles
        ({"reference": LissajousReference(period_steps=99)}, "reference.period_steps"),
        ({"episode_steps": 0}, "episode_steps"),
        ({"initial_state": (0.0, 0.0)}, "initial_state"),
        ({"plant": "rk4"}, "plant"),
        ({"name": ""}, "name"),
    ],
)
def test_invalid_values_name_the_field(changes: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=rf"^{field}:"):
        preset("seed").replace(**changes)


def test_invalid_parts_name_the_field() -> None:
    with pytest.raises(ConfigError, match=r"^obstacles.radius:"):
        Obstacle(0.0, 0.0, 0.0)
    with pytest.raises(ConfigError, match=r"^cost.Q:"):
        CostWeights(Q=(-1.0, 8.0))
    with pytest.raises(ConfigError, match=r"^reference.amplitude:"):
        LissajousReference(amplitude=(1.0,))


def test_dict_round_trip_and_unknown_keys() -> None:
    for scenario in PRESETS.values():
        assert Scenario.from_dict(json.loads(scenario.to_json())) == scenario
    with pytest.raises(ConfigError, match=r"^scenario: unknown key\(s\) \['nosie_std'\]"):
        Scenario.from_dict({"base": "seed", "nosie_std": [0, 0, 0]})
    with pytest.raises(ConfigError, match=r"^reference.kind:"):
        Scenario.from_dict({"base": "seed", "reference": {"kind": "spiral"}})
    with pytest.raises(ConfigError, match=r"^obstacles:.*unknown key"):
        Scenario.from_dict({"base": "seed", "obstacles": [{"x": 0, "y": 0, "r": 1}]})


@pytest.mark.parametrize("suffix", [".toml", ".json"])
def test_file_round_trip(tmp_path: Path, suffix: str) -> None:
    scenario = preset("course2025").replace(obstacles=(Obstacle(0.5, -1.0, 0.25),))
    path = tmp_path / f"mine{suffix}"
    scenario.to_file(path)
    assert Scenario.from_file(path) == scenario
    assert load_scenario(path) == scenario


def test_file_with_base_overrides_only_what_differs(tmp_path: Path) -> None:
    path = tmp_path / "windy.toml"
    path.write_text(
        'base = "seed"\nname = "windy"\nnoise_std = [0.1, 0.1, 0.01]\n\n[cost]\nq = 7.5\n'
    )
    scenario = Scenario.from_file(path)
    assert scenario.noise_std == (0.1, 0.1, 0.01) and scenario.name == "windy"
    assert scenario.cost == CostWeights((8.0, 8.0), 7.5, (1.0, 1.0))
    assert scenario.reference == preset("seed").reference
    bad = tmp_path / "bad.toml"
    bad.write_text('base = "seed"\nrobot_radius = -1.0\n')
    with pytest.raises(ConfigError, match=r"^robot_radius:"):
        Scenario.from_file(bad)
    with pytest.raises(ConfigError, match="scenario file"):
        Scenario.from_file(tmp_path / "x.yaml")


def test_reference_is_periodic_and_heading_follows_velocity(seed_scenario: Scenario) -> None:
    ref = seed_scenario.reference
    k = np.arange(0, 300, dtype=float)
    rx, ry, alpha = ref.evaluate(k, seed_scenario.dt)
    np.testing.assert_allclose(rx[:100], rx[100:200], atol=1e-12)
    np.testing.assert_allclose(ry[:100], ry[200:300], atol=1e-12)
    np.testing.assert_allclose(np.cos(alpha[:100] - alpha[100:200]), 1.0, atol=1e-12)
    # heading = direction of the analytic velocity: compare with a central difference
    eps = 1e-6
    xp, yp, _ = ref.evaluate(k + eps, seed_scenario.dt)
    xm, ym, _ = ref.evaluate(k - eps, seed_scenario.dt)
    fd = np.arctan2(yp - ym, xp - xm)
    np.testing.assert_allclose(np.cos(fd - alpha), 1.0, atol=1e-8)
    # the default starts at (2, 0) heading +y, as in the course
    np.testing.assert_allclose([rx[0], ry[0], alpha[0]], [2.0, 0.0, math.pi / 2], atol=1e-12)
    # 50 steps would not close the y sinusoid: a shorter period is refused
    with pytest.raises(ConfigError, match="reference.period_steps"):
        ref.__class__(period_steps=50).check_period(seed_scenario.dt)


def test_require_int_names_the_field_and_rejects_bools_and_small_values() -> None:
    from torchctrl.scenario import ConfigError, require_int

    require_int(3, "grid.x_points", 3)
    for bad in (2, 3.0, True, "4"):
        with pytest.raises(ConfigError, match=r"^grid\.x_points: must be an integer ≥ 3, got "):
            require_int(bad, "grid.x_points", 3)
