"""MuJoCo as a physics plant for the kinematic task (it knows nothing of scores).

:mod:`~.mjcf`: the differential-drive robot and the obstacles as MJCF; :mod:`~.env`: one
:class:`MujocoRobot` ((v, ω) held for Δ, then the seed's noise w_k as a pose disturbance, so two
policies on one seed meet the same disturbances in both simulators); :mod:`~.plant`:
:class:`MujocoPlant`, B robots as one :class:`torchctrl.plant.Plant`; :mod:`~.evaluate`: the
closed loop of any policy on it; :mod:`~.render`: offscreen films. Not called ``mujoco``, so
that it never shadows the MuJoCo library.
"""

from torchctrl.mujoco_sim.env import MujocoRobot, StepInfo
from torchctrl.mujoco_sim.mjcf import RobotConfig, build_mjcf, wheel_speeds
from torchctrl.mujoco_sim.plant import MujocoPlant

__all__ = ["MujocoPlant", "MujocoRobot", "StepInfo", "RobotConfig", "build_mjcf", "wheel_speeds"]
