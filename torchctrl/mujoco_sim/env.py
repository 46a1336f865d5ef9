"""One MuJoCo robot as a plant: a step servos the wheels at ω_L,R = (v ∓ ω·b/2)/r (clamped) for
Δ / timestep substeps, latching any penetrating chassis–obstacle contact, then w_k = (wx, wy, wθ)
shifts and turns the base (x_{k+1} = f(x_k, u_k) + w_k); state (x, y, θ) of the axle midpoint."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from torchctrl.mujoco_sim.mjcf import RobotConfig, build_mjcf, wheel_speeds
from torchctrl.scenario import Scenario


def yaw_of_quat(q: np.ndarray) -> float:
    """Yaw (rotation about world z) of a unit quaternion (w, x, y, z), in (−π, π]."""
    w, x, y, z = (float(v) for v in q)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


@dataclass(frozen=True)
class StepInfo:
    """What happened during one control step."""

    contact: bool  # a chassis–obstacle contact after at least one substep (latched)
    max_penetration: float  # its deepest penetration in the step, m (0 without contact)


class MujocoRobot:
    """One differential-drive robot in MuJoCo; ``model``: a compiled model to share."""

    def __init__(
        self,
        scenario: Scenario,
        robot: RobotConfig | None = None,
        model: mujoco.MjModel | None = None,
        markers: bool = True,
    ) -> None:
        self.scenario = scenario
        self.robot = robot or RobotConfig()
        self.substeps = self.robot.substeps(scenario)
        if model is None:
            model = mujoco.MjModel.from_xml_string(build_mjcf(scenario, self.robot, markers))
        self.model, self.data, m = model, mujoco.MjData(model), model
        base = m.joint("base")  # the free joint of the MJCF
        self._qpos_base = int(m.jnt_qposadr[base.id])
        self._qvel_base = int(m.jnt_dofadr[base.id])
        self._actuators = [m.actuator("wheel_left").id, m.actuator("wheel_right").id]
        self._wheel_dof = [int(m.jnt_dofadr[m.joint(n).id]) for n in ("wheel_left", "wheel_right")]
        self._chassis = m.geom("chassis").id
        obstacles = [m.geom(f"obstacle_{i}").id for i in range(len(scenario.obstacles))]
        self._is_obstacle = np.zeros(m.ngeom, dtype=bool)
        self._is_obstacle[obstacles] = True
        # Contact sensor (found, deepest dist) of chassis–obstacle contacts; -1: no obstacles.
        self._hit_adr = int(m.sensor_adr[m.sensor("chassis_obstacles").id]) if obstacles else -1
        marker = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "reference_marker")
        self._mocap = int(m.body_mocapid[marker]) if marker >= 0 else -1  # -1: no markers
        self._low = np.array(scenario.control_low, dtype=float)
        self._high = np.array(scenario.control_high, dtype=float)
        self.rolling_radius = self.robot.wheel_radius
        """Axle height of the settled robot, m: the radius the wheels roll on."""
        self.reset()

    def clone(self) -> MujocoRobot:
        """Another robot with its own MjData sharing this compiled model."""
        return MujocoRobot(self.scenario, self.robot, model=self.model)

    @property
    def state(self) -> np.ndarray:
        """(x, y, θ) of the base origin, float64 [3]; θ unwrapped (continuous)."""
        q, a = self.data.qpos, self._qpos_base
        return np.array([q[a], q[a + 1], self._theta])

    @property
    def tilt(self) -> float:
        """Angle between the base's z axis and the world's z axis, radians (0: upright)."""
        w, x, y, _ = (float(v) for v in self.data.qpos[self._qpos_base + 3 : self._qpos_base + 7])
        return math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y))))

    def chassis_obstacle_contacts(self) -> float | None:
        """Deepest current chassis–obstacle penetration (m ≥ 0) from ``data.contact``, or None."""
        d = self.data
        n = d.ncon
        if n == 0:
            return None
        geom = d.contact.geom[:n]
        hit = ((geom[:, 0] == self._chassis) & self._is_obstacle[geom[:, 1]]) | (
            (geom[:, 1] == self._chassis) & self._is_obstacle[geom[:, 0]]
        )
        if not hit.any():
            return None
        dist = d.contact.dist[:n][hit]
        inside = dist[dist < 0]
        return float(-inside.min()) if inside.size else None

    def reset(self, state: Sequence[float] | None = None, settle_s: float = 0.3) -> np.ndarray:
        """Settle the robot at (x, y, θ) (default the initial state) for ``settle_s`` with the
        wheels held, set the pose exactly, zero the velocities; returns the state."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        x, y, th = (float(v) for v in (self.scenario.initial_state if state is None else state))
        a = self._qpos_base
        quat = (math.cos(th / 2), 0.0, 0.0, math.sin(th / 2))
        d.qpos[a : a + 3] = (x, y, self.robot.wheel_radius)
        d.qpos[a + 3 : a + 7] = quat
        d.ctrl[:] = 0.0
        mujoco.mj_forward(m, d)
        for _ in range(int(round(settle_s / m.opt.timestep))):
            mujoco.mj_step(m, d)
        # The wheels sink a little into the soft contacts: they roll on the axle height.
        self.rolling_radius = z = float(d.qpos[a + 2])
        d.qpos[a : a + 3] = (x, y, z)
        d.qpos[a + 3 : a + 7] = quat
        d.qvel[:] = 0.0
        d.time = 0.0
        self._theta = th
        self._k = 0
        self._set_marker(0)
        mujoco.mj_forward(m, d)
        return self.state

    def set_velocity(self, v: float, w: float) -> None:
        """Give the robot the steady rolling motion of (v, ω) at once (for tests)."""
        d, a = self.data, self._qvel_base
        th = yaw_of_quat(d.qpos[self._qpos_base + 3 : self._qpos_base + 7])
        d.qvel[a : a + 3] = (v * math.cos(th), v * math.sin(th), 0.0)
        d.qvel[a + 3 : a + 6] = (0.0, 0.0, w)  # free joint angular velocity: body frame
        d.qvel[self._wheel_dof] = wheel_speeds(v, w, self.robot, self.rolling_radius)
        mujoco.mj_forward(self.model, d)

    def _set_marker(self, k: int) -> None:
        if self._mocap >= 0:
            ref = self.scenario.reference.evaluate(float(k), self.scenario.dt)
            self.data.mocap_pos[self._mocap] = (float(ref[0]), float(ref[1]), 0.05)

    def step(
        self,
        control: Sequence[float],
        noise: Sequence[float] | None = None,
        on_substep: Callable[[int], None] | None = None,
    ) -> tuple[np.ndarray, StepInfo]:
        """Hold (v, ω) (clamped) for Δ, then apply the disturbance (wx, wy, wθ) unless None;
        ``on_substep(i)`` runs after each MuJoCo step. Returns (x, y, θ) and a StepInfo."""
        m, d = self.model, self.data
        u = np.clip(np.asarray(control, dtype=float), self._low, self._high)
        left, right = wheel_speeds(float(u[0]), float(u[1]), self.robot, self.rolling_radius)
        d.ctrl[self._actuators] = (left, right)
        contact, depth = False, 0.0
        step, hit, sensordata = mujoco.mj_step, self._hit_adr, d.sensordata
        for i in range(self.substeps):
            step(m, d)
            # Latch: any substep with a penetrating chassis–obstacle contact marks the step.
            if hit >= 0 and sensordata[hit] > 0 and sensordata[hit + 1] < 0:
                contact = True
                depth = max(depth, -float(sensordata[hit + 1]))
            if on_substep is not None:
                on_substep(i)
        delta = yaw_of_quat(d.qpos[self._qpos_base + 3 : self._qpos_base + 7]) - self._theta
        self._theta += delta - 2.0 * math.pi * math.floor((delta + math.pi) / (2.0 * math.pi))
        if noise is not None:
            self.perturb(noise)
        self._k += 1
        self._set_marker(self._k)
        return self.state, StepInfo(contact, depth)

    def perturb(self, noise: Sequence[float]) -> None:
        """Shift the base by (wx, wy) and rotate it by wθ about world z (velocities rotate too)."""
        wx, wy, wth = (float(v) for v in noise)
        d, a, b = self.data, self._qpos_base, self._qvel_base
        d.qpos[a] += wx
        d.qpos[a + 1] += wy
        if wth != 0.0:
            quat = np.array(d.qpos[a + 3 : a + 7])
            rot = np.array([math.cos(wth / 2), 0.0, 0.0, math.sin(wth / 2)])
            out = np.empty(4)
            mujoco.mju_mulQuat(out, rot, quat)
            mujoco.mju_normalize4(out)
            d.qpos[a + 3 : a + 7] = out
            vx, vy = float(d.qvel[b]), float(d.qvel[b + 1])
            cw, sw = math.cos(wth), math.sin(wth)
            d.qvel[b : b + 2] = (cw * vx - sw * vy, sw * vx + cw * vy)
            self._theta += wth
        mujoco.mj_forward(self.model, d)
