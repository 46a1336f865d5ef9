"""MuJoCo as a physics plant for the kinematic task (it knows nothing of scores): the MJCF
(:mod:`~.mjcf`), one robot (:mod:`~.env`), B robots as a :class:`torchctrl.plant.Plant`
(:mod:`~.plant`), the closed loop (:mod:`~.evaluate`) and offscreen films (:mod:`~.render`).
Not called ``mujoco``, so that it never shadows the MuJoCo library.
"""

from torchctrl.mujoco_sim.env import MujocoRobot, StepInfo
from torchctrl.mujoco_sim.mjcf import RobotConfig, build_mjcf, wheel_speeds
from torchctrl.mujoco_sim.plant import MujocoPlant

__all__ = ["MujocoPlant", "MujocoRobot", "StepInfo", "RobotConfig", "build_mjcf", "wheel_speeds"]
