"""The main job: GPI → CEC demonstrations → distillation → evaluation → report, on one scenario.

Every stage trains and evaluates on :attr:`PipelineConfig.scenario` (the *training* scenario)
and on its twin under the other plant model (:func:`~torchctrl.pipeline.config.other_plant_twin`,
the robustness column; for ``seed`` that is ``course2025``, the report's Table I setting).

Stages (each skipped when up to date, see :mod:`torchctrl.pipeline.stages`), each a
module-level function that takes configuration objects and returns a JSON-ready summary:

1. ``gpi`` (:func:`stage_gpi`): solve the MDP of the training scenario and export ``gpi.pt``
   (:func:`torchctrl.gpi.train.train`).
2. ``demos`` (:func:`stage_demos`): CEC demonstrations on the training scenario's plant and on
   its twin's (:func:`torchctrl.cec.demos.generate_demos`).
3. ``distill`` (:func:`stage_distill`): behaviour cloning + DAgger on both plants, export
   ``mlp_distilled.pt`` and ``.pt2`` (:func:`torchctrl.distill.run.train_and_export`).
4. ``finetune`` (:func:`stage_finetune`): closed-loop fine-tuning of that network through the
   differentiable simulator, kept only where no held-out validation seed collides; export
   ``mlp.pt`` and ``mlp.pt2`` (:func:`torchctrl.distill.finetune.finetune_and_export`).
5. ``bound`` (:func:`stage_bound`): the noise-free optimum and the perfect-information lower
   bound of both scenarios (:func:`torchctrl.bound.compute_bound`).
6. ``evaluate`` (:func:`stage_evaluate`): baseline, CEC, GPI and both MLPs on both scenarios in the
   batched kinematic simulator, the same seeds for all (common random numbers); the results
   go into each policy file's ``meta.json`` (``metrics.pipeline``), and trajectory figures
   are drawn.
7. ``mujoco`` (:func:`stage_mujoco`): the same five in MuJoCo on the first seeds of the
   training scenario (MuJoCo is the plant, so the plant model does not apply), with the gap to
   the kinematic run on the same seeds.
8. ``report`` (:func:`stage_report`): ``results.json``, ``report.md``
   (:mod:`torchctrl.pipeline.report`).

Everything logs under one TensorBoard directory; where the outputs go is
:func:`~torchctrl.pipeline.config.output_dirs`.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torchctrl.bound import BoundConfig
from torchctrl.cec.demos import DemoConfig
from torchctrl.distill.config import DistillConfig
from torchctrl.distill.finetune import FinetuneConfig
from torchctrl.gpi.train import GpiConfig
from torchctrl.io import atomic_write_bytes, atomic_write_json, atomic_write_text, provenance
from torchctrl.pipeline.config import (
    OutputDirs,
    PipelineConfig,
    other_plant_twin,
    output_dirs,
    slug,
)
from torchctrl.pipeline.stages import Stage, StageResult, run_stages
from torchctrl.scenario import PRESETS, Scenario, load_scenario

__all__ = [
    "PipelineConfig",
    "ScenarioPair",
    "EvaluationPlan",
    "ReportPlan",
    "PipelinePlan",
    "METHODS",
    "build_plan",
    "build_stages",
    "run_pipeline",
    "stage_gpi",
    "stage_demos",
    "stage_distill",
    "stage_finetune",
    "stage_bound",
    "stage_evaluate",
    "stage_mujoco",
    "stage_report",
]

METHODS = ("baseline", "cec", "gpi", "mlp_distilled", "mlp")
"""The compared methods, in table order: the course's proportional baseline, the CEC, and
the trained policy files: GPI, the distilled MLP (the ablation) and the fine-tuned MLP (the
shipped ``mlp.pt``)."""

CEC_LATENCY_CALLS = 60
"""Single-state CEC calls timed per scenario (a solve takes about a millisecond, so fewer
calls than for the file policies)."""


@dataclass(frozen=True)
class ScenarioPair:
    """The training scenario and its twin under the other plant model, with the spec (preset
    name or file) each stage loads them by."""

    training: Scenario
    """The scenario the policies are trained for."""
    twin: Scenario
    """The same task under the other plant model."""
    training_spec: str
    """How stages load ``training``: the pipeline's ``scenario`` option."""
    twin_spec: str
    """How stages load ``twin``: a preset name, or a file the pipeline writes."""

    @property
    def scenarios(self) -> tuple[Scenario, Scenario]:
        return (self.training, self.twin)

    @property
    def specs(self) -> tuple[str, str]:
        return (self.training_spec, self.twin_spec)

    def to_dict(self) -> dict[str, Any]:
        """Both scenarios in full, so that an edited scenario file makes the stages stale."""
        return {sc.name: sc.to_dict() for sc in self.scenarios}

    def descriptions(self) -> dict[str, str]:
        """Scenario name → what it is, for the report's captions."""
        return {
            self.training.name: f"the training scenario, {self.training.plant} plant",
            self.twin.name: (
                f"the training scenario `{self.training.name}` under the {self.twin.plant} "
                "plant, for robustness"
            ),
        }


def scenario_pair(spec: str, data_dir: Path) -> ScenarioPair:
    """The training scenario ``spec`` and its other-plant twin; a twin that is not a preset
    is loaded from ``data_dir/scenario_<name>.json`` (written by :func:`write_scenario_files`)."""
    training = load_scenario(spec)
    twin = other_plant_twin(training)
    if PRESETS.get(twin.name) == twin:
        twin_spec = twin.name
    else:
        twin_spec = str(data_dir / f"scenario_{slug(twin.name)}.json")
    return ScenarioPair(training, twin, spec, twin_spec)


def write_scenario_files(pair: ScenarioPair) -> None:
    """Write the twin's scenario file when it is not a preset (and differs from what is there)."""
    if pair.twin_spec in PRESETS:
        return
    path = Path(pair.twin_spec)
    if path.is_file() and load_scenario(path) == pair.twin:
        return
    pair.twin.to_file(path)


@dataclass(frozen=True)
class EvaluationPlan:
    """One evaluation stage: every method on some scenarios, the same noise seeds for all."""

    scenarios: tuple[Scenario, ...]
    """The scenarios, each run under its own plant (kinematic) or in MuJoCo."""
    seeds: tuple[int, ...]
    """Noise seeds (common random numbers)."""
    policy_files: Mapping[str, Path]
    """Method → its exported policy file (``gpi``, ``mlp``)."""
    out: Path
    """The JSON file of records and figures."""
    figures: Path
    """Directory of the trajectory figures."""
    logdir: Path
    """TensorBoard run directory (kinematic evaluation only)."""

    def figure_path(self, method: str, scenario: Scenario, simulator: str) -> Path:
        prefix = "trajectories" if simulator == "kinematic" else simulator
        return self.figures / f"{prefix}_{method}_{slug(scenario.name)}.png"

    def to_dict(self) -> dict[str, Any]:
        return {
            "scenarios": {sc.name: sc.to_dict() for sc in self.scenarios},
            "seeds": list(self.seeds),
            "methods": list(METHODS),
            "policy_files": {k: str(v) for k, v in self.policy_files.items()},
            "out": str(self.out),
            "figures": str(self.figures),
            "cec_latency_calls": CEC_LATENCY_CALLS,
        }


@dataclass(frozen=True)
class ReportPlan:
    """What the report stage reads and writes."""

    kinematic: Path
    """The kinematic evaluation's JSON."""
    mujoco: Path
    """The MuJoCo evaluation's JSON."""
    gpi_figure: Path
    """GPI's convergence figure."""
    results: Path
    """The results directory (figure paths are relative to it)."""
    training: str
    """The training scenario's name."""
    descriptions: Mapping[str, str]
    """Scenario name → its description."""
    table_i_scenario: str | None
    """The scenario whose table gets the report's Table I column (None: none)."""
    quick: bool
    """The run is a quick (reduced) one."""
    config: Mapping[str, Any]
    """The pipeline configuration, recorded in ``results.json``."""

    @property
    def json_out(self) -> Path:
        return self.results / "results.json"

    @property
    def md_out(self) -> Path:
        return self.results / "report.md"

    def to_dict(self) -> dict[str, Any]:
        return {
            **{k: str(getattr(self, k)) for k in ("kinematic", "mujoco", "gpi_figure", "results")},
            "training": self.training,
            "descriptions": dict(self.descriptions),
            "table_i_scenario": self.table_i_scenario,
            "quick": self.quick,
            "config": dict(self.config),
        }


@dataclass(frozen=True)
class PipelinePlan:
    """Every stage's configuration object and output paths, resolved from a PipelineConfig."""

    config: PipelineConfig
    """What was asked for."""
    pair: ScenarioPair
    """The training scenario and its twin."""
    dirs: OutputDirs
    """Where the outputs go."""
    gpi: GpiConfig
    """The GPI stage's configuration."""
    demos: tuple[tuple[str, DemoConfig, Path], ...]
    """(scenario name, configuration, output file) of each demonstration file."""
    distill: DistillConfig
    """The distillation's configuration."""
    finetune: FinetuneConfig
    """The closed-loop fine-tuning of the distilled MLP."""
    bound: BoundConfig
    """The perfect-information bound (computed for both scenarios)."""
    kinematic: EvaluationPlan
    """The kinematic evaluation (both scenarios)."""
    mujoco: EvaluationPlan
    """The MuJoCo evaluation (the training scenario, the first seeds)."""
    report: ReportPlan
    """The report."""

    @property
    def mlp(self) -> Path:
        return self.dirs.checkpoints / "mlp.pt"

    @property
    def mlp_distilled(self) -> Path:
        return self.dirs.checkpoints / "mlp_distilled.pt"

    @property
    def bound_out(self) -> Path:
        return self.dirs.data / "bound.json"

    @property
    def gpi_figure(self) -> Path:
        return self.dirs.figures / "gpi_convergence.png"


def _demo_configs(
    distill: DistillConfig, pair: ScenarioPair, data: Path
) -> tuple[tuple[str, DemoConfig, Path], ...]:
    """The demonstrations as ``torchctrl distill --collect`` collects them (same teacher CEC,
    episodes, steps and seeds: scenario i uses demo_seed + i), one file per plant."""
    return tuple(
        (
            sc.name,
            DemoConfig(
                scenario=spec,
                episodes=distill.demo_episodes,
                steps=distill.demo_steps,
                seed=distill.demo_seed + i,
                workers=distill.workers,
                cec=distill.teacher(),
            ),
            data / f"cec_demos_{slug(sc.name)}.pt",
        )
        for i, (sc, spec) in enumerate(zip(pair.scenarios, pair.specs, strict=True))
    )


def build_plan(config: PipelineConfig) -> PipelinePlan:
    """Resolve ``config`` into the stages' configurations and paths (nothing is written)."""
    training = load_scenario(config.scenario)
    dirs = output_dirs(config, training)
    pair = scenario_pair(config.scenario, dirs.data)
    ckpt = dirs.checkpoints
    gpi = dataclasses.replace(
        config.gpi_settings(),
        scenario=pair.training_spec,
        out=str(ckpt / "gpi.pt"),
        checkpoint=str(ckpt / "gpi.state.pt"),
        logdir=str(dirs.logdir),
        run_name="gpi",
        seed=config.seed,
        seeds=config.seed_count,
        first_seed=config.first_seed,
        eval_scenarios=",".join(pair.specs),
        progress=config.progress,
    )
    distill = dataclasses.replace(config.distill_settings(), scenarios=pair.specs, seed=config.seed)
    files = {
        "gpi": ckpt / "gpi.pt",
        "mlp_distilled": ckpt / "mlp_distilled.pt",
        "mlp": ckpt / "mlp.pt",
    }
    finetune = dataclasses.replace(
        config.finetune_settings(), scenario=pair.training_spec, seed=config.seed
    )
    seeds = tuple(config.eval_seeds)
    kinematic = EvaluationPlan(
        scenarios=pair.scenarios,
        seeds=seeds,
        policy_files=files,
        out=dirs.data / "kinematic.json",
        figures=dirs.figures,
        logdir=dirs.logdir / "evaluate",
    )
    mujoco = EvaluationPlan(
        scenarios=(pair.training,),
        seeds=seeds[: config.mujoco_seed_count],
        policy_files=files,
        out=dirs.data / "mujoco.json",
        figures=dirs.figures,
        logdir=dirs.logdir / "mujoco",
    )
    table_i = next((sc.name for sc in pair.scenarios if sc == PRESETS["course2025"]), None)
    recorded = {k: v for k, v in config.to_dict().items() if k not in ("force", "progress")}
    report = ReportPlan(
        kinematic=kinematic.out,
        mujoco=mujoco.out,
        gpi_figure=dirs.figures / "gpi_convergence.png",
        results=dirs.results,
        training=pair.training.name,
        descriptions=pair.descriptions(),
        table_i_scenario=None if config.quick else table_i,
        quick=config.quick,
        config=recorded,
    )
    demos = _demo_configs(distill, pair, dirs.data)
    bound = config.bound_settings()
    return PipelinePlan(
        config, pair, dirs, gpi, demos, distill, finetune, bound, kinematic, mujoco, report
    )


# ------------------------------------------------------------------------------- the stages
def stage_gpi(config: GpiConfig, figure: Path) -> dict[str, Any]:
    """Solve, export and check GPI (:func:`torchctrl.gpi.train.train`); copy its convergence
    figure to ``figure``. Returns the solve summary."""
    from torchctrl.gpi.train import train

    summary = train(config)
    atomic_write_bytes(figure, Path(summary["convergence_png"]).read_bytes())
    return {key: summary[key] for key in ("solve", "grid", "mode")}


def stage_demos(
    jobs: Sequence[tuple[str, DemoConfig, Path]], progress: bool = True
) -> dict[str, Any]:
    """Generate each demonstration file; returns their summaries by scenario name."""
    from torchctrl.cec.demos import generate_demos

    return {
        name: generate_demos(demo, out=path, progress=progress).summary for name, demo, path in jobs
    }


def stage_distill(
    config: DistillConfig,
    demos: Sequence[Path],
    out: Path,
    logdir: Path,
    summary_seeds: int,
    progress: bool = True,
) -> dict[str, Any]:
    """Distil the CEC into an MLP and export it
    (:func:`torchctrl.distill.run.train_and_export`); returns its description and metrics."""
    from torchctrl.distill.run import train_and_export

    outcome = train_and_export(
        config, demos, out, logdir, summary_seeds=summary_seeds, progress=progress
    )
    return {
        "description": outcome.description,
        "train_s": outcome.train_s,
        "total_s": outcome.total_s,
        "metrics": outcome.metrics,
    }


def stage_finetune(
    config: FinetuneConfig, start: Path, out: Path, logdir: Path, progress: bool = True
) -> dict[str, Any]:
    """Fine-tune the distilled network (its ``.state.pt``) in closed loop and export the kept
    one (:func:`torchctrl.distill.finetune.finetune_and_export`)."""
    from torchctrl.distill.finetune import finetune_and_export

    return finetune_and_export(
        start, out, config, logdir=logdir, checkpoint=out.with_suffix(".ckpt"), progress=progress
    )


def stage_bound(config: BoundConfig, pair: ScenarioPair, out: Path) -> dict[str, Any]:
    """The noise-free optimum and the perfect-information bound of both scenarios
    (:func:`torchctrl.bound.compute_bound`), written to ``out`` as {scenario name: result}."""
    from torchctrl.bound import compute_bound

    results = {
        sc.name: compute_bound(dataclasses.replace(config, scenario=spec), sc).to_dict()
        for sc, spec in zip(pair.scenarios, pair.specs, strict=True)
    }
    atomic_write_json(out, results)
    return {
        name: {
            "noise_free": r["noise_free"]["mean_stage_cost"],
            "clairvoyant": r["clairvoyant"]["mean_stage_cost"]["mean"],
        }
        for name, r in results.items()
    }


def _policy(method: str, files: Mapping[str, Path], scenario: Scenario) -> tuple[str, Any]:
    """(display name, policy) of a method on a scenario: the baseline and the CEC are built
    for it, the trained policies are loaded from their files."""
    from torchctrl.cec import CECPolicy
    from torchctrl.evaluate import resolve_policy

    if method == "cec":
        return "cec", CECPolicy(scenario, record=False)
    return resolve_policy("baseline" if method == "baseline" else str(files[method]), scenario)


def _figure(
    plan: EvaluationPlan, scenario: Scenario, rollout: Any, method: str, simulator: str
) -> dict[str, str]:
    """Draw a trajectory figure; returns its path (relative to the results) and caption."""
    from torchctrl.plotting import plot_trajectories

    path = plan.figure_path(method, scenario, simulator)
    title = f"{method} on scenario {scenario.name} ({simulator})"
    plot_trajectories(scenario, rollout, path, title=title)
    seeds = rollout.seeds
    caption = (
        f"{method} on scenario `{scenario.name}` ({simulator}, {scenario.plant} plant"
        if simulator == "kinematic"
        else f"{method} on scenario `{scenario.name}` ({simulator}"
    ) + f"; the first {min(5, len(seeds))} of seeds {seeds[0]}–{seeds[-1]})"
    return {"path": path.relative_to(plan.figures.parent).as_posix(), "caption": caption}


def _log_record(writer: Any, record: Mapping[str, Any], method: str) -> None:
    """The record's means and collision rate as TensorBoard scalars under eval/<scenario>/."""
    prefix = f"eval/{record['scenario']}"
    for metric in ("course", "aligned"):
        for err in ("err_trans", "err_rot"):
            writer.add_scalar(f"{prefix}/{metric}_{err}/{method}", record[metric][err]["mean"], 0)
    if "mean_stage_cost" in record:
        writer.add_scalar(
            f"{prefix}/mean_stage_cost/{method}", record["mean_stage_cost"]["mean"], 0
        )
    writer.add_scalar(f"{prefix}/collision_rate/{method}", record["collisions"]["seed_rate"], 0)


def _metrics_entry(records: Sequence[Mapping[str, Any]], seeds: Sequence[int]) -> dict[str, Any]:
    """What a policy file's ``meta.json`` records of the pipeline's kinematic evaluation."""
    out: dict[str, Any] = {
        "simulator": "torchctrl.sim (kinematic, common random numbers)",
        "seeds": [seeds[0], seeds[-1]],
    }
    for rec in records:
        entry: dict[str, Any] = {
            metric: {err: rec[metric][err] for err in ("err_trans", "err_rot")}
            for metric in ("course", "aligned")
        }
        if "mean_stage_cost" in rec:
            entry["mean_stage_cost"] = rec["mean_stage_cost"]
        entry["collision_seeds"] = rec["collisions"]["seeds"]
        entry["latency_us"] = rec.get("latency_us")
        out[rec["scenario"]] = entry
    return out


def stage_evaluate(plan: EvaluationPlan) -> dict[str, Any]:
    """Every method on every scenario of ``plan`` in the kinematic simulator; single-state
    latencies (the file policies and the baseline timed in interleaved rounds, so a load
    burst hits all alike); the results go into the policy files' ``metrics.pipeline``."""
    from torch.utils.tensorboard import SummaryWriter

    from torchctrl.evaluate import evaluate_policy, measure_latencies
    from torchctrl.export import update_policy_metrics

    writer = SummaryWriter(str(plan.logdir))
    records: list[dict[str, Any]] = []
    figures: list[dict[str, str]] = []
    timed: dict[str, tuple[Any, Any]] = {}  # "method/scenario" → (policy, rollout)
    by_key: dict[str, dict[str, Any]] = {}
    for method in METHODS:
        for sc in plan.scenarios:
            name, policy = _policy(method, plan.policy_files, sc)
            calls = CEC_LATENCY_CALLS if method == "cec" else 0
            (rec,), (rollout,) = evaluate_policy((name, policy), [sc], plan.seeds, calls)
            rec["method"] = method
            if method != "cec":
                timed[f"{method}/{sc.name}"] = (policy, rollout)
                by_key[f"{method}/{sc.name}"] = rec
            figures.append(_figure(plan, sc, rollout, method, "kinematic"))
            _log_record(writer, rec, method)
            records.append(rec)
    for key, latency in measure_latencies(timed).items():
        by_key[key]["latency_us"] = latency
    for method, path in plan.policy_files.items():
        mine = [r for r in records if r["method"] == method]
        update_policy_metrics(path, {"pipeline": _metrics_entry(mine, plan.seeds)})
    writer.close()
    atomic_write_json(plan.out, {"records": records, "figures": figures})
    return {"records": len(records)}


def stage_mujoco(plan: EvaluationPlan) -> dict[str, Any]:
    """Every method in MuJoCo on the scenarios of ``plan`` (MuJoCo is the plant), with the
    gap to the kinematic simulator on the same seeds."""
    from torchctrl.evaluate import evaluate_policy, kinematic_gap, summarize_mujoco
    from torchctrl.mujoco_sim.evaluate import simulate_mujoco

    records: list[dict[str, Any]] = []
    figures: list[dict[str, str]] = []
    for method in METHODS if plan.seeds else ():
        for sc in plan.scenarios:
            name, policy = _policy(method, plan.policy_files, sc)
            result = simulate_mujoco(sc, policy, plan.seeds)
            record = summarize_mujoco(result, name)
            _, policy = _policy(method, plan.policy_files, sc)  # a fresh CEC: no warm start
            (kin,), _ = evaluate_policy((name, policy), [sc], plan.seeds, 0)
            record["gap"] = kinematic_gap(record, kin)
            record["method"] = method
            figures.append(_figure(plan, sc, result.rollout, method, "mujoco"))
            records.append(record)
    atomic_write_json(plan.out, {"records": records, "figures": figures})
    return {"records": len(records)}


def stage_report(plan: ReportPlan, bound_file: Path | None = None) -> dict[str, Any]:
    """``results.json`` and ``report.md`` from the evaluations' JSON files.

    ``bound_file``: the bound stage's JSON (scenario name → a ``torchctrl bound`` result);
    each policy's mean stage cost is then also given as a ratio to its clairvoyant mean.
    """
    import json

    bounds = json.loads(bound_file.read_text()) if bound_file is not None else None
    from torchctrl.pipeline.report import markdown_report

    kinematic = json.loads(plan.kinematic.read_text())
    mujoco = json.loads(plan.mujoco.read_text())
    figures = [
        {
            "path": plan.gpi_figure.relative_to(plan.results).as_posix(),
            "caption": f"GPI convergence on scenario `{plan.training}`",
        },
        *kinematic["figures"],
        *mujoco["figures"],
    ]
    meta = provenance()
    record = {
        "config": dict(plan.config),
        "quick": plan.quick,
        "training_scenario": plan.training,
        "scenarios": dict(plan.descriptions),
        "provenance": meta,
        "kinematic": kinematic["records"],
        "mujoco": mujoco["records"],
        "figures": figures,
        "bounds": dict(bounds) if bounds else None,
    }
    atomic_write_json(plan.json_out, record)
    text = markdown_report(
        kinematic["records"],
        mujoco["records"],
        meta,
        figures,
        scenarios=plan.descriptions,
        quick=plan.quick,
        table_i_scenario=plan.table_i_scenario,
        bounds=bounds,
    )
    atomic_write_text(plan.md_out, text)
    return {"report": str(plan.md_out)}


# ---------------------------------------------------------------------------- the pipeline
def _figure_paths(plan: EvaluationPlan, simulator: str) -> list[Path]:
    """The trajectory figures an evaluation stage draws (none without seeds)."""
    methods = METHODS if plan.seeds else ()
    return [plan.figure_path(m, sc, simulator) for m in methods for sc in plan.scenarios]


def _training_stages(plan: PipelinePlan) -> list[Stage]:
    """gpi, demos, distill: their configurations (stamp keys), outputs and work."""
    pair, scenarios, progress = plan.pair, plan.pair.to_dict(), plan.config.progress
    gpi_key = {k: v for k, v in plan.gpi.to_dict().items() if k != "progress"}
    gpi_outputs = [Path(plan.gpi.out), plan.gpi.checkpoint_path, plan.gpi_figure]
    demo_files = [path for _, _, path in plan.demos]
    distill_key = {
        "distill": plan.distill.to_dict(),
        "summary_seeds": plan.config.seed_count,
        "out": str(plan.mlp),
        "scenarios": scenarios,
    }
    distilled = plan.mlp_distilled
    distill_outputs = [distilled, distilled.with_suffix(".pt2"), _state_file(distilled)]
    # the evaluation stage compares the MLP with the CEC on the evaluation seeds
    distill = functools.partial(
        stage_distill, plan.distill, demo_files, distilled, plan.dirs.logdir, 0, progress
    )
    finetune_key = {
        "finetune": plan.finetune.to_dict(),
        "start": str(_state_file(distilled)),
        "scenarios": scenarios,
    }
    finetune_outputs = [plan.mlp, plan.mlp.with_suffix(".pt2"), _state_file(plan.mlp)]
    finetune = functools.partial(
        stage_finetune,
        plan.finetune,
        _state_file(distilled),
        plan.mlp,
        plan.dirs.logdir / "finetune",
        progress,
    )
    return [
        Stage(
            "gpi",
            f"GPI on {pair.training.name}: solve the MDP, export gpi.pt",
            {"gpi": gpi_key, "scenarios": scenarios},
            gpi_outputs,
            functools.partial(stage_gpi, plan.gpi, plan.gpi_figure),
        ),
        Stage(
            "demos",
            f"CEC demonstrations on {pair.training.name} and {pair.twin.name}",
            {"demos": {name: d.to_dict() for name, d, _ in plan.demos}, "scenarios": scenarios},
            demo_files,
            functools.partial(stage_demos, plan.demos, progress),
        ),
        Stage(
            "distill",
            "distil the CEC into an MLP (BC + DAgger), export mlp_distilled.pt/.pt2",
            distill_key,
            distill_outputs,
            distill,
            depends_on=("demos",),
        ),
        Stage(
            "finetune",
            "fine-tune the MLP in closed loop (validated on held-out seeds), export mlp.pt/.pt2",
            finetune_key,
            finetune_outputs,
            finetune,
            depends_on=("distill",),
        ),
        Stage(
            "bound",
            f"the perfect-information bound on {pair.training.name} and {pair.twin.name}",
            {"bound": dataclasses.asdict(plan.bound), "scenarios": scenarios},
            [plan.bound_out],
            functools.partial(stage_bound, plan.bound, pair, plan.bound_out),
        ),
    ]


def _state_file(policy_file: Path) -> Path:
    """The ``.state.pt`` beside a policy file (``mlp.pt`` → ``mlp.state.pt``)."""
    return policy_file.with_name(policy_file.stem + ".state.pt")


def _evaluation_stages(plan: PipelinePlan) -> list[Stage]:
    """evaluate, mujoco, report: their configurations (stamp keys), outputs and work."""
    kin, mj, report = plan.kinematic, plan.mujoco, plan.report
    names = " and ".join(sc.name for sc in kin.scenarios)
    return [
        Stage(
            "evaluate",
            f"baseline, CEC, GPI, MLP on {len(kin.seeds)} seeds × {names} (kinematic)",
            kin.to_dict(),
            [kin.out, *_figure_paths(kin, "kinematic")],
            functools.partial(stage_evaluate, kin),
            depends_on=("gpi", "distill", "finetune"),
            amends=list(kin.policy_files.values()),
        ),
        Stage(
            "mujoco",
            f"the four in MuJoCo on {len(mj.seeds)} seeds × {plan.pair.training.name}",
            mj.to_dict(),
            [mj.out, *_figure_paths(mj, "mujoco")],
            functools.partial(stage_mujoco, mj),
            depends_on=("evaluate",),
        ),
        Stage(
            "report",
            f"write {report.md_out} and {report.json_out}",
            report.to_dict(),
            [report.json_out, report.md_out],
            functools.partial(stage_report, report, plan.bound_out),
            depends_on=("gpi", "bound", "evaluate", "mujoco"),
        ),
    ]


def build_stages(plan: PipelinePlan) -> list[Stage]:
    """The eight stages of ``plan``, in order."""
    return _training_stages(plan) + _evaluation_stages(plan)


def run_pipeline(
    config: PipelineConfig, announce: Callable[[str], None] = print
) -> list[StageResult]:
    """Run (or skip) every stage; returns the stage results. See the module docstring."""
    plan = build_plan(config)
    dirs = plan.dirs
    kind = "quick (reduced) run" if config.quick else "full run"
    announce(
        f"torchctrl pipeline, {kind} on scenario {plan.pair.training.name} and "
        f"{plan.pair.twin.name}: checkpoints → {dirs.checkpoints}, results → {dirs.results}, "
        f"TensorBoard → {dirs.logdir}"
    )
    write_scenario_files(plan.pair)
    return run_stages(build_stages(plan), dirs.stamps, force=config.force, announce=announce)
