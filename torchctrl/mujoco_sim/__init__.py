"""MuJoCo closed-loop evaluation of exported policies (a physics plant for the kinematic task).

* :mod:`~torchctrl.mujoco_sim.mjcf`: the differential-drive robot and the obstacles as MJCF,
  generated from a :class:`~torchctrl.scenario.Scenario`.
* :mod:`~torchctrl.mujoco_sim.env`: :class:`MujocoRobot`, (v, ω) held for Δ, seeded pose
  disturbances, chassis–obstacle contacts.
* :mod:`~torchctrl.mujoco_sim.evaluate`: batched closed loop of any policy, the metrics of the
  kinematic evaluator and the gap between the two.
* :mod:`~torchctrl.mujoco_sim.render`: offscreen rendering to GIF/MP4.

The package is not called ``mujoco`` so that it never shadows the MuJoCo library.
"""

from torchctrl.mujoco_sim.env import MujocoRobot, StepInfo
from torchctrl.mujoco_sim.mjcf import RobotConfig, build_mjcf, wheel_speeds

__all__ = ["MujocoRobot", "StepInfo", "RobotConfig", "build_mjcf", "wheel_speeds"]
