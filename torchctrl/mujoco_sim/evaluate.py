"""Closed-loop evaluation of any exported policy on the MuJoCo robot, beside the kinematic one.

:func:`simulate_mujoco` runs a policy ``u[B, 2] = policy(state[B, 3] float32, k[B] int64)`` on
B MuJoCo robots in lock step (one policy call per control step serves all seeds, as in
:func:`torchctrl.sim.simulate`), with the disturbances w_k of
:func:`torchctrl.sim.draw_noise` applied once per control period as pose perturbations (see
:mod:`torchctrl.mujoco_sim.env`). The MuJoCo states become a :class:`torchctrl.sim.Rollout`,
so :func:`torchctrl.metrics.summarize` and :func:`~torchctrl.metrics.format_table` apply
unchanged; collisions are reported twice: the geometric check of the kinematic evaluator
(centre distance < obstacle + robot radius, from the MuJoCo states) and MuJoCo's own contacts
between the chassis and the obstacle geoms, latched per control step.

:func:`evaluate_mujoco` loads a policy file through the contract (``docs/policy.md``) alone,
runs it in MuJoCo and in the kinematic simulator on the same seeds, and returns both records
and the gap between them (:func:`kinematic_gap`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchctrl.evaluate import evaluate_policy
from torchctrl.export import LoadedPolicy, load_policy
from torchctrl.metrics import METRICS, format_table, stats, summarize
from torchctrl.mujoco_sim.env import MujocoRobot
from torchctrl.mujoco_sim.mjcf import RobotConfig
from torchctrl.scenario import ConfigError, Scenario, load_scenario
from torchctrl.sim import Policy, Rollout, call_policy, check_run, draw_noise

__all__ = [
    "TIPPED_DEG",
    "MujocoRollout",
    "MujocoEvaluation",
    "simulate_mujoco",
    "summarize_mujoco",
    "kinematic_gap",
    "check_scenario_matches",
    "resolve_scenario",
    "evaluate_mujoco",
    "format_report",
]

TIPPED_DEG = 30.0
"""A base tilted more than this (degrees) has tipped over; the evaluator reports the seed."""


@dataclass(frozen=True)
class MujocoRollout:
    """A batched MuJoCo closed-loop run: the kinematic-style record plus the physics extras."""

    rollout: Rollout
    """States, controls, noise, controller time and geometric clearance (MuJoCo states)."""
    contacts: torch.Tensor
    """[B, T] bool: a chassis–obstacle contact existed during control step k (latched)."""
    penetration: torch.Tensor
    """[B, T] deepest chassis–obstacle penetration in step k, metres (0 without contact)."""
    tilt: torch.Tensor
    """[B, T] tilt of the base after control step k, radians (0: upright; a sanity check)."""
    physics_s: float
    """Wall time spent in MuJoCo stepping for the whole batch, seconds (one core)."""
    substeps: int
    """MuJoCo steps per control period."""
    robot: RobotConfig
    """The robot's physical parameters."""


def simulate_mujoco(
    scenario: Scenario,
    policy: Policy,
    seeds: Sequence[int],
    robot: RobotConfig | None = None,
    steps: int | None = None,
    initial_state: Sequence[float] | None = None,
    progress: bool = False,
    on_step: Callable[[int, list[MujocoRobot]], None] | None = None,
) -> MujocoRollout:
    """Run ``policy`` on one MuJoCo robot per seed, in lock step.

    At step k: the policy sees the float32 states [B, 3] and k [B]; its controls (checked
    for shape and finiteness, clamped to the bounds, clamps counted) are held for Δ on each
    robot; then w_k of the seed (:func:`torchctrl.sim.draw_noise`) perturbs the base pose.

    Args:
        scenario: the task.
        policy: ``u[B, 2] = policy(state[B, 3] float32, k[B] int64)``.
        seeds: noise seeds, one robot each.
        robot: physical parameters (default :class:`RobotConfig`).
        steps: episode length T (default ``scenario.episode_steps``).
        initial_state: (x, y, θ) at rest (default the scenario's).
        progress: show a tqdm bar over the steps.
        on_step: called as ``on_step(k, robots)`` after every control step (e.g. rendering).

    Raises:
        SimulationError: the policy returned a wrong shape or a non-finite control.
    """
    seeds, steps = check_run(scenario, seeds, steps)
    robot = robot or RobotConfig()
    first = MujocoRobot(scenario, robot)
    robots = [first] + [first.clone() for _ in seeds[1:]]
    x0 = scenario.initial_state if initial_state is None else tuple(initial_state)
    for r in robots:
        r.reset(x0)
    batch = len(seeds)
    noise = torch.stack([draw_noise(scenario, s, steps) for s in seeds])
    noise_np = noise.numpy()
    states = torch.empty(batch, steps + 1, 3, dtype=torch.float64)
    states[:, 0] = torch.tensor(np.stack([r.state for r in robots]))
    controls = torch.empty(batch, steps, 2, dtype=torch.float64)
    contacts = torch.zeros(batch, steps, dtype=torch.bool)
    penetration = torch.zeros(batch, steps, dtype=torch.float64)
    tilt = torch.zeros(batch, steps, dtype=torch.float64)
    step_time = torch.empty(steps, dtype=torch.float64)
    low = torch.tensor(scenario.control_low, dtype=torch.float64)
    high = torch.tensor(scenario.control_high, dtype=torch.float64)
    clamped = 0
    physics = 0.0
    iterator: Any = range(steps)
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc="mujoco", unit="step", leave=False)
    with torch.no_grad():
        for k in iterator:
            u, step_time[k], n_clamped = call_policy(policy, states[:, k], k, seeds, low, high)
            clamped += n_clamped
            controls[:, k] = u
            u_np = u.numpy()
            start = time.perf_counter()
            for b, r in enumerate(robots):
                state, info = r.step(u_np[b], noise_np[b, k])
                states[b, k + 1] = torch.from_numpy(state)
                contacts[b, k] = info.contact
                penetration[b, k] = info.max_penetration
                tilt[b, k] = r.tilt
            physics += time.perf_counter() - start
            if on_step is not None:
                on_step(k, robots)
    rollout = Rollout(
        scenario=scenario,
        seeds=seeds,
        states=states,
        controls=controls,
        noise=noise,
        step_time_s=step_time,
        clamped=clamped,
    )
    return MujocoRollout(
        rollout=rollout,
        contacts=contacts,
        penetration=penetration,
        tilt=tilt,
        physics_s=physics,
        substeps=first.substeps,
        robot=robot,
    )


def summarize_mujoco(result: MujocoRollout, policy_name: str) -> dict[str, Any]:
    """:func:`torchctrl.metrics.summarize` of the MuJoCo states plus a ``mujoco`` section.

    ``plant`` is ``"mujoco"``. ``collisions`` is the geometric check on the MuJoCo states;
    ``mujoco.contact_collisions`` counts MuJoCo's chassis–obstacle contacts (steps, seeds with
    ≥ 1, per seed), ``mujoco.max_penetration_m`` the deepest one, and
    ``mujoco.physics_s_per_episode`` the MuJoCo stepping time of one episode,
    ``mujoco.max_tilt_deg`` the largest tilt of the base and ``mujoco.tipped_seeds`` the seeds
    whose base tilted past :data:`TIPPED_DEG` (their states are not a unicycle's any more).
    """
    record = summarize(result.rollout, policy_name)
    record["plant"] = "mujoco"
    per_seed = result.contacts.sum(dim=1)
    batch = result.rollout.batch_size
    record["mujoco"] = {
        "contact_collisions": {
            "steps": int(per_seed.sum()),
            "seeds": int((per_seed > 0).sum()),
            "seed_rate": float((per_seed > 0).double().mean()),
            "step_rate": float(result.contacts.double().mean()),
            "per_seed": per_seed.tolist(),
        },
        "max_penetration_m": float(result.penetration.max()),
        "max_tilt_deg": float(torch.rad2deg(result.tilt.max())),
        "tipped_seeds": [
            seed
            for seed, t in zip(
                result.rollout.seeds, result.tilt.max(dim=1).values.tolist(), strict=True
            )
            if math.degrees(t) > TIPPED_DEG
        ],
        "physics_s_per_episode": result.physics_s / batch,
        "substeps_per_control": result.substeps,
        "timestep_s": result.robot.timestep,
        "disturbance": "w_k = draw_noise(scenario, seed, T)[k] added to the base pose "
        "(x, y, yaw about world z) once per control period, after integrating u_k for Δ",
        "robot": asdict(result.robot),
    }
    return record


def kinematic_gap(
    mujoco_record: dict[str, Any], kinematic_record: dict[str, Any]
) -> dict[str, Any]:
    """MuJoCo − kinematic for each metric's err_trans and err_rot (means over the same seeds).

    Per metric and error: ``mujoco``, ``kinematic`` (means), ``abs`` (difference),
    ``rel`` (difference / kinematic mean) and ``per_seed_rel`` stats of the per-seed ratio − 1.
    Also the collision counts of both.
    """
    if mujoco_record["seeds"] != kinematic_record["seeds"]:
        raise ValueError("gap: the two records were run on different seeds")
    gap: dict[str, Any] = {}
    for metric in METRICS:
        gap[metric] = {}
        for err in ("err_trans", "err_rot"):
            mj = mujoco_record[metric][err]["mean"]
            kin = kinematic_record[metric][err]["mean"]
            mj_seed = np.asarray(mujoco_record[metric]["per_seed"][err], dtype=float)
            kin_seed = np.asarray(kinematic_record[metric]["per_seed"][err], dtype=float)
            gap[metric][err] = {
                "mujoco": mj,
                "kinematic": kin,
                "abs": mj - kin,
                "rel": (mj - kin) / kin if kin != 0 else float("nan"),
                "per_seed_rel": stats(mj_seed / np.where(kin_seed == 0, np.nan, kin_seed) - 1.0),
            }
    gap["collisions"] = {
        "mujoco_contact_seeds": mujoco_record["mujoco"]["contact_collisions"]["seeds"],
        "mujoco_geometric_seeds": mujoco_record["collisions"]["seeds"],
        "kinematic_geometric_seeds": kinematic_record["collisions"]["seeds"],
    }
    return gap


_MUST_MATCH = ("dt", "reference", "v_bounds", "w_bounds")


def check_scenario_matches(scenario: Scenario, trained_for: Scenario) -> list[str]:
    """Fail if the policy cannot be meant for ``scenario``; return the fields that differ.

    Δ, the reference and the control bounds must match (the policy stores the reference and
    steps it with Δ); other differences (obstacles, noise, plant, cost, ...) are returned.
    """
    a, b = scenario.to_dict(), trained_for.to_dict()
    bad = [key for key in _MUST_MATCH if a[key] != b[key]]
    if bad:
        raise ConfigError(
            f"scenario: {scenario.name!r} differs from the scenario the policy was trained for "
            f"({trained_for.name!r}) in {bad}; a policy tracks its own reference with its own Δ"
        )
    return sorted(key for key in a if key not in ("name",) and a[key] != b[key])


def resolve_scenario(spec: str | None, loaded: LoadedPolicy) -> Scenario:
    """``None``/``"policy"``: the scenario in the policy's meta.json; else a preset or file."""
    if spec is None or spec == "policy":
        return loaded.scenario
    return load_scenario(spec)


@dataclass(frozen=True)
class MujocoEvaluation:
    """The result of :func:`evaluate_mujoco`."""

    mujoco: dict[str, Any]
    """:func:`summarize_mujoco` record."""
    kinematic: dict[str, Any] | None
    """The kinematic evaluator's record for the same policy and seeds (None if skipped)."""
    gap: dict[str, Any] | None
    """:func:`kinematic_gap` (None if the kinematic run was skipped)."""
    mujoco_rollout: MujocoRollout
    """The MuJoCo run."""
    kinematic_rollout: Rollout | None
    """The kinematic run."""
    scenario: Scenario
    """The scenario evaluated."""
    scenario_differs: list[str] = field(default_factory=list)
    """Scenario fields that differ from the one the policy was trained for."""

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict: ``records`` (MuJoCo, kinematic), ``gap``, ``scenario_differs``."""
        records = [self.mujoco] + ([self.kinematic] if self.kinematic is not None else [])
        return {
            "records": records,
            "gap": self.gap,
            "scenario_differs_from_policy": self.scenario_differs,
        }


def evaluate_mujoco(
    policy_path: str | Path,
    seeds: Sequence[int],
    scenario: str | Scenario | None = None,
    robot: RobotConfig | None = None,
    kinematic: bool = True,
    progress: bool = False,
) -> MujocoEvaluation:
    """Load a policy file through the contract, run it in MuJoCo and (by default) kinematically.

    Args:
        policy_path: a TorchScript policy file with ``meta.json`` (``docs/policy.md``).
        seeds: noise seeds (common random numbers for both simulators).
        scenario: a Scenario, a preset name or file, or None/"policy" for the policy's own.
        robot: MuJoCo robot parameters.
        kinematic: also run :func:`torchctrl.evaluate.evaluate_policy` and compute the gap.
        progress: tqdm bar over the MuJoCo steps.
    """
    loaded = load_policy(policy_path)
    sc = scenario if isinstance(scenario, Scenario) else resolve_scenario(scenario, loaded)
    differs = check_scenario_matches(sc, loaded.scenario)
    name = f"{loaded.kind}:{Path(policy_path).stem}"
    result = simulate_mujoco(sc, loaded.module, seeds, robot=robot, progress=progress)
    record = summarize_mujoco(result, name)
    kin_record: dict[str, Any] | None = None
    kin_rollout: Rollout | None = None
    gap = None
    if kinematic:
        records, rollouts = evaluate_policy((name, loaded.module), [sc], list(seeds))
        kin_record, kin_rollout = records[0], rollouts[0]
        gap = kinematic_gap(record, kin_record)
    return MujocoEvaluation(
        mujoco=record,
        kinematic=kin_record,
        gap=gap,
        mujoco_rollout=result,
        kinematic_rollout=kin_rollout,
        scenario=sc,
        scenario_differs=differs,
    )


def format_report(evaluation: MujocoEvaluation) -> str:
    """The metrics table (rows ``<scenario>/mujoco`` and ``<scenario>/kin``), contacts, gap."""
    mj = evaluation.mujoco
    rows = [{**mj, "scenario": f"{mj['scenario']}/mujoco"}]
    if evaluation.kinematic is not None:
        kin = evaluation.kinematic
        rows.append({**kin, "scenario": f"{kin['scenario']}/kin"})
    lines = [format_table(rows)]
    contact = mj["mujoco"]["contact_collisions"]
    n = len(mj["seeds"])
    lines.append(
        f"MuJoCo contacts chassis–obstacle: {contact['seeds']}/{n} seeds, {contact['steps']} "
        f"control steps, deepest {mj['mujoco']['max_penetration_m'] * 100:.1f} cm; geometric "
        f"check on the MuJoCo states: {mj['collisions']['seeds']}/{n} seeds, "
        f"{mj['collisions']['steps']} states; largest tilt {mj['mujoco']['max_tilt_deg']:.1f}°"
    )
    lines.append(
        f"MuJoCo stepping: {mj['mujoco']['physics_s_per_episode']:.2f} s per {mj['steps']}-step "
        f"episode ({mj['mujoco']['substeps_per_control']} substeps of "
        f"{mj['mujoco']['timestep_s'] * 1e3:g} ms per control period)"
    )
    if mj["mujoco"]["tipped_seeds"]:
        lines.append(
            f"WARNING: the robot tipped over (tilt > {TIPPED_DEG:g}°) in seeds "
            f"{mj['mujoco']['tipped_seeds']}"
        )
    if evaluation.gap is not None:
        for metric in METRICS:
            parts = []
            for err in ("err_trans", "err_rot"):
                g = evaluation.gap[metric][err]
                parts.append(
                    f"{err} {g['mujoco']:.2f} vs {g['kinematic']:.2f} "
                    f"({g['abs']:+.2f}, {100 * g['rel']:+.1f} %)"
                )
            lines.append(f"gap MuJoCo − kinematic, {metric}: " + "; ".join(parts))
    if evaluation.scenario_differs:
        lines.append(
            "note: the scenario differs from the policy's training scenario in "
            + ", ".join(evaluation.scenario_differs)
        )
    return "\n".join(lines)
