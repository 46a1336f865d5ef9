"""MuJoCo as a physics plant for the kinematic task (it knows nothing of scores).

* :mod:`~torchctrl.mujoco_sim.mjcf`: the differential-drive robot and the obstacles as MJCF,
  generated from a :class:`~torchctrl.scenario.Scenario`.
* :mod:`~torchctrl.mujoco_sim.env`: :class:`MujocoRobot`, (v, ω) held for Δ, seeded pose
  disturbances, chassis–obstacle contacts.
* :mod:`~torchctrl.mujoco_sim.plant`: :class:`MujocoPlant`, B robots as one
  :class:`torchctrl.plant.Plant` for :func:`torchctrl.sim.closed_loop`.
* :mod:`~torchctrl.mujoco_sim.evaluate`: :func:`simulate_mujoco`, the closed loop of any policy
  on it (scored by :func:`torchctrl.evaluate.evaluate_mujoco`, beside the kinematic plant).
* :mod:`~torchctrl.mujoco_sim.render`: offscreen rendering to GIF/MP4.

The package is not called ``mujoco`` so that it never shadows the MuJoCo library.

Design choices (what ``torchctrl mujoco`` measures):

* **Robot.** Base origin = axle midpoint; the chassis is a cylinder of the scenario's
  ``robot_radius``; two wheels (r = 5 cm, track 0.4 m) with velocity servos (kv = 5 N·m·s/rad,
  torque limited to ≤ 5 m/s² of acceleration, wheel–floor friction 1) and a frictionless rear
  caster; 4.6 kg. (v, ω) → ω_L,R = (v ∓ ωb/2)/r_roll, held for Δ = 0.5 s while MuJoCo steps at
  2 ms (250 substeps, implicit-fast integrator). r_roll is the axle height after settling.
  The robot starts each episode at rest, so it needs ~0.1 s to reach a commanded speed
  (the kinematic plant changes speed instantly); at constant (v, ω) it follows the exact
  unicycle discretisation to within ~1 % over 5 s.
* **Disturbances.** The kinematic plant is x_{k+1} = f(x_k, u_k) + w_k. Here w_k (the same
  draw, :func:`torchctrl.sim.draw_noise` of the seed) is applied once per control period,
  after integrating u_k: the base is shifted by (wx, wy) and rotated by wθ about the world z
  axis (its world-frame velocity rotated with it). So two policies on one seed meet the same
  disturbances, in MuJoCo and in the kinematic simulator alike. A disturbance that moves the
  chassis into an obstacle is resolved by MuJoCo's contact forces (it is pushed back out).
* **Collisions.** ``mujoco.contact_collisions``: a control step counts when, after any of its
  substeps, MuJoCo has a penetrating contact between the chassis and an obstacle cylinder
  (chassis–floor contacts, which only stop the body pitching, do not count). ``collisions`` (the kinematic evaluator's
  geometric check, centre distance < obstacle + robot radius at the states x_1 … x_T) is
  reported beside it. The contact check also sees the path between two states.
* **Metrics.** The MuJoCo states form a :class:`torchctrl.sim.Rollout`, so both tracking
  metrics and the table are those of :mod:`torchctrl.metrics` (applied in
  :mod:`torchctrl.evaluate`); the gap is MuJoCo minus the kinematic simulator on the same
  seeds.
* **Rendering.** Offscreen via ``MUJOCO_GL=egl`` (Debian: ``libegl1 libegl-mesa0
  libgl1-mesa-dri libopengl0``, Mesa's software rasteriser, no GPU needed) or ``osmesa``
  (``libosmesa6``); GIF via Pillow, MP4 via the optional ``imageio-ffmpeg``.
"""

from torchctrl.mujoco_sim.env import MujocoRobot, StepInfo
from torchctrl.mujoco_sim.mjcf import RobotConfig, build_mjcf, wheel_speeds
from torchctrl.mujoco_sim.plant import MujocoPlant

__all__ = ["MujocoPlant", "MujocoRobot", "StepInfo", "RobotConfig", "build_mjcf", "wheel_speeds"]
