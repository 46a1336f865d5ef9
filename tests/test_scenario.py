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


# ----------------------------------------------------------------- refused scenarios


def test_start_inside_a_keep_out_disc_is_refused() -> None:
    seed = preset("seed")
    # (1.3, 0) to (1.3, 0.75): 0.75 m < 0.5 + 0.3, inside the keep-out disc, outside the obstacle
    with pytest.raises(ConfigError, match=r"^initial_state: .*obstacle 0.*keep-out"):
        seed.replace(obstacles=(Obstacle(1.3, 0.75, 0.5),))
    with pytest.raises(ConfigError, match=r"^initial_state: .*obstacle 1 "):
        seed.replace(initial_state=(1.0, 1.6, 0.0))
    # exactly on the keep-out circle is a touch, not a collision (distance < sum collides)
    seed.replace(obstacles=(Obstacle(1.3, 0.75, 0.45),))
    # a larger robot pushes the keep-out disc over the start
    with pytest.raises(ConfigError, match=r"^initial_state:"):
        seed.replace(obstacles=(Obstacle(1.3, 1.0, 0.5),), robot_radius=0.6)


def test_start_inside_a_keep_out_disc_is_refused_from_a_file(tmp_path: Path) -> None:
    path = tmp_path / "blocked.toml"
    path.write_text('base = "seed"\n\n[[obstacles]]\nx = 1.5\ny = 0.2\nradius = 0.4\n')
    with pytest.raises(ConfigError, match=r"^initial_state: .*\(in scenario file .*blocked.toml\)"):
        load_scenario(path)


@pytest.mark.parametrize("text", ["", "\n  \n", "# only a comment\n"])
def test_empty_toml_file_is_refused(tmp_path: Path, text: str) -> None:
    path = tmp_path / "empty.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=r"^scenario file: .*empty.toml is empty"):
        Scenario.from_file(path)
    with pytest.raises(ConfigError, match="empty.toml is empty"):
        load_scenario(str(path))


@pytest.mark.parametrize("text", ["", "{}", " {\n} "])
def test_empty_json_file_is_refused(tmp_path: Path, text: str) -> None:
    path = tmp_path / "empty.json"
    path.write_text(text)
    with pytest.raises(ConfigError, match=r"^scenario file: .*empty.json is empty"):
        load_scenario(path)


@pytest.mark.parametrize(
    ("toml", "field"),
    [
        ('dt = "0.5"', "dt"),
        ("dt = true", "dt"),
        ("initial_state = 1.3", "initial_state"),
        ('initial_state = [1.3, "0", 1.57]', "initial_state"),
        ("initial_state = [1.3, 0.0]", "initial_state"),
        ("initial_state = [[1.3], [0.0], [1.57]]", "initial_state"),
        ('noise_std = ["0.04", 0.04, 0.004]', "noise_std"),
        ("noise_std = [0.04, true, 0.004]", "noise_std"),
        ('noise_std = "0.04"', "noise_std"),
        ("v_bounds = 1.0", "v_bounds"),
        ('w_bounds = [-1, "1"]', "w_bounds"),
        ('episode_steps = "240"', "episode_steps"),
        ("episode_steps = 240.0", "episode_steps"),
        ("episode_steps = true", "episode_steps"),
        ('robot_radius = "0.3"', "robot_radius"),
        ("robot_radius = false", "robot_radius"),
        ("name = 5", "name"),
        ('plant = ["exact"]', "plant"),
        ("base = 1", "base"),
        ('base = ["seed"]', "base"),
        ('obstacles = "none"', "obstacles"),
        ("obstacles = 3", "obstacles"),
        ("obstacles = [1.0, 2.0, 0.5]", "obstacles"),
        ('[[obstacles]]\nx = "1.0"\ny = 0.0\nradius = 0.5', "obstacles.x"),
        ("[[obstacles]]\nx = 3.0\ny = 0.0\nradius = true", "obstacles.radius"),
        ("[[obstacles]]\nx = 3.0\ny = 0.0", "obstacles: missing key"),
        ("[[obstacles]]\nx = 3.0\ny = 0.0\nradius = 0.5\nr = 1.0", "obstacles: unknown key"),
        ('reference = "lissajous"', "reference"),
        ("[reference]\nkind = 3", "reference.kind"),
        ('[reference]\namplitude = ["2", 2.0]', "reference.amplitude"),
        ("[reference]\nphase = 1.0", "reference.phase"),
        ('[reference]\nperiod_steps = "100"', "reference.period_steps"),
        ("[reference]\nperiod = 100", "reference: unknown key"),
        ('cost = "default"', "cost"),
        ('[cost]\nq = "5"', "cost.q"),
        ("[cost]\nq = true", "cost.q"),
        ("[cost]\nQ = [8.0, true]", "cost.Q"),
        ('[cost]\nR = "1"', "cost.R"),
        ("nosie_std = [0.0, 0.0, 0.0]", r"scenario: unknown key\(s\) \['nosie_std'\]"),
    ],
)
def test_wrong_types_in_a_file_name_the_field_and_the_file(
    tmp_path: Path, toml: str, field: str
) -> None:
    """Each wrong type is one ConfigError naming the field (never a TypeError from float())."""
    path = tmp_path / "typo.toml"
    body = toml if toml.startswith("base") else f'base = "seed"\n{toml}\n'
    path.write_text(body)
    with pytest.raises(ConfigError, match=rf"^{field}.*\(in scenario file .*typo.toml\)$") as info:
        load_scenario(path)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ('{"base": "seed", "dt": "0.5"}', "dt"),
        ('{"base": "seed", "initial_state": 1.3}', "initial_state"),
        ('{"base": "seed", "obstacles": [{"x": 0, "y": 3, "radius": "big"}]}', "obstacles.radius"),
        ('{"base": "seed", "noise_std": [0.04, 0.04, null]}', "noise_std"),
        ('{"base": "seed", "dt": NaN}', "dt"),
        ('{"base": "seed", "reference": {"kind": ["lissajous"]}}', "reference.kind"),
    ],
)
def test_wrong_types_in_a_json_file_name_the_field_and_the_file(
    tmp_path: Path, text: str, field: str
) -> None:
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(ConfigError, match=rf"^{field}.*\(in scenario file .*bad.json\)$"):
        load_scenario(path)


@pytest.mark.parametrize("text", ["[1]", '["base", "seed"]', '"seed"'])
def test_a_json_file_that_is_not_an_object_is_refused(tmp_path: Path, text: str) -> None:
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(ConfigError, match=r"^scenario file: .*bad.json must hold a table/object"):
        load_scenario(path)


def test_malformed_or_missing_files_name_the_file(tmp_path: Path) -> None:
    broken = tmp_path / "broken.toml"
    broken.write_text("dt = \n")
    with pytest.raises(ConfigError, match=r"^scenario file: .*broken.toml is not valid toml"):
        load_scenario(broken)
    binary = tmp_path / "binary.json"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ConfigError, match=r"^scenario file: .*binary.json cannot be read as UTF-8"):
        load_scenario(binary)
    with pytest.raises(ConfigError, match=r"^scenario file: .*nowhere.toml does not exist"):
        load_scenario(tmp_path / "nowhere.toml")
    folder = tmp_path / "folder.json"
    folder.mkdir()
    with pytest.raises(ConfigError, match=r"^scenario file: .*folder.json .*not a file"):
        load_scenario(folder)


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"dt": "0.5"}, "dt"),
        ({"dt": True}, "dt"),
        ({"initial_state": 1.3}, "initial_state"),
        ({"noise_std": "abc"}, "noise_std"),
        ({"robot_radius": None}, "robot_radius"),
        ({"obstacles": 5}, "obstacles"),
        ({"obstacles": ((1.0, 2.0, 0.5),)}, "obstacles"),
        ({"cost": {"q": 5.0}}, "cost"),
        ({"reference": {"kind": "lissajous"}}, "reference"),
    ],
)
def test_wrong_types_in_python_name_the_field(changes: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=rf"^{field}:"):
        preset("seed").replace(**changes)


def test_wrong_types_in_the_parts_name_the_field() -> None:
    with pytest.raises(ConfigError, match=r"^obstacles.y:"):
        Obstacle(0.0, "1", 0.5)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"^cost.q:"):
        CostWeights(q=None)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"^reference.frequency:"):
        LissajousReference(frequency=0.1)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"^reference.kind:"):
        LissajousReference(kind="spiral")  # type: ignore[arg-type]


def test_numpy_values_are_accepted_and_stored_as_floats() -> None:
    scenario = preset("seed").replace(
        initial_state=np.array([1.3, 0.0, math.pi / 2]),
        dt=np.float64(0.5),
        obstacles=(Obstacle(np.float32(-2.0), -2, 0.5),),
    )
    assert scenario.initial_state == pytest.approx((1.3, 0.0, math.pi / 2))
    assert type(scenario.dt) is float and type(scenario.obstacles[0].x) is float
    json.dumps(scenario.to_dict())  # plain floats, serialisable


# ----------------------------------------------------------------- obstacles with a base


def test_file_obstacles_replace_the_base_list(tmp_path: Path) -> None:
    seed = preset("seed")
    one = tmp_path / "one.toml"
    one.write_text('base = "seed"\n\n[[obstacles]]\nx = 0.0\ny = -1.0\nradius = 0.4\n')
    assert Scenario.from_file(one).obstacles == (Obstacle(0.0, -1.0, 0.4),)
    kept = tmp_path / "kept.toml"
    kept.write_text(
        'base = "seed"\n'
        + "".join(
            f"\n[[obstacles]]\nx = {o.x}\ny = {o.y}\nradius = {o.radius}\n"
            for o in (*seed.obstacles, Obstacle(0.0, -1.0, 0.4))
        )
    )
    assert Scenario.from_file(kept).obstacles == (*seed.obstacles, Obstacle(0.0, -1.0, 0.4))
    none = tmp_path / "none.toml"
    none.write_text('base = "seed"\nobstacles = []\n')
    assert Scenario.from_file(none).obstacles == ()
    assert Scenario.from_file(none).replace(obstacles=seed.obstacles) == seed


# ----------------------------------------------------------------- digest


def test_scenario_digest_is_canonical_and_sensitive() -> None:
    from torchctrl.scenario import scenario_digest

    seed = preset("seed")
    digest = scenario_digest(seed)
    assert len(digest) == 64 and int(digest, 16) >= 0
    assert scenario_digest(Scenario.from_dict(json.loads(seed.to_json()))) == digest
    # key order in the source does not matter: the digest sorts keys
    reordered = dict(reversed(list(seed.to_dict().items())))
    assert scenario_digest(Scenario.from_dict(reordered)) == digest
    changed = {
        scenario_digest(seed.replace(noise_std=(0.04, 0.04, 0.0041))),
        scenario_digest(seed.replace(name="other")),
        scenario_digest(seed.replace(obstacles=seed.obstacles[:1])),
        scenario_digest(preset("course2025").replace(name="seed")),
    }
    assert digest not in changed and len(changed) == 4
