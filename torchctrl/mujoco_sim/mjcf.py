"""The MuJoCo robot, generated from the scenario: MJCF text for a differential-drive base.

The model (:func:`build_mjcf`) holds, in world coordinates (metres, z up):

* a floor plane;
* one free-floating base body ``base`` whose origin is the midpoint of the wheel axle at
  wheel-centre height. Its pose (x, y, yaw) is the unicycle state (x, y, θ). It carries
  - ``chassis``: a vertical cylinder of radius ``scenario.robot_radius`` (the robot disc of
    the geometric collision check), raised ``chassis_clearance`` above the floor, colliding
    with the obstacles (collision bit 2) and with the floor (bit 1: its rim stops the body
    from pitching about the axle more than a few degrees, e.g. when it pushes an obstacle);
  - ``wheel_left`` / ``wheel_right``: two driven wheels of radius ``wheel_radius`` on hinge
    joints about the body y axis, at y = ±``wheel_separation``/2, each with a velocity
    actuator (force = kv·(ω_cmd − ω_wheel), torque limited to give at most
    ``max_acceleration``); they touch only the floor (bit 1) with friction ``wheel_friction``;
  - ``caster``: a frictionless sphere (condim 1) at x = −``caster_offset`` that carries the
    rest of the weight; the ballast puts the centre of mass between it and the axle;
* one vertical cylinder per obstacle (geom ``obstacle_<i>``, all in the static body
  ``obstacles``) of the obstacle's radius at its position (bit 2);
* a contact sensor ``chassis_obstacles`` (data ``found dist``, reduced to the deepest
  contact) between the chassis and the obstacles, read after every substep.

Wheel speeds follow from (v, ω) by the differential-drive kinematics
ω_R = (v + ω·b/2)/r, ω_L = (v − ω·b/2)/r (b: wheel separation, r: wheel radius), see
:func:`wheel_speeds`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from torchctrl.scenario import Scenario, require

__all__ = ["RobotConfig", "build_mjcf", "wheel_speeds", "GEOM_NAMES"]

GEOM_NAMES = {
    "floor": "floor",
    "chassis": "chassis",
    "wheel_left": "wheel_left",
    "wheel_right": "wheel_right",
    "caster": "caster",
}
"""Names of the robot's geoms in the generated model (obstacles are ``obstacle_<i>``)."""


@dataclass(frozen=True)
class RobotConfig:
    """Physical parameters of the MuJoCo differential-drive robot (SI units)."""

    timestep: float = 0.002
    """MuJoCo integration step in seconds (the control period Δ must be a multiple of it)."""
    wheel_radius: float = 0.05
    """Radius r of the two driven wheels."""
    wheel_width: float = 0.02
    """Width of each wheel."""
    wheel_separation: float = 0.4
    """Distance b between the wheel contact points (the axle track)."""
    chassis_height: float = 0.1
    """Height of the chassis cylinder (its radius is the scenario's robot_radius)."""
    chassis_clearance: float = 0.02
    """Gap between the floor and the bottom of the chassis."""
    caster_radius: float = 0.025
    """Radius of the frictionless caster sphere."""
    caster_offset: float = 0.24
    """Distance of the caster centre behind the axle (must stay inside the chassis disc)."""
    base_mass: float = 4.0
    """Mass of the base (chassis, battery, electronics), kg."""
    com_offset: float = 0.04
    """Distance of the base's centre of mass behind the axle (towards the caster), m."""
    com_height: float = 0.04
    """Height of the base's centre of mass above the floor, m (a low battery)."""
    wheel_mass: float = 0.3
    """Mass of each wheel, kg."""
    wheel_friction: float = 1.0
    """Sliding friction coefficient between the wheels and the floor."""
    actuator_kv: float = 5.0
    """Velocity-servo gain kv of each wheel actuator, N·m per rad/s (a stiff motor controller)."""
    max_acceleration: float = 5.0
    """Largest linear acceleration the wheel torque limit allows, m/s² (sets the forcerange)."""
    obstacle_height: float = 0.5
    """Height of the obstacle cylinders, m."""

    def __post_init__(self) -> None:
        for name in (
            "timestep",
            "wheel_radius",
            "wheel_width",
            "wheel_separation",
            "chassis_height",
            "caster_radius",
            "caster_offset",
            "base_mass",
            "com_height",
            "wheel_mass",
            "wheel_friction",
            "actuator_kv",
            "max_acceleration",
            "obstacle_height",
        ):
            value = getattr(self, name)
            require(
                isinstance(value, (int, float)) and math.isfinite(value) and value > 0,
                f"robot.{name}",
                f"must be a finite number > 0, got {value!r}",
            )
        for name in ("chassis_clearance", "com_offset"):
            value = getattr(self, name)
            require(
                isinstance(value, (int, float)) and math.isfinite(value) and value >= 0,
                f"robot.{name}",
                f"must be a finite number ≥ 0, got {value!r}",
            )
        require(
            self.com_offset < self.caster_offset,
            "robot.com_offset",
            f"the centre of mass ({self.com_offset} m behind the axle) must lie between the "
            f"axle and the caster ({self.caster_offset} m), or the robot tips over",
        )
        require(
            self.caster_radius < self.wheel_radius,
            "robot.caster_radius",
            f"must be below the wheel radius {self.wheel_radius}, got {self.caster_radius}",
        )

    def check_fits(self, scenario: Scenario) -> None:
        """Fail unless the wheels and the caster fit inside the robot disc and Δ divides."""
        radius = scenario.robot_radius
        require(radius > 0, "robot_radius", "the MuJoCo robot needs a robot_radius > 0")
        wheel_reach = math.hypot(
            self.wheel_separation / 2 + self.wheel_width / 2, self.wheel_radius
        )
        require(
            self.wheel_separation / 2 + self.wheel_width / 2 < radius,
            "robot.wheel_separation",
            f"wheels reach {wheel_reach:.3f} m sideways, outside the robot disc of radius {radius}",
        )
        require(
            self.caster_offset + self.caster_radius < radius,
            "robot.caster_offset",
            f"the caster reaches {self.caster_offset + self.caster_radius:.3f} m, outside the "
            f"robot disc of radius {radius}",
        )
        ratio = scenario.dt / self.timestep
        require(
            abs(ratio - round(ratio)) < 1e-6 and round(ratio) >= 1,
            "robot.timestep",
            f"the control period {scenario.dt} s is not a whole number of {self.timestep} s steps",
        )

    def substeps(self, scenario: Scenario) -> int:
        """MuJoCo steps per control period: Δ / timestep."""
        self.check_fits(scenario)
        return int(round(scenario.dt / self.timestep))

    @property
    def total_mass(self) -> float:
        """Base plus wheels, kg."""
        return self.base_mass + 2 * self.wheel_mass

    @property
    def torque_limit(self) -> float:
        """Per-wheel torque bound τ = m·a_max·r/2, N·m (two wheels share the force m·a)."""
        return self.total_mass * self.max_acceleration * self.wheel_radius / 2


def wheel_speeds(
    v: Any, w: Any, robot: RobotConfig, rolling_radius: float | None = None
) -> tuple[Any, Any]:
    """(ω_L, ω_R) in rad/s of the wheels for a body speed v (m/s) and turn rate ω (rad/s).

    ω_L = (v − ω·b/2)/r, ω_R = (v + ω·b/2)/r; a positive wheel speed rolls forward.
    ``rolling_radius`` replaces the nominal r (the axle height of the settled robot, which
    the soft contacts make slightly smaller). Works on floats and NumPy arrays alike.
    """
    half = robot.wheel_separation / 2
    r = robot.wheel_radius if rolling_radius is None else rolling_radius
    return (v - w * half) / r, (v + w * half) / r


def _f(x: float) -> str:
    return f"{x:.9g}"


def _vec(*xs: float) -> str:
    return " ".join(_f(x) for x in xs)


def _header(scenario: Scenario, robot: RobotConfig) -> list[str]:
    """Compiler, options, visual settings, the floor's texture and the floor plane."""
    x0, y0, _ = scenario.initial_state
    extent = 2.0 + max(
        [abs(x0), abs(y0)]
        + [abs(o.x) + o.radius for o in scenario.obstacles]
        + [abs(o.y) + o.radius for o in scenario.obstacles]
        + [float(abs(v)) for v in scenario.reference_table()[:, :2].ravel()]
    )
    return [
        f'<mujoco model="torchctrl_diffdrive_{scenario.name}">',
        '  <compiler angle="radian" autolimits="true"/>',
        f'  <option timestep="{_f(robot.timestep)}" integrator="implicitfast" gravity="0 0 -9.81"/>',
        '  <visual><global offwidth="1280" offheight="1280"/><quality shadowsize="2048" numslices="24" numstacks="8"/></visual>',
        "  <asset>",
        '    <texture name="grid" type="2d" builtin="checker" width="512" height="512" '
        'rgb1="0.82 0.82 0.80" rgb2="0.74 0.74 0.72"/>',
        '    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true"/>',
        "  </asset>",
        "  <default>",
        '    <geom contype="0" conaffinity="0" condim="1" margin="0"/>',
        "  </default>",
        "  <worldbody>",
        '    <light name="sun" pos="0 0 8" dir="0 0 -1" directional="true" diffuse="0.8 0.8 0.8"/>',
        f'    <geom name="floor" type="plane" size="{_f(extent)} {_f(extent)} 0.1" '
        'material="grid" contype="1" conaffinity="1" condim="1"/>',
    ]


def _obstacles(scenario: Scenario, robot: RobotConfig) -> list[str]:
    """One cylinder ``obstacle_<i>`` per obstacle of the scenario (none for none), in one
    static body, so that one contact sensor sees all of them."""
    half = robot.obstacle_height / 2
    lines = ['    <body name="obstacles">']
    for i, obs in enumerate(scenario.obstacles):
        lines.append(
            f'      <geom name="obstacle_{i}" type="cylinder" size="{_f(obs.radius)} '
            f'{_f(half)}" pos="{_vec(obs.x, obs.y, half)}" '
            'rgba="0.45 0.45 0.5 1" contype="2" conaffinity="2" solref="0.01 1"/>'
        )
    lines.append("    </body>")
    return lines


def _reference_dots(scenario: Scenario) -> list[str]:
    """Visual-only dots along the reference path."""
    return [
        f'    <site name="ref_{k}" type="box" size="0.022 0.022 0.002" pos="{_vec(rx, ry, 0.005)}" '
        'rgba="0.1 0.1 0.1 0.6"/>'
        for k, (rx, ry, _) in enumerate(scenario.reference_table())
    ]


def _base(scenario: Scenario, robot: RobotConfig) -> list[str]:
    """The free-floating base: chassis, heading mark, caster and the two wheel bodies."""
    r = robot.wheel_radius
    radius = scenario.robot_radius
    x0, y0, th0 = scenario.initial_state
    # Base origin: axle midpoint at wheel-centre height above the floor (z = r).
    chassis_z = robot.chassis_clearance + robot.chassis_height / 2 - r
    caster_z = robot.caster_radius - r
    com_z = robot.com_height - r
    m = robot.base_mass
    # Inertia of the base as a solid disc of the chassis size (a reasonable estimate).
    ixx = m * (3 * radius**2 + robot.chassis_height**2) / 12
    izz = m * radius**2 / 2
    quat = _vec(math.cos(th0 / 2), 0.0, 0.0, math.sin(th0 / 2))
    lines = [
        f'    <body name="base" pos="{_vec(x0, y0, r)}" quat="{quat}">',
        '      <freejoint name="base"/>',
        f'      <inertial pos="{_vec(-robot.com_offset, 0.0, com_z)}" mass="{_f(m)}" '
        f'diaginertia="{_vec(ixx, ixx, izz)}"/>',
        f'      <geom name="chassis" type="cylinder" size="{_f(radius)} {_f(robot.chassis_height / 2)}" '
        f'pos="{_vec(0.0, 0.0, chassis_z)}" rgba="0.15 0.35 0.75 0.9" contype="3" conaffinity="3" '
        'mass="0"/>',
        f'      <site name="heading" type="box" size="{_vec(radius * 0.45, 0.02, 0.01)}" '
        f'pos="{_vec(radius * 0.45, 0.0, chassis_z + robot.chassis_height / 2)}" rgba="1 0.85 0.1 1"/>',
        f'      <geom name="caster" type="sphere" size="{_f(robot.caster_radius)}" '
        f'pos="{_vec(-robot.caster_offset, 0.0, caster_z)}" rgba="0.2 0.2 0.2 1" contype="1" '
        'conaffinity="1" condim="1" mass="0"/>',
    ]
    return lines + _wheels(robot) + ["    </body>"]


def _wheels(robot: RobotConfig) -> list[str]:
    """The two driven wheels on hinge joints about the body y axis."""
    r = robot.wheel_radius
    mw = robot.wheel_mass
    iw_axis = mw * r**2 / 2
    iw_other = mw * (3 * r**2 + robot.wheel_width**2) / 12
    half = robot.wheel_separation / 2
    lines: list[str] = []
    for side, sign in (("left", 1.0), ("right", -1.0)):
        lines += [
            f'      <body name="wheel_{side}" pos="{_vec(0.0, sign * half, 0.0)}">',
            f'        <joint name="wheel_{side}" type="hinge" axis="0 1 0" />',
            f'        <inertial pos="0 0 0" mass="{_f(mw)}" '
            f'diaginertia="{_vec(iw_other, iw_axis, iw_other)}"/>',
            f'        <geom name="wheel_{side}" type="cylinder" size="{_f(r)} {_f(robot.wheel_width / 2)}" '
            'quat="0.70710678 0.70710678 0 0" rgba="0.1 0.1 0.1 1" contype="1" conaffinity="1" '
            f'condim="3" friction="{_f(robot.wheel_friction)} 0.005 0.0001" mass="0"/>',
            "      </body>",
        ]
    return lines


def _reference_marker(scenario: Scenario) -> list[str]:
    """The mocap sphere ``reference_marker`` for the current reference point."""
    rx0, ry0, _ = scenario.reference_table()[0]
    return [
        f'    <body name="reference_marker" mocap="true" pos="{_vec(rx0, ry0, 0.05)}">',
        '      <geom name="reference_marker" type="sphere" size="0.06" rgba="0.9 0.2 0.2 0.8"/>',
        "    </body>",
    ]


def _sensor_and_actuators(scenario: Scenario, robot: RobotConfig) -> list[str]:
    """The chassis–obstacle contact sensor (with obstacles) and the wheel velocity servos."""
    lines: list[str] = []
    if scenario.obstacles:
        # Chassis–obstacle contacts: how many, and the deepest (most negative distance).
        lines += [
            "  <sensor>",
            '    <contact name="chassis_obstacles" geom1="chassis" body2="obstacles" '
            'data="found dist" reduce="mindist" num="1"/>',
            "  </sensor>",
        ]
    half = robot.wheel_separation / 2
    tau = robot.torque_limit
    w_max = (
        scenario.v_bounds[1] + max(abs(b) for b in scenario.w_bounds) * half
    ) / robot.wheel_radius
    ctrl_max = 2.0 * max(w_max, 1e-6)
    lines += ["  <actuator>"]
    for side in ("left", "right"):
        lines.append(
            f'    <velocity name="wheel_{side}" joint="wheel_{side}" kv="{_f(robot.actuator_kv)}" '
            f'ctrlrange="{_vec(-ctrl_max, ctrl_max)}" forcerange="{_vec(-tau, tau)}"/>'
        )
    return lines + ["  </actuator>"]


def build_mjcf(scenario: Scenario, robot: RobotConfig | None = None, markers: bool = True) -> str:
    """The MJCF XML text of the robot and the scenario's obstacles.

    Args:
        scenario: supplies the robot radius (the chassis disc), the obstacles (one cylinder
            each, of their radius at their positions; none for a scenario without
            obstacles), the initial pose and the reference.
        robot: the physical parameters (default :class:`RobotConfig`).
        markers: also add visual-only markers (no collisions, no mass): the reference path as
            small dots and a mocap sphere ``reference_marker`` for the current reference point.

    Returns:
        The model as MJCF text (load it with ``mujoco.MjModel.from_xml_string``).
    """
    robot = robot or RobotConfig()
    robot.check_fits(scenario)
    lines = _header(scenario, robot) + _obstacles(scenario, robot)
    if markers:
        lines += _reference_dots(scenario)
    lines += _base(scenario, robot)
    if markers:
        lines += _reference_marker(scenario)
    lines += ["  </worldbody>"]
    lines += _sensor_and_actuators(scenario, robot)
    lines += ["</mujoco>", ""]
    return "\n".join(lines)
