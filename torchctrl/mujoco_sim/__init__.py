"""MuJoCo as a plant: MJCF (:mod:`~.mjcf`), one robot (:mod:`~.env`), B robots (:mod:`~.plant`),
the closed loop (:mod:`~.evaluate`), films (:mod:`~.render`); not named ``mujoco`` (shadowing)."""

from torchctrl.mujoco_sim.env import MujocoRobot, StepInfo
from torchctrl.mujoco_sim.mjcf import RobotConfig, build_mjcf, wheel_speeds
from torchctrl.mujoco_sim.plant import MujocoPlant

__all__ = ["MujocoPlant", "MujocoRobot", "StepInfo", "RobotConfig", "build_mjcf", "wheel_speeds"]
