"""The main job: GPI → CEC demonstrations → distillation → evaluation → report.

Stages (each skipped when its outputs are up to date, see :mod:`torchctrl.pipeline.stages`):

1. ``gpi``: solve the MDP and export ``checkpoints/gpi.pt`` (``torchctrl gpi`` with
   :data:`GPI_SETTINGS`).
2. ``demos``: CEC demonstrations for each training scenario, as ``torchctrl distill --collect``
   collects them (``torchctrl.cec.demos.generate_demos``).
3. ``distill``: behaviour cloning + DAgger, export ``checkpoints/mlp.pt`` and ``mlp.pt2``
   (``torchctrl distill``).
4. ``evaluate``: baseline, CEC, GPI and MLP on both scenarios in the batched kinematic
   simulator, the same seeds for all (common random numbers); the results go into each
   checkpoint's ``meta.json`` (``metrics.pipeline``) and trajectory figures are drawn.
5. ``mujoco``: the same four in MuJoCo on the first seeds of the training scenario (MuJoCo
   is the plant, so the scenarios' plant models do not apply), with the gap to the
   kinematic run on the same seeds.
6. ``report``: ``results/results.json``, ``results/report.md`` and the figures.

The training stages run the same code as their commands (their argument lists are the stage
configurations), so a stage's result equals running its command by hand. Everything logs
under one TensorBoard directory (``--logdir``, default ``runs/pipeline``).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from torchctrl.io import atomic_write_json, atomic_write_text, provenance
from torchctrl.pipeline.report import markdown_report
from torchctrl.pipeline.stages import Stage, StageResult, run_stages
from torchctrl.scenario import ConfigError, load_scenario

__all__ = ["PipelineConfig", "run_pipeline", "EVAL_SCENARIOS"]

EVAL_SCENARIOS = ("seed", "course2025")
"""Every method is evaluated on both scenarios."""

GPI_SETTINGS = ("--xy-range", "1.25", "--gamma", "0.9")
"""The shipped GPI policy's deviations from ``torchctrl gpi``'s defaults (the report's grid):
the same 29 × 29 × 20 × 100 nodes and 25 actions over position errors of ±1.25 m instead of
±3 m (cells of 0.089 m instead of 0.21 m; the closed loop stays within ±1.3 m), and γ = 0.9.
Measured on seeds 0–99, course2025, course metric: 84.3 / 67.2 vs 89.7 / 71.8 with the
defaults; the aligned metric improves too (54.7 vs 57.6 m)."""


@dataclass(frozen=True)
class PipelineConfig:
    """Options of ``torchctrl pipeline``."""

    scenario: str = "seed"
    """Scenario the policies are trained for (preset or file)."""
    quick: bool = False
    """A reduced run (small GPI grid, few demonstrations, few seeds) for CI: minutes."""
    seeds: int = 100
    """Kinematic evaluation: noise seeds first_seed … first_seed + seeds − 1."""
    mujoco_seeds: int = 10
    """MuJoCo evaluation: the first this many of those seeds."""
    first_seed: int = 0
    """First evaluation noise seed."""
    seed: int = 0
    """Training seed of every stage."""
    results: str = "results"
    """Where the report, the JSON record and the figures go."""
    checkpoints: str = "checkpoints"
    """Where gpi.pt, mlp.pt and mlp.pt2 go."""
    logdir: str = "runs/pipeline"
    """The one TensorBoard directory (each stage writes a run under it)."""
    force: tuple[str, ...] = field(default_factory=tuple)
    """Stages to redo even if up to date (``"all"`` for every stage)."""

    def __post_init__(self) -> None:
        if self.seeds < 1:
            raise ConfigError(f"seeds: must be ≥ 1, got {self.seeds}")
        if not 0 <= self.mujoco_seeds <= self.seeds:
            raise ConfigError(f"mujoco_seeds: must be in [0, seeds], got {self.mujoco_seeds}")
        load_scenario(self.scenario)  # fails early with the field named

    @property
    def eval_seeds(self) -> list[int]:
        return list(range(self.first_seed, self.first_seed + self.seeds))


def _cli(argv: Sequence[str]) -> None:
    from torchctrl.cli import main

    code = main([str(a) for a in argv])
    if code != 0:
        raise RuntimeError(f"'torchctrl {' '.join(map(str, argv))}' exited with {code}")


def _training_argv(config: PipelineConfig, paths: dict[str, Path]) -> dict[str, list[str]]:
    """The command lines of the training stages (their stage configurations)."""
    logdir = config.logdir
    gpi = [
        "gpi", "--scenario", config.scenario, "--out", paths["gpi"], "--logdir", logdir,
        "--run-name", "gpi", "--seed", config.seed, "--eval-seeds", config.seeds,
        *GPI_SETTINGS,
    ]  # fmt: skip
    distill = [
        "distill", *[paths[f"demos_{name}"] for name in EVAL_SCENARIOS],
        "--out", paths["mlp"], "--logdir", logdir, "--seed", config.seed,
        "--summary-seeds", config.seeds,
    ]  # fmt: skip
    if config.quick:
        gpi += ["--grid", "13,13,12", "--eval-seeds", "4", "--no-progress"]
        distill += [
            "--dagger-rounds", "1", "--dagger-seeds", "2", "--eval-seeds", "2",
            "--epochs", "15", "--summary-seeds", "3",
        ]  # fmt: skip
    return {key: [str(a) for a in argv] for key, argv in {"gpi": gpi, "distill": distill}.items()}


def _demo_configs(config: PipelineConfig) -> dict[str, Any]:
    """The demonstrations exactly as ``torchctrl distill --collect`` would collect them
    (same teacher CEC, episodes, steps and seeds), one file per training scenario."""
    from torchctrl.cec.demos import DemoConfig
    from torchctrl.distill.config import DistillConfig

    distill = DistillConfig()
    episodes, steps = (4, 40) if config.quick else (distill.demo_episodes, distill.demo_steps)
    return {
        name: DemoConfig(
            scenario=name,
            episodes=episodes,
            steps=steps,
            seed=distill.demo_seed + i,
            workers=distill.workers,
            cec=distill.teacher(),
        )
        for i, name in enumerate(EVAL_SCENARIOS)
    }


def _policies(paths: dict[str, Path]) -> list[tuple[str, str]]:
    """(method, spec) of the four compared methods; spec: 'baseline', 'cec' or a file."""
    return [
        ("baseline", "baseline"),
        ("cec", "cec"),
        ("gpi", str(paths["gpi"])),
        ("mlp", str(paths["mlp"])),
    ]


def _metrics_entry(records: Sequence[dict[str, Any]], seeds: Sequence[int]) -> dict[str, Any]:
    out: dict[str, Any] = {
        "simulator": "torchctrl.sim (kinematic, common random numbers)",
        "seeds": [seeds[0], seeds[-1]],
    }
    for rec in records:
        out[rec["scenario"]] = {
            metric: {err: rec[metric][err] for err in ("err_trans", "err_rot")}
            for metric in ("course", "aligned")
        }
        out[rec["scenario"]]["collision_seeds"] = rec["collisions"]["seeds"]
        out[rec["scenario"]]["latency_us"] = rec.get("latency_us")
    return out


def run_pipeline(config: PipelineConfig) -> list[StageResult]:
    """Run (or skip) every stage; returns the stage results. See the module docstring."""
    from torch.utils.tensorboard import SummaryWriter

    from torchctrl.cec import CECPolicy
    from torchctrl.evaluate import evaluate_policy, measure_latencies, resolve_policy
    from torchctrl.export import load_policy, policy_meta, save_policy, update_policy_metrics
    from torchctrl.plotting import plot_trajectories
    from torchctrl.policies import ProportionalPolicy

    results = Path(config.results)
    ckpt = Path(config.checkpoints)
    figures = results / "figures"
    data = results / "data"
    paths: dict[str, Path] = {
        "gpi": ckpt / "gpi.pt",
        "mlp": ckpt / "mlp.pt",
        "mlp_pt2": ckpt / "mlp.pt2",
        "baseline": data / "baseline.pt",
        "kinematic": data / "kinematic.json",
        "mujoco": data / "mujoco.json",
        "json": results / "results.json",
        "md": results / "report.md",
    }
    for name in EVAL_SCENARIOS:
        paths[f"demos_{name}"] = data / f"cec_demos_{name}.pt"
    argv = _training_argv(config, paths)
    scenarios = [load_scenario(name) for name in EVAL_SCENARIOS]
    seeds = config.eval_seeds
    mujoco_seeds = seeds[: config.mujoco_seeds]
    base_config = {"quick": config.quick, "scenario": config.scenario}

    def cec_policy(scenario: Any) -> CECPolicy:
        return CECPolicy(scenario, record=False)

    def run_gpi() -> dict[str, Any]:
        _cli(argv["gpi"])
        convergence = Path(config.logdir) / "gpi" / "convergence.png"
        if convergence.exists():
            figures.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(convergence, figures / "gpi_convergence.png")
        return {"metrics": load_policy(paths["gpi"]).meta["metrics"]}

    demo_configs = _demo_configs(config)

    def run_demos() -> dict[str, Any]:
        from torchctrl.cec.demos import generate_demos

        summaries = {}
        for name, demo_config in demo_configs.items():
            demos = generate_demos(demo_config, out=paths[f"demos_{name}"])
            summaries[name] = demos.summary
        return summaries

    def run_distill() -> dict[str, Any]:
        _cli(argv["distill"])
        return {"metrics": load_policy(paths["mlp"]).meta["metrics"]}

    def run_evaluate() -> dict[str, Any]:
        scenario = load_scenario(config.scenario)
        save_policy(
            ProportionalPolicy(scenario),
            paths["baseline"],
            policy_meta("baseline", scenario, {"k_v": 0.55, "k_w": 1.0}),
        )
        writer = SummaryWriter(str(Path(config.logdir) / "evaluate"))
        records: list[dict[str, Any]] = []
        files: dict[str, list[dict[str, Any]]] = {}  # policy file → its records
        timed: dict[str, tuple[Any, Any]] = {}  # "method/scenario" → (policy, rollout)
        timed_records: dict[str, dict[str, Any]] = {}
        for method, spec in _policies(paths):
            recs, rollouts = [], []
            for sc in scenarios:
                if spec == "cec":  # ~1 ms a call: timed on its own, on 60 calls
                    r, ro = evaluate_policy(("cec", cec_policy(sc)), [sc], seeds, latency_calls=60)
                else:
                    name, policy = resolve_policy(spec, sc)
                    r, ro = evaluate_policy((name, policy), [sc], seeds, latency_calls=0)
                    timed[f"{method}/{sc.name}"] = (policy, ro[0])
                    timed_records[f"{method}/{sc.name}"] = r[0]
                recs += r
                rollouts += ro
            for rec, rollout, sc in zip(recs, rollouts, scenarios, strict=True):
                rec["method"] = method
                path = figures / f"trajectories_{method}_{sc.name}.png"
                plot_trajectories(sc, rollout, path, title=f"{method} on {sc.name} (kinematic)")
                for metric in ("course", "aligned"):
                    for err in ("err_trans", "err_rot"):
                        writer.add_scalar(
                            f"eval/{sc.name}/{metric}_{err}/{method}", rec[metric][err]["mean"], 0
                        )
                writer.add_scalar(
                    f"eval/{sc.name}/collision_rate/{method}", rec["collisions"]["seed_rate"], 0
                )
            if spec.endswith(".pt"):
                files[spec] = recs
            records += recs
        # single-state latency of the file policies, interleaved (a load burst hits all alike)
        for key, latency in measure_latencies(timed).items():
            timed_records[key]["latency_us"] = latency
        for spec, recs in files.items():
            update_policy_metrics(spec, {"pipeline": _metrics_entry(recs, seeds)})
        writer.close()
        atomic_write_json(paths["kinematic"], records)
        return {}

    def run_mujoco() -> dict[str, Any]:
        from torchctrl.mujoco_sim.evaluate import (
            evaluate_mujoco,
            kinematic_gap,
            simulate_mujoco,
            summarize_mujoco,
        )

        records: list[dict[str, Any]] = []
        if not mujoco_seeds:
            atomic_write_json(paths["mujoco"], records)
            return {}
        files = {"baseline": paths["baseline"], "gpi": paths["gpi"], "mlp": paths["mlp"]}
        # MuJoCo is the plant here, so the scenarios' plant field does not matter: the
        # training scenario is evaluated, and the gap is to its kinematic plant.
        for method, _spec in _policies(paths):
            for sc in [load_scenario(config.scenario)]:
                if method == "cec":
                    result = simulate_mujoco(sc, cec_policy(sc), mujoco_seeds)
                    record = summarize_mujoco(result, "cec")
                    kin, _ = evaluate_policy(("cec", cec_policy(sc)), [sc], mujoco_seeds, 0)
                    record["gap"] = kinematic_gap(record, kin[0])
                else:
                    evaluation = evaluate_mujoco(files[method], mujoco_seeds, scenario=sc)
                    record = evaluation.mujoco
                    record["gap"] = evaluation.gap
                    plot_trajectories(
                        sc,
                        evaluation.mujoco_rollout.rollout,
                        figures / f"mujoco_{method}_{sc.name}.png",
                        title=f"{method} on {sc.name} (MuJoCo)",
                    )
                record["method"] = method
                records.append(record)
        atomic_write_json(paths["mujoco"], records)
        return {}

    def run_report() -> dict[str, Any]:
        kinematic = json.loads(paths["kinematic"].read_text())
        mujoco = json.loads(paths["mujoco"].read_text())
        meta = provenance()
        figure_names = sorted(p.relative_to(results).as_posix() for p in figures.glob("*.png"))
        atomic_write_json(
            paths["json"],
            {
                "config": asdict(config),
                "provenance": meta,
                "kinematic": kinematic,
                "mujoco": mujoco,
                "figures": figure_names,
            },
        )
        atomic_write_text(paths["md"], markdown_report(kinematic, mujoco, meta, figure_names))
        return {}

    eval_config = {**base_config, "seeds": seeds}
    stages = [
        Stage(
            "gpi",
            "GPI: solve the MDP, export gpi.pt",
            {"argv": argv["gpi"]},
            [paths["gpi"]],
            run_gpi,
        ),
        Stage(
            "demos",
            "CEC demonstrations",
            {name: c.to_dict() for name, c in demo_configs.items()},
            [paths[f"demos_{n}"] for n in EVAL_SCENARIOS],
            run_demos,
        ),
        Stage(
            "distill",
            "distil the CEC into an MLP (BC + DAgger), export mlp.pt/.pt2",
            {"argv": argv["distill"]},
            [paths["mlp"], paths["mlp_pt2"]],
            run_distill,
            depends_on=("demos",),
        ),
        Stage(
            "evaluate",
            f"evaluate baseline, CEC, GPI, MLP on {len(seeds)} seeds × 2 scenarios (kinematic)",
            eval_config,
            [paths["kinematic"], paths["baseline"]],
            run_evaluate,
            depends_on=("gpi", "distill"),
        ),
        Stage(
            "mujoco",
            f"evaluate the four in MuJoCo on {len(mujoco_seeds)} seeds",
            {**eval_config, "mujoco_seeds": mujoco_seeds},
            [paths["mujoco"]],
            run_mujoco,
            depends_on=("evaluate",),
        ),
        Stage(
            "report",
            "write results/report.md, results/results.json",
            {**base_config},
            [paths["json"], paths["md"]],
            run_report,
            depends_on=("evaluate", "mujoco"),
        ),
    ]
    torch.manual_seed(config.seed)
    return run_stages(stages, results / "stamps", force=config.force)
