"""MuJoCo as a physics plant for the kinematic task (it knows nothing of scores).

:mod:`~.mjcf` generates the differential-drive robot and the obstacles as MJCF from a
:class:`~torchctrl.scenario.Scenario`; :mod:`~.env` is one :class:`MujocoRobot` ((v, ω) held
for Δ, pose disturbances, contacts); :mod:`~.plant` is :class:`MujocoPlant`, B robots as one
:class:`torchctrl.plant.Plant`; :mod:`~.evaluate` runs any policy on it
(:func:`torchctrl.sim.closed_loop`, scored by :func:`torchctrl.evaluate.evaluate_mujoco`);
:mod:`~.render` films it offscreen (``MUJOCO_GL=egl`` or ``osmesa``) to GIF or MP4. The
package is not called ``mujoco`` so that it never shadows the MuJoCo library.

Design: the robot (axle-midpoint origin, chassis of the scenario's ``robot_radius``, two
velocity-servoed wheels, a frictionless caster, 4.6 kg) holds ω_L,R = (v ∓ ωb/2)/r_roll for
Δ = 0.5 s (250 implicit-fast substeps of 2 ms), starting each episode at rest. The kinematic
noise w_k of the seed (:func:`torchctrl.sim.draw_noise`) is applied once per control period as
a pose disturbance, so two policies on one seed meet the same disturbances in both simulators.
``mujoco.contact_collisions`` counts control steps with a penetrating chassis–obstacle contact
after any substep, beside the geometric check ``collisions`` on the states.
"""

from torchctrl.mujoco_sim.env import MujocoRobot, StepInfo
from torchctrl.mujoco_sim.mjcf import RobotConfig, build_mjcf, wheel_speeds
from torchctrl.mujoco_sim.plant import MujocoPlant

__all__ = ["MujocoPlant", "MujocoRobot", "StepInfo", "RobotConfig", "build_mjcf", "wheel_speeds"]
