"""The MuJoCo robot: model from the scenario, unicycle kinematics, contacts, disturbances."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import torch

from torchctrl.model import dynamics, obstacle_clearance, wrap_angle
from torchctrl.mujoco_sim import MujocoRobot, RobotConfig, build_mjcf, wheel_speeds
from torchctrl.scenario import ConfigError, Obstacle, Scenario, preset


@pytest.fixture(scope="module")
def open_floor() -> Scenario:
    """The seed scenario without obstacles (so that free driving meets nothing)."""
    return preset("seed").replace(obstacles=())


@pytest.fixture(scope="module")
def free_robot(open_floor: Scenario) -> MujocoRobot:
    return MujocoRobot(open_floor)


def test_model_is_generated_from_the_scenario() -> None:
    scenario = preset("seed").replace(
        robot_radius=0.35, obstacles=(Obstacle(3.0, -1.0, 0.7), Obstacle(-1.0, 2.5, 0.25))
    )
    model = mujoco.MjModel.from_xml_string(build_mjcf(scenario))
    chassis = model.geom("chassis")
    assert chassis.type[0] == mujoco.mjtGeom.mjGEOM_CYLINDER
    assert chassis.size[0] == pytest.approx(0.35)
    for i, obs in enumerate(scenario.obstacles):
        geom = model.geom(f"obstacle_{i}")
        assert geom.type[0] == mujoco.mjtGeom.mjGEOM_CYLINDER
        assert geom.size[0] == pytest.approx(obs.radius)
        assert tuple(geom.pos[:2]) == pytest.approx((obs.x, obs.y))
    assert model.nu == 2 and model.actuator("wheel_left").id != model.actuator("wheel_right").id

    # The chassis collides with obstacles (and the floor, if it pitches); the wheels and the
    # caster with the floor only.
    def collides(a: str, b: str) -> bool:
        ga, gb = model.geom(a), model.geom(b)
        return bool((ga.contype[0] & gb.conaffinity[0]) or (gb.contype[0] & ga.conaffinity[0]))

    assert collides("chassis", "obstacle_0") and collides("chassis", "floor")
    assert collides("wheel_left", "floor") and collides("caster", "floor")
    assert not collides("wheel_left", "obstacle_1")


def test_robot_starts_at_the_initial_state_at_rest() -> None:
    scenario = preset("seed")
    bot = MujocoRobot(scenario)
    assert bot.state == pytest.approx(np.array(scenario.initial_state), abs=1e-9)
    assert np.abs(bot.data.qvel).max() == 0.0
    assert 0.045 < bot.rolling_radius <= 0.05  # wheels rest on the floor


def test_robot_config_is_validated() -> None:
    with pytest.raises(ConfigError, match="robot.wheel_radius"):
        RobotConfig(wheel_radius=-0.1)
    with pytest.raises(ConfigError, match="robot.com_offset"):
        RobotConfig(com_offset=0.3)
    with pytest.raises(ConfigError, match="robot.wheel_separation"):
        RobotConfig(wheel_separation=0.7).check_fits(preset("seed"))
    with pytest.raises(ConfigError, match="robot.timestep"):
        RobotConfig(timestep=0.003).check_fits(preset("seed"))


def test_wheel_speeds_invert_the_differential_drive() -> None:
    robot = RobotConfig()
    v, w = np.array([0.1, 0.5, 1.0]), np.array([-1.0, 0.3, 1.0])
    left, right = wheel_speeds(v, w, robot)
    r, b = robot.wheel_radius, robot.wheel_separation
    np.testing.assert_allclose(r * (left + right) / 2, v)
    np.testing.assert_allclose(r * (right - left) / b, w)


@pytest.mark.parametrize(
    "v, w", [(0.5, 0.0), (1.0, 0.0), (0.6, 0.5), (0.3, -1.0), (1.0, 1.0), (0.2, 0.8)]
)
def test_constant_command_follows_the_unicycle(free_robot: MujocoRobot, v: float, w: float) -> None:
    """Rolling at constant (v, ω) for 5 s (10 periods) ends within 1.5 % of the unicycle."""
    start = (-1.0, 0.5, 0.3)
    free_robot.reset(start)
    free_robot.set_velocity(v, w)
    expected = torch.tensor(start, dtype=torch.float64)
    u = torch.tensor([v, w], dtype=torch.float64)
    for _ in range(10):
        state, info = free_robot.step((v, w))
        expected = dynamics(expected, u, 0.5, "exact")
        assert not info.contact
    travelled = v * 5.0
    pos_err = float(np.hypot(*(state[:2] - expected[:2].numpy())))
    assert pos_err < 0.015 * travelled, f"position off by {pos_err:.4f} m of {travelled} m"
    turned = abs(w) * 5.0
    head_err = abs(float(wrap_angle(state[2] - float(expected[2]))))
    assert head_err < max(0.015 * turned, 0.005), f"heading off by {head_err:.4f} rad"
    # θ is unwrapped: it accumulates like the plant's θ, not wrapped to (−π, π].
    assert state[2] == pytest.approx(float(expected[2]), abs=max(0.015 * turned, 0.005))


def test_from_rest_the_robot_lags_only_by_its_acceleration(free_robot: MujocoRobot) -> None:
    """Starting at rest, v = 1 m/s for 5 s: the lag is about v²/(2 a_max) = 0.1 m (2 %)."""
    free_robot.reset((-2.0, 0.0, 0.0))
    for _ in range(10):
        state, _ = free_robot.step((1.0, 0.0))
    lag = 5.0 - (state[0] + 2.0)
    a_max = free_robot.robot.max_acceleration
    assert lag == pytest.approx(1.0 / (2 * a_max), abs=0.03)
    assert abs(state[1]) < 0.01 and abs(state[2]) < 0.01


def test_driving_at_an_obstacle_makes_a_contact() -> None:
    scenario = preset("seed")
    obs = scenario.obstacles[0]
    gap = obs.radius + scenario.robot_radius
    bot = MujocoRobot(scenario)
    bot.reset((obs.x - gap - 1.0, obs.y, 0.0))  # 1 m of free floor, heading at the centre
    contacts = []
    for _ in range(5):
        state, info = bot.step((1.0, 0.0))
        contacts.append(info.contact)
        distance = math.hypot(state[0] - obs.x, state[1] - obs.y)
        assert distance > gap - 0.1, "the obstacle must stop the robot, not let it through"
    assert not contacts[0]  # 0.5 m in the first period: still clear
    assert any(contacts), "driving into an obstacle produced no MuJoCo contact"
    assert distance < gap  # the geometric check agrees: the disc overlaps the obstacle
    # Driving away from it: the contact ends.
    bot.reset((obs.x - gap - 0.02, obs.y, math.pi))
    _, info = bot.step((1.0, 0.0))
    assert not info.contact


def test_disturbance_moves_and_turns_the_base(free_robot: MujocoRobot) -> None:
    free_robot.reset((0.0, 0.0, 0.2))
    free_robot.set_velocity(0.5, 0.0)
    before = free_robot.state
    w = (0.04, -0.03, 0.1)
    free_robot.perturb(w)
    assert free_robot.state == pytest.approx(before + np.array(w), abs=1e-12)
    # The velocity turned with the base: the robot keeps rolling straight ahead, along 0.3 rad.
    state, _ = free_robot.step((0.5, 0.0))
    displacement = state[:2] - (before[:2] + np.array(w[:2]))
    assert math.atan2(displacement[1], displacement[0]) == pytest.approx(0.3, abs=0.01)
    assert state[2] == pytest.approx(0.3, abs=0.005)


@pytest.mark.parametrize("w", [0.0, 1.0])
def test_a_disturbance_into_an_obstacle_does_not_tip_the_robot(w: float) -> None:
    """A pose disturbance that pushes the chassis 12 cm into an obstacle is resolved by the
    contact forces; the chassis rim on the floor keeps the base from flipping about its axle
    (before the chassis collided with the floor, this flipped it by ~90°)."""
    scenario = preset("seed")
    obs = scenario.obstacles[1]
    gap = obs.radius + scenario.robot_radius
    bot = MujocoRobot(scenario)
    bot.reset((obs.x + gap + 0.3, obs.y, math.pi))  # facing the obstacle, 0.3 m away
    tilts, contacts = [], 0
    for k in range(8):
        _, info = bot.step((1.0, w), (-0.12 if k == 2 else 0.0, 0.0, 0.0))
        tilts.append(math.degrees(bot.tilt))
        contacts += info.contact
    assert contacts > 0
    assert max(tilts) < 10.0, f"the base tilted by {max(tilts):.1f}°"


def test_a_contact_between_two_states_is_latched() -> None:
    """Grazing an obstacle mid-period: both states are clear, the step still counts."""
    scenario = preset("seed").replace(obstacles=(Obstacle(0.0, 0.0, 0.5),))
    bot = MujocoRobot(scenario)
    lane = 0.795  # centre distance at the closest point: 5 mm of overlap
    bot.reset((-0.3, lane, 0.0))
    bot.set_velocity(1.0, 0.0)
    before = bot.state
    after, info = bot.step((1.0, 0.0))
    for state in (before, after):
        (clearance,) = obstacle_clearance(state[0], state[1], scenario)
        assert clearance > 0, "the states themselves must be clear for this test"
    assert info.contact and 0 < info.max_penetration < 0.01


def test_contact_sensor_agrees_with_the_contact_list() -> None:
    """The latch reads a contact sensor; it must see exactly what data.contact holds."""
    scenario = preset("seed")
    obs = scenario.obstacles[0]
    bot = MujocoRobot(scenario)
    bot.reset((obs.x - 0.8 - 0.4, obs.y + 0.2, 0.0))
    adr = int(bot.model.sensor_adr[bot.model.sensor("chassis_obstacles").id])
    seen = []

    def compare(_: int) -> None:
        listed = bot.chassis_obstacle_contacts()
        found, dist = bot.data.sensordata[adr], bot.data.sensordata[adr + 1]
        from_sensor = -float(dist) if found > 0 and dist < 0 else None
        assert (listed is None) == (from_sensor is None)
        if listed is not None:
            assert listed == pytest.approx(from_sensor, abs=1e-12)
        seen.append(listed is not None)

    for _ in range(3):
        bot.step((1.0, 0.5), on_substep=compare)
    assert any(seen) and not all(seen)


def _obstacle_cylinders(model: mujoco.MjModel) -> list[int]:
    names = [model.geom(i).name for i in range(model.ngeom)]
    return [i for i, name in enumerate(names) if name.startswith("obstacle_")]


def test_three_obstacles_give_three_cylinders_and_each_is_felt() -> None:
    obstacles = (Obstacle(3.0, 3.0, 0.3), Obstacle(-3.0, -3.0, 0.4), Obstacle(0.0, -3.2, 0.2))
    scenario = Scenario(name="three", obstacles=obstacles)
    model = mujoco.MjModel.from_xml_string(build_mjcf(scenario))
    ids = _obstacle_cylinders(model)
    assert len(ids) == 3
    for i, obs in zip(ids, obstacles, strict=True):
        assert model.geom_type[i] == mujoco.mjtGeom.mjGEOM_CYLINDER
        assert tuple(model.geom_pos[i][:2]) == pytest.approx((obs.x, obs.y))
        assert model.geom_size[i][0] == pytest.approx(obs.radius)
    bot = MujocoRobot(scenario)
    for obs in obstacles:  # the contact sensor sees every one of them
        bot.reset((obs.x + obs.radius + scenario.robot_radius - 0.05, obs.y, math.pi))
        assert bot.step((0.1, 0.0))[1].contact


def test_a_scenario_without_obstacles_has_no_cylinder_and_runs() -> None:
    scenario = Scenario(name="empty", obstacles=())
    model = mujoco.MjModel.from_xml_string(build_mjcf(scenario))
    assert _obstacle_cylinders(model) == [] and model.nsensor == 0
    bot = MujocoRobot(scenario)
    state, info = bot.step((0.5, 0.2), noise=(0.01, -0.01, 0.02))
    assert not info.contact and np.isfinite(state).all()
