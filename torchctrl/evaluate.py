"""Scoring on top of the closed loop: :func:`evaluate_policy` (kinematic, with latencies) and
:func:`evaluate_mujoco` (MuJoCo and the gap to the kinematic plant, :func:`kinematic_gap`)."""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from torchctrl.metrics import METRICS, format_table, stats, summarize, timing_stats
from torchctrl.model import other_plant
from torchctrl.parallel import torch_threads
from torchctrl.scenario import PRESETS, Scenario, load_scenario
from torchctrl.sim import BUILTIN_POLICIES, Policy, Rollout, as_policy, simulate

if TYPE_CHECKING:
    from torchctrl.mujoco_sim.evaluate import MujocoRollout
    from torchctrl.mujoco_sim.mjcf import RobotConfig


def other_plant_twin(scenario: Scenario) -> Scenario:
    """The task under the other plant model: the preset it equals (``seed`` ↔ ``course2025``), else
    named ``<name>-<plant>``."""
    plant = other_plant(scenario.plant)
    twin = dataclasses.replace(scenario, plant=plant)
    for name, shipped in PRESETS.items():
        if dataclasses.replace(twin, name=name) == shipped:
            return shipped
    return dataclasses.replace(twin, name=f"{scenario.name}-{plant}")


def scenarios_from_arg(spec: str, training: Scenario | None = None) -> list[Scenario]:
    """``"auto"`` → [``training``, its :func:`other_plant_twin`] (for ``seed``: seed, course2025);
    ``"both"`` → [seed, course2025]; else a comma list of presets or scenario files."""
    if spec == "auto":
        if training is None:
            raise ValueError("scenarios_from_arg: 'auto' needs the training scenario")
        return [training, other_plant_twin(training)]
    if spec == "both":
        return [load_scenario("seed"), load_scenario("course2025")]
    return [load_scenario(part.strip()) for part in spec.split(",") if part.strip()]


def time_interleaved(
    candidates: Mapping[str, tuple[Callable[..., Any], Sequence[tuple[torch.Tensor, ...]]]],
    calls: int,
    rounds: int = 10,
    warmup: int = 100,
) -> dict[str, list[float]]:
    """Seconds of each of ``calls`` calls of each name → (function, argument tuples), in ``rounds``
    interleaved blocks (a load burst hits all alike) after ``warmup`` calls, under no_grad."""
    samples: dict[str, list[float]] = {name: [] for name in candidates}
    position = dict.fromkeys(candidates, 0)
    per_round = max(1, calls // rounds)
    with torch.no_grad():
        for fn, inputs in candidates.values():
            for i in range(warmup):
                fn(*inputs[i % len(inputs)])
        for _ in range(rounds):
            for name, (fn, inputs) in candidates.items():
                out, first, count = samples[name], position[name], len(inputs)
                clock = time.perf_counter
                for j in range(per_round):
                    args = inputs[(first + j) % count]
                    start = clock()
                    fn(*args)
                    out.append(clock() - start)
                position[name] = first + per_round
    return samples


def measure_latencies(
    items: Mapping[str, tuple[Policy, Rollout]],
    calls: int = 1000,
    rounds: int = 10,
    warmup: int = 100,
    threads: int = 1,
) -> dict[str, dict[str, float]]:
    """Single-state call latency in µs (median, p95, max, ``threads``) of each name → (policy,
    rollout), on the rollout's first-seed states [1, 3] float32 and k [1] in step order, timed by
    :func:`time_interleaved` with ``threads`` torch threads."""
    candidates = {}
    for name, (policy, rollout) in items.items():
        states = rollout.states[0, :-1].to(torch.float32)
        steps = range(states.shape[0])
        candidates[name] = (policy, [(states[k : k + 1], torch.tensor([k])) for k in steps])
    with torch_threads(threads):
        samples = time_interleaved(candidates, calls, rounds=rounds, warmup=warmup)
    return {
        name: {**timing_stats(v, 1e6), "threads": float(threads)} for name, v in samples.items()
    }


def measure_latency(
    policy: Policy, rollout: Rollout, calls: int = 1000, warmup: int = 100, threads: int = 1
) -> dict[str, float]:
    """:func:`measure_latencies` of one policy, in one block."""
    return measure_latencies(
        {"policy": (policy, rollout)}, calls=calls, rounds=1, warmup=warmup, threads=threads
    )["policy"]


def evaluate_policy(
    spec: Any,
    scenarios: Sequence[Scenario],
    seeds: Sequence[int],
    latency_calls: int = 1000,
    progress: bool = False,
) -> tuple[list[dict[str, Any]], list[Rollout]]:
    """(records, rollouts) of ``spec`` (:func:`torchctrl.sim.as_policy`, per scenario) on each
    scenario's kinematic plant, same seeds; ``latency_us`` unless ``latency_calls`` is 0;
    ``progress``: a bar over each scenario's steps."""
    records, rollouts = [], []
    for scenario in scenarios:
        named = as_policy(spec, scenario)
        label = f"eval {scenario.name}" if progress else None
        rollout = simulate(scenario, named.policy, seeds, progress=label)
        record = summarize(rollout, named.name)
        if latency_calls > 0:
            record["latency_us"] = measure_latency(named.policy, rollout, calls=latency_calls)
        records.append(record)
        rollouts.append(rollout)
    return records, rollouts


def print_records(records: Sequence[dict[str, Any]], as_json: bool = False) -> None:
    """Print records as the results table (or as JSON)."""
    print(json.dumps(list(records), indent=2) if as_json else format_table(records))


def summarize_mujoco(result: MujocoRollout, policy_name: str) -> dict[str, Any]:
    """:func:`torchctrl.metrics.summarize` of the MuJoCo states plus a ``mujoco`` section: contact
    counts, deepest penetration, largest tilt, seeds tipped past ``TIPPED_DEG``, stepping time."""
    from torchctrl.mujoco_sim.evaluate import TIPPED_DEG

    record = summarize(result.rollout, policy_name)
    record["plant"] = "mujoco"
    per_seed = result.contacts.sum(dim=1)
    tilts = zip(result.rollout.seeds, result.tilt.max(dim=1).values.tolist(), strict=True)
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
        "tipped_seeds": [seed for seed, t in tilts if math.degrees(t) > TIPPED_DEG],
        "physics_s_per_episode": result.physics_s / result.rollout.batch_size,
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
    """MuJoCo − kinematic per metric and error (err_trans, err_rot) on the same seeds: the
    means ``mujoco``, ``kinematic``, ``abs`` = difference, ``rel`` = difference / kinematic,
    ``per_seed_rel`` = stats of the per-seed ratio − 1; and the collision counts of both."""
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


@dataclass(frozen=True)
class MujocoEvaluation:
    """The result of :func:`evaluate_mujoco`."""

    mujoco: dict[str, Any]  # the :func:`summarize_mujoco` record
    kinematic: dict[str, Any] | None  # the kinematic one, same policy and seeds (None: skipped)
    gap: dict[str, Any] | None  # :func:`kinematic_gap` (None: skipped)
    mujoco_rollout: MujocoRollout
    kinematic_rollout: Rollout | None
    scenario: Scenario
    scenario_differs: list[str] = field(default_factory=list)  # fields unlike the policy's own

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict: ``records`` (MuJoCo, kinematic), ``gap``, ``scenario_differs``."""
        records = [self.mujoco] + ([self.kinematic] if self.kinematic is not None else [])
        return {
            "records": records,
            "gap": self.gap,
            "scenario_differs_from_policy": self.scenario_differs,
        }


def evaluate_mujoco(
    policy: Any,
    seeds: Sequence[int],
    scenario: str | Scenario | None = None,
    robot: RobotConfig | None = None,
    kinematic: bool = True,
    progress: bool = False,
) -> MujocoEvaluation:
    """Run ``policy`` (anything :func:`torchctrl.sim.as_policy` takes) in MuJoCo and, with
    ``kinematic``, in the kinematic plant on the same seeds; score both and their gap.
    ``scenario``: a Scenario, preset or file, or None/"policy" for the policy's own (ValueError if
    none; ConfigError if Δ, reference or bounds differ from it)."""
    from torchctrl.export import load_policy
    from torchctrl.mujoco_sim.evaluate import check_scenario_matches, simulate_mujoco

    sc = None
    if isinstance(scenario, Scenario):
        sc = scenario
    elif scenario is not None and scenario != "policy":
        sc = load_scenario(scenario)
    elif isinstance(policy, (str, Path)) and str(policy) not in BUILTIN_POLICIES:
        policy = load_policy(policy)  # its meta.json gives the scenario
    named = as_policy(policy, sc)
    if sc is None:
        if named.trained_for is None:
            raise ValueError(f"scenario: {named.name!r} carries no scenario of its own; give one")
        sc = named.trained_for
    differs = [] if named.trained_for is None else check_scenario_matches(sc, named.trained_for)
    result = simulate_mujoco(sc, named.policy, seeds, robot=robot, progress=progress)
    record = summarize_mujoco(result, named.name)
    if not kinematic:
        return MujocoEvaluation(record, None, None, result, None, sc, differs)
    (kin_record,), (kin_rollout,) = evaluate_policy(named, [sc], list(seeds))
    gap = kinematic_gap(record, kin_record)
    return MujocoEvaluation(record, kin_record, gap, result, kin_rollout, sc, differs)


def format_mujoco_report(evaluation: MujocoEvaluation) -> str:
    """The metrics table (rows ``<scenario>/mujoco`` and ``<scenario>/kin``), contacts, gap."""
    from torchctrl.mujoco_sim.evaluate import TIPPED_DEG

    mj, kin = evaluation.mujoco, evaluation.kinematic
    rows = [{**mj, "scenario": f"{mj['scenario']}/mujoco"}]
    rows += [] if kin is None else [{**kin, "scenario": f"{kin['scenario']}/kin"}]
    physics, contact, n = mj["mujoco"], mj["mujoco"]["contact_collisions"], len(mj["seeds"])
    lines = [
        format_table(rows),
        f"MuJoCo contacts chassis–obstacle: {contact['seeds']}/{n} seeds, {contact['steps']} "
        f"control steps, deepest {physics['max_penetration_m'] * 100:.1f} cm; geometric "
        f"check on the MuJoCo states: {mj['collisions']['seeds']}/{n} seeds, "
        f"{mj['collisions']['steps']} states; largest tilt {physics['max_tilt_deg']:.1f}°",
        f"MuJoCo stepping: {physics['physics_s_per_episode']:.2f} s per {mj['steps']}-step "
        f"episode ({physics['substeps_per_control']} substeps of "
        f"{physics['timestep_s'] * 1e3:g} ms per control period)",
    ]
    if physics["tipped_seeds"]:
        lines.append(
            f"WARNING: the robot tipped over (tilt > {TIPPED_DEG:g}°) in seeds "
            f"{physics['tipped_seeds']}"
        )
    for metric in METRICS if evaluation.gap is not None else ():
        parts = [
            f"{err} {g['mujoco']:.2f} vs {g['kinematic']:.2f} "
            f"({g['abs']:+.2f}, {100 * g['rel']:+.1f} %)"
            for err, g in evaluation.gap[metric].items()
        ]
        lines.append(f"gap MuJoCo − kinematic, {metric}: " + "; ".join(parts))
    if evaluation.scenario_differs:
        lines.append(
            "note: the scenario differs from the policy's training scenario in "
            + ", ".join(evaluation.scenario_differs)
        )
    return "\n".join(lines)
