"""MJCF of a differential-drive robot for a scenario: a floor, a free ``base`` (origin: the axle
midpoint) with the ``chassis`` cylinder of the robot radius, velocity-servoed wheels at y = ±b/2
and a caster; a cylinder ``obstacle_<i>`` per obstacle; a contact sensor ``chassis_obstacles``."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

from torchctrl.scenario import Scenario, require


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
        non_negative = ("chassis_clearance", "com_offset")
        for name in sorted((f.name for f in fields(self)), key=non_negative.__contains__):
            value, sign = getattr(self, name), "≥" if name in non_negative else ">"
            ok = isinstance(value, (int, float)) and math.isfinite(value)
            ok = ok and (value >= 0 if sign == "≥" else value > 0)
            require(ok, f"robot.{name}", f"must be a finite number {sign} 0, got {value!r}")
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
        side = self.wheel_separation / 2 + self.wheel_width / 2
        require(
            side < radius,
            "robot.wheel_separation",
            f"wheels reach {math.hypot(side, self.wheel_radius):.3f} m sideways, outside the robot "
            f"disc of radius {radius}",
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
    def torque_limit(self) -> float:
        """Per-wheel torque bound τ = m·a_max·r/2, N·m, m = base + 2 wheels."""
        mass = self.base_mass + 2 * self.wheel_mass
        return mass * self.max_acceleration * self.wheel_radius / 2


def wheel_speeds(
    v: Any, w: Any, robot: RobotConfig, rolling_radius: float | None = None
) -> tuple[Any, Any]:
    """(ω_L, ω_R) = ((v − ω·b/2)/r, (v + ω·b/2)/r) in rad/s; ``rolling_radius`` replaces r."""
    half = robot.wheel_separation / 2
    r = robot.wheel_radius if rolling_radius is None else rolling_radius
    return (v - w * half) / r, (v + w * half) / r


def _f(x: float) -> str:
    return f"{x:.9g}"


def _vec(*xs: float) -> str:
    return " ".join(_f(x) for x in xs)


def _base(scenario: Scenario, robot: RobotConfig) -> str:
    """The free base (origin: the axle midpoint at z = r; a solid disc's inertia): chassis, heading
    mark, caster and the two wheels on hinges about the body y axis."""
    r, radius, height = robot.wheel_radius, scenario.robot_radius, robot.chassis_height
    x0, y0, th0 = scenario.initial_state
    chassis_z = robot.chassis_clearance + height / 2 - r
    m, mw = robot.base_mass, robot.wheel_mass
    ixx = m * (3 * radius**2 + height**2) / 12
    izz = m * radius**2 / 2
    iw_axis = mw * r**2 / 2
    iw_other = mw * (3 * r**2 + robot.wheel_width**2) / 12
    wheels = "".join(
        f"""\
      <body name="wheel_{side}" pos="{_vec(0.0, sign * (robot.wheel_separation / 2), 0.0)}">
        <joint name="wheel_{side}" type="hinge" axis="0 1 0" />
        <inertial pos="0 0 0" mass="{_f(mw)}" diaginertia="{_vec(iw_other, iw_axis, iw_other)}"/>
        <geom name="wheel_{side}" type="cylinder" size="{_f(r)} {_f(robot.wheel_width / 2)}" quat="0.70710678 0.70710678 0 0" rgba="0.1 0.1 0.1 1" contype="1" conaffinity="1" condim="3" friction="{_f(robot.wheel_friction)} 0.005 0.0001" mass="0"/>
      </body>
"""
        for side, sign in (("left", 1.0), ("right", -1.0))
    )
    return f"""\
    <body name="base" pos="{_vec(x0, y0, r)}" quat="{_vec(math.cos(th0 / 2), 0.0, 0.0, math.sin(th0 / 2))}">
      <freejoint name="base"/>
      <inertial pos="{_vec(-robot.com_offset, 0.0, robot.com_height - r)}" mass="{_f(m)}" diaginertia="{_vec(ixx, ixx, izz)}"/>
      <geom name="chassis" type="cylinder" size="{_f(radius)} {_f(height / 2)}" pos="{_vec(0.0, 0.0, chassis_z)}" rgba="0.15 0.35 0.75 0.9" contype="3" conaffinity="3" mass="0"/>
      <site name="heading" type="box" size="{_vec(radius * 0.45, 0.02, 0.01)}" pos="{_vec(radius * 0.45, 0.0, chassis_z + height / 2)}" rgba="1 0.85 0.1 1"/>
      <geom name="caster" type="sphere" size="{_f(robot.caster_radius)}" pos="{_vec(-robot.caster_offset, 0.0, robot.caster_radius - r)}" rgba="0.2 0.2 0.2 1" contype="1" conaffinity="1" condim="1" mass="0"/>
{wheels}    </body>
"""


def build_mjcf(scenario: Scenario, robot: RobotConfig | None = None, markers: bool = True) -> str:
    """The MJCF text of the robot and the obstacles (in one static body); ``markers`` adds visual
    ones: the reference path as dots and a mocap sphere ``reference_marker``."""
    robot = robot or RobotConfig()
    robot.check_fits(scenario)
    ref = scenario.reference_table()
    x0, y0, _ = scenario.initial_state
    coords = [abs(x0), abs(y0), *(float(abs(v)) for v in ref[:, :2].ravel())]
    coords += [max(abs(o.x), abs(o.y)) + o.radius for o in scenario.obstacles]
    extent = 2.0 + max(coords)
    half = robot.obstacle_height / 2
    obstacles = "".join(
        f'      <geom name="obstacle_{i}" type="cylinder" size="{_f(o.radius)} {_f(half)}" pos="{_vec(o.x, o.y, half)}" rgba="0.45 0.45 0.5 1" contype="2" conaffinity="2" solref="0.01 1"/>\n'
        for i, o in enumerate(scenario.obstacles)
    )
    dots = "".join(
        f'    <site name="ref_{k}" type="box" size="0.022 0.022 0.002" pos="{_vec(rx, ry, 0.005)}" rgba="0.1 0.1 0.1 0.6"/>\n'
        for k, (rx, ry, _) in enumerate(ref)
    )
    marker = f"""\
    <body name="reference_marker" mocap="true" pos="{_vec(ref[0][0], ref[0][1], 0.05)}">
      <geom name="reference_marker" type="sphere" size="0.06" rgba="0.9 0.2 0.2 0.8"/>
    </body>
"""
    sensor = """\
  <sensor>
    <contact name="chassis_obstacles" geom1="chassis" body2="obstacles" data="found dist" reduce="mindist" num="1"/>
  </sensor>
"""
    tau = robot.torque_limit
    w_abs = max(abs(b) for b in scenario.w_bounds)
    ctrl_max = 2.0 * max(
        (scenario.v_bounds[1] + w_abs * (robot.wheel_separation / 2)) / robot.wheel_radius, 1e-6
    )
    servos = "".join(
        f'    <velocity name="wheel_{side}" joint="wheel_{side}" kv="{_f(robot.actuator_kv)}" ctrlrange="{_vec(-ctrl_max, ctrl_max)}" forcerange="{_vec(-tau, tau)}"/>\n'
        for side in ("left", "right")
    )
    return f"""\
<mujoco model="torchctrl_diffdrive_{scenario.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{_f(robot.timestep)}" integrator="implicitfast" gravity="0 0 -9.81"/>
  <visual><global offwidth="1280" offheight="1280"/><quality shadowsize="2048" numslices="24" numstacks="8"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="512" height="512" rgb1="0.82 0.82 0.80" rgb2="0.74 0.74 0.72"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true"/>
  </asset>
  <default>
    <geom contype="0" conaffinity="0" condim="1" margin="0"/>
  </default>
  <worldbody>
    <light name="sun" pos="0 0 8" dir="0 0 -1" directional="true" diffuse="0.8 0.8 0.8"/>
    <geom name="floor" type="plane" size="{_f(extent)} {_f(extent)} 0.1" material="grid" contype="1" conaffinity="1" condim="1"/>
    <body name="obstacles">
{obstacles}    </body>
{dots if markers else ""}{_base(scenario, robot)}{marker if markers else ""}  </worldbody>
{sensor if scenario.obstacles else ""}  <actuator>
{servos}  </actuator>
</mujoco>
"""
