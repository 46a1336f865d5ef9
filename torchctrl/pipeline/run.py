"""The main job on one scenario and its other-plant twin (``seed``'s is ``course2025``), in the
stages of :func:`build_stages` (cec in the background; gpi, demos, distill, imitate (GPI's
student, unless ``gpi_student`` is off), finetune, bound, evaluate, mujoco, report), each
skipped when up to date (:mod:`torchctrl.pipeline.stages`)."""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from torchctrl.bound import BoundConfig, compute_bound
from torchctrl.cec import CECConfig, CECPolicy
from torchctrl.cec.closed_loop import simulate_cec_scenarios
from torchctrl.cec.controller import cec_guide
from torchctrl.cec.demos import DemoConfig, generate_demos
from torchctrl.distill.config import DistillConfig
from torchctrl.distill.finetune import (
    FinetuneConfig,
    choose_start,
    finetune_and_export,
    kept_existing_message,
    start_note,
    validation_warning,
)
from torchctrl.distill.imitate import ImitationConfig, imitate_and_export
from torchctrl.distill.run import train_and_export
from torchctrl.evaluate import (
    evaluate_policy,
    kinematic_gap,
    measure_latencies,
    measure_latency,
    other_plant_twin,
    summarize_mujoco,
)
from torchctrl.export import load_policy, update_policy_metrics
from torchctrl.gpi.train import GpiConfig, train
from torchctrl.io import (
    atomic_write,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    plain_config,
    provenance,
)
from torchctrl.metrics import summarize
from torchctrl.parallel import ParallelConfig, parallel_map, torch_threads
from torchctrl.pipeline.config import (
    OutputDirs,
    PipelineConfig,
    output_dirs,
    slug,
)
from torchctrl.pipeline.report import markdown_report
from torchctrl.pipeline.stages import Stage, StageResult, read_stamp, run_stages
from torchctrl.robustness import DEFAULT_SCALES, noise_sweeps
from torchctrl.scenario import PRESETS, Scenario, load_scenario
from torchctrl.sim import Rollout, as_policy, first_rows

METHODS = ("baseline", "cec", "gpi", "mlp_distilled", "mlp")
"""The compared methods in table order: the course's baseline, the CEC, the policy files."""

CEC_LATENCY_CALLS = 60
"""Single-state CEC calls timed per scenario (fewer than for the file policies)."""

CEC_RUNS_FORMAT = "torchctrl-cec-runs/2"
"""The format tag of the cec stage's file of closed loops."""


@dataclass(frozen=True)
class ScenarioPair:
    """The training scenario and its other-plant twin, with the spec each stage loads them by."""

    training: Scenario  #: The scenario the policies are trained for.
    twin: Scenario  #: The same task under the other plant model.
    training_spec: str  #: How stages load ``training``: the pipeline's ``scenario`` option.
    twin_spec: str  #: How stages load ``twin``: a preset name, or a file the pipeline writes.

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
        training, twin = self.training, self.twin
        return {
            training.name: f"the training scenario, {training.plant} plant",
            twin.name: f"the training scenario `{training.name}` under the {twin.plant} plant, "
            "for robustness",
        }


def scenario_pair(spec: str, data_dir: Path) -> ScenarioPair:
    """The training scenario ``spec`` and its twin (not a preset: ``data_dir/scenario_*.json``)."""
    training = load_scenario(spec)
    twin = other_plant_twin(training)
    preset = PRESETS.get(twin.name) == twin
    twin_spec = twin.name if preset else str(data_dir / f"scenario_{slug(twin.name)}.json")
    return ScenarioPair(training, twin, spec, twin_spec)


def write_scenario_files(pair: ScenarioPair) -> None:
    """Write the twin's scenario file when it is not a preset (and differs from what is there)."""
    path = Path(pair.twin_spec)
    if pair.twin_spec not in PRESETS and not (path.is_file() and load_scenario(path) == pair.twin):
        pair.twin.to_file(path)


STAGE_THREADS = 1
"""torch threads of the evaluation stages, the same as each of their pool processes: a network's
floats depend on the thread count, so the records are the same, bit for bit, however the work is
split and whichever stages ran before in the process (on small batches one thread is as fast)."""


@dataclass(frozen=True)
class EvaluationPlan:
    """One evaluation stage: every method on some scenarios, the same noise seeds for all."""

    scenarios: tuple[Scenario, ...]  #: Each run under its own plant (kinematic) or in MuJoCo.
    seeds: tuple[int, ...]  #: Noise seeds (common random numbers).
    policy_files: Mapping[str, Path]  #: Method → its exported policy file.
    out: Path  #: The JSON file of records and figures.
    figures: Path  #: Directory of the trajectory figures.
    logdir: Path  #: TensorBoard run directory (kinematic evaluation only).

    def figure_path(self, method: str, scenario: Scenario, simulator: str) -> Path:
        prefix = "trajectories" if simulator == "kinematic" else simulator
        return self.figures / f"{prefix}_{method}_{slug(scenario.name)}.png"

    def figure_paths(self, simulator: str) -> list[Path]:
        """The trajectory figures the stage draws (none without seeds)."""
        methods = METHODS if self.seeds else ()
        return [self.figure_path(m, sc, simulator) for m in methods for sc in self.scenarios]

    def sweep_figures(self) -> list[Path]:
        """The kinematic stage's noise-sweep figures (:func:`torchctrl.robustness.noise_sweeps`)."""
        return [self.figures / f"noise_sweep_{sc.name}.png" for sc in self.scenarios if self.seeds]

    def to_dict(self) -> dict[str, Any]:
        return {
            "scenarios": {sc.name: sc.to_dict() for sc in self.scenarios},
            "seeds": list(self.seeds),
            "methods": list(METHODS),
            "noise_scales": list(DEFAULT_SCALES),
            "policy_files": {k: str(v) for k, v in self.policy_files.items()},
            "out": str(self.out),
            "figures": str(self.figures),
            "cec_latency_calls": CEC_LATENCY_CALLS,
        }


@dataclass(frozen=True)
class CECRunPlan:
    """The CEC's closed loops for both evaluation stages, run once (in the background, while the
    training stages run: the CEC is the evaluations' dearest method and needs no trained file)."""

    scenarios: tuple[Scenario, ...]  #: The kinematic evaluation's scenarios, each on its plant.
    seeds: tuple[int, ...]  #: The kinematic evaluation's seeds.
    mujoco_seeds: tuple[int, ...]  #: The MuJoCo evaluation's (a prefix of ``seeds``).
    mujoco_scenarios: tuple[str, ...]  #: Names of the MuJoCo evaluation's scenarios.
    out: Path  #: The file of rollouts (``torch.save``; only this pipeline reads it).
    #: Where the CEC's seeds run (not in the stamp: it does not change the results).
    parallel: ParallelConfig = field(default_factory=lambda: ParallelConfig(workers=1))

    def to_dict(self) -> dict[str, Any]:
        return {
            "scenarios": {sc.name: sc.to_dict() for sc in self.scenarios},
            "seeds": list(self.seeds),
            "mujoco_seeds": list(self.mujoco_seeds),
            "mujoco_scenarios": list(self.mujoco_scenarios),
            "cec": plain_config(CECConfig()),
            "out": str(self.out),
            "format": CEC_RUNS_FORMAT,
        }

    def __post_init__(self) -> None:
        unknown = set(self.mujoco_scenarios) - {sc.name for sc in self.scenarios}
        if unknown:
            raise ValueError(f"mujoco_scenarios: not among the scenarios: {sorted(unknown)}")


@dataclass(frozen=True)
class ReportPlan:
    """What the report stage reads and writes."""

    kinematic: Path  #: The kinematic evaluation's JSON.
    mujoco: Path  #: The MuJoCo evaluation's JSON.
    gpi_figure: Path  #: GPI's convergence figure.
    results: Path  #: The results directory (figure paths are relative to it).
    training: str  #: The training scenario's name.
    descriptions: Mapping[str, str]  #: Scenario name → its description.
    table_i_scenario: str | None  #: The scenario whose table gets Table I's column (or None).
    quick: bool  #: The run is a quick (reduced) one.
    config: Mapping[str, Any]  #: The pipeline configuration, recorded in ``results.json``.

    @property
    def json_out(self) -> Path:
        return self.results / "results.json"

    @property
    def md_out(self) -> Path:
        return self.results / "report.md"

    def to_dict(self) -> dict[str, Any]:
        """Every field, paths as strings."""
        return json.loads(json.dumps(dataclasses.asdict(self), default=str))


@dataclass(frozen=True)
class PipelinePlan:
    """Every stage's configuration object and output paths, resolved from a PipelineConfig."""

    config: PipelineConfig  #: What was asked for.
    pair: ScenarioPair  #: The training scenario and its twin.
    dirs: OutputDirs  #: Where the outputs go.
    gpi: GpiConfig  #: The GPI stage's configuration.
    demos: tuple[tuple[str, DemoConfig, Path], ...]  #: (scenario name, configuration, file).
    distill: DistillConfig  #: The distillation's configuration.
    finetune: FinetuneConfig  #: The closed-loop fine-tuning of the distilled MLP.
    imitation: ImitationConfig | None  #: GPI's student (None: ``gpi_student`` is off).
    bound: BoundConfig  #: The perfect-information bound (computed for both scenarios).
    kinematic: EvaluationPlan  #: The kinematic evaluation (both scenarios).
    mujoco: EvaluationPlan  #: The MuJoCo evaluation (the training scenario, the first seeds).
    report: ReportPlan  #: The report.
    cec: CECRunPlan  #: The CEC's closed loops, which both evaluations read.

    @property
    def mlp(self) -> Path:
        return self.dirs.checkpoints / "mlp.pt"

    @property
    def mlp_distilled(self) -> Path:
        return self.dirs.checkpoints / "mlp_distilled.pt"

    @property
    def mlp_gpi(self) -> Path:
        return self.dirs.checkpoints / "mlp_gpi.pt"

    @property
    def bound_out(self) -> Path:
        return self.dirs.data / "bound.json"


def build_plan(config: PipelineConfig) -> PipelinePlan:
    """Resolve ``config`` into the stages' configurations and paths (nothing is written)."""
    dirs = output_dirs(config, load_scenario(config.scenario))
    pair, ckpt = scenario_pair(config.scenario, dirs.data), dirs.checkpoints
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
    # as `torchctrl distill --collect` collects them: scenario i uses demo_seed + i
    sizes = dict(episodes=distill.demo_episodes, steps=distill.demo_steps, workers=distill.workers)
    sizes |= dict(backend=distill.backend, address=distill.address)
    demos = []
    for i, (sc, spec) in enumerate(zip(pair.scenarios, pair.specs, strict=True)):
        seed = distill.demo_seed + i
        demo = DemoConfig(scenario=spec, seed=seed, cec=distill.teacher(), **sizes)
        demos.append((sc.name, demo, dirs.data / f"cec_demos_{slug(sc.name)}.pt"))
    finetune = dataclasses.replace(
        config.finetune_settings(), scenario=pair.training_spec, seed=config.seed
    )
    imitation = None
    if config.gpi_student:
        imitation = dataclasses.replace(
            config.imitation_settings(),
            teacher=str(ckpt / "gpi.pt"),
            scenario=pair.training_spec,
            training=distill,
        )
    files = {name: ckpt / f"{name}.pt" for name in ("gpi", "mlp_distilled", "mlp")}
    data, figures, logdir = dirs.data, dirs.figures, dirs.logdir
    seeds = tuple(range(config.first_seed, config.first_seed + config.seed_count))
    kinematic = EvaluationPlan(
        pair.scenarios, seeds, files, data / "kinematic.json", figures, logdir / "evaluate"
    )
    mujoco_seeds = seeds[: config.mujoco_seed_count]
    mujoco = EvaluationPlan(
        (pair.training,), mujoco_seeds, files, data / "mujoco.json", figures, logdir / "mujoco"
    )
    table_i = next((sc.name for sc in pair.scenarios if sc == PRESETS["course2025"]), None)
    report = ReportPlan(
        kinematic=kinematic.out,
        mujoco=mujoco.out,
        gpi_figure=dirs.figures / "gpi_convergence.png",
        results=dirs.results,
        training=pair.training.name,
        descriptions=pair.descriptions(),
        table_i_scenario=None if config.quick else table_i,
        quick=config.quick,
        config={k: v for k, v in config.to_dict().items() if k not in ("force", "progress")},
    )
    bound = config.bound_settings()
    cec = CECRunPlan(
        pair.scenarios,
        seeds,
        mujoco_seeds,
        tuple(sc.name for sc in mujoco.scenarios),
        data / "cec_runs.pt",
        distill.parallel(),
    )
    return PipelinePlan(
        config, pair, dirs, gpi, tuple(demos), distill, finetune, imitation, bound, kinematic,
        mujoco, report, cec,
    )  # fmt: skip


def stage_gpi(plan: PipelinePlan) -> dict[str, Any]:
    """Solve, export and check GPI; copy its convergence figure into the results."""
    summary = train(plan.gpi)
    atomic_write_bytes(plan.report.gpi_figure, Path(summary["convergence_png"]).read_bytes())
    return {key: summary[key] for key in ("solve", "grid", "mode")}


def stage_demos(plan: PipelinePlan) -> dict[str, Any]:
    """Generate each demonstration file; returns their summaries by scenario name."""
    progress = plan.config.progress
    return {
        name: generate_demos(demo, out=path, progress=progress).summary
        for name, demo, path in plan.demos
    }


def stage_distill(plan: PipelinePlan) -> dict[str, Any]:
    """Distil the CEC into an MLP and export it; returns its description and metrics."""
    demos, out, progress = [p for _, _, p in plan.demos], plan.mlp_distilled, plan.config.progress
    # no closed-loop summary (summary_seeds=0): the evaluation stage compares MLP and CEC
    outcome = train_and_export(
        plan.distill, demos, out, plan.dirs.logdir, summary_seeds=0, progress=progress
    )
    return {key: getattr(outcome, key) for key in ("description", "train_s", "total_s", "metrics")}


def stage_imitate(plan: PipelinePlan) -> dict[str, Any]:
    """GPI's student: ``gpi.pt`` distilled into the MLP (``mlp_gpi.pt``, ``.pt2``, ``.state.pt``)."""
    assert plan.imitation is not None
    summary = imitate_and_export(plan.imitation, plan.mlp_gpi, progress=plan.config.progress)
    return {key: summary[key] for key in ("out", "samples", "seconds")}


def _starts(plan: PipelinePlan) -> list[Path]:
    """The fine-tuning's candidate starts: the CEC's student, then GPI's (if it is trained)."""
    starts = [_state_file(plan.mlp_distilled)]
    return starts + ([_state_file(plan.mlp_gpi)] if plan.imitation is not None else [])


def stage_finetune(plan: PipelinePlan) -> dict[str, Any]:
    """Fine-tune the student that ranks first on validation (:func:`choose_start` over
    :func:`_starts`) in closed loop, export the kept network. Without a ``threads`` setting it
    runs on one torch thread: on its small batches two threads are no faster, and the other
    core serves the background cec stage (the weights are the same, ``tests/test_finetune.py``)."""
    config = plan.finetune
    if config.threads is None:
        config = dataclasses.replace(config, threads=1)
    start, start_validations = choose_start(_starts(plan), config)
    summary = finetune_and_export(
        start,
        plan.mlp,
        config,
        logdir=plan.dirs.logdir / "finetune",
        checkpoint=plan.mlp.with_suffix(".ckpt"),
        progress=plan.config.progress,
    )
    if summary["warning"] is not None:  # no network passed, or a better mlp.pt was kept
        print(f"  finetune: warning: {summary['warning']}", file=sys.stderr)
    return {**summary, "start": str(start), "start_validations": start_validations}


def stage_bound(plan: PipelinePlan) -> dict[str, Any]:
    """The bound of both scenarios, written to ``plan.bound_out`` as {scenario name: result}."""
    pair = plan.pair
    results = {
        sc.name: compute_bound(dataclasses.replace(plan.bound, scenario=spec), sc).to_dict()
        for sc, spec in zip(pair.scenarios, pair.specs, strict=True)
    }
    atomic_write_json(plan.bound_out, results)
    costs = {name: (r["noise_free"], r["clairvoyant"]) for name, r in results.items()}
    return {
        name: {
            "noise_free": free["mean_stage_cost"],
            "clairvoyant": clair["mean_stage_cost"]["mean"],
        }
        for name, (free, clair) in costs.items()
    }


def stage_cec(plan: CECRunPlan) -> dict[str, Any]:
    """The default CEC on every (scenario, seed) of the kinematic evaluation, and in MuJoCo on the
    training scenario's first seeds, a task per seed (the rows are bit for bit those of separate
    runs); written to ``plan.out``."""
    from torchctrl.mujoco_sim.evaluate import simulate_mujoco_cec

    config = CECConfig()
    runs = simulate_cec_scenarios(plan.scenarios, config, plan.seeds, plan.parallel)
    kinematic = {sc.name: run[0] for sc, run in zip(plan.scenarios, runs, strict=True)}
    by_name = {sc.name: sc for sc in plan.scenarios}
    mujoco = {
        name: simulate_mujoco_cec(by_name[name], config, plan.mujoco_seeds, plan.parallel)
        for name in (plan.mujoco_scenarios if plan.mujoco_seeds else ())
    }
    guides = {sc.name: cec_guide(sc, config) for sc in plan.scenarios}  # solved above (cached)
    payload = {"format": CEC_RUNS_FORMAT, "kinematic": kinematic, "mujoco": mujoco}
    payload |= {"guides": guides, "provenance": provenance()}
    atomic_write(plan.out, lambda tmp: torch.save(payload, tmp))
    return {"kinematic_seeds": len(plan.seeds), "mujoco_seeds": len(plan.mujoco_seeds)}


def load_cec_runs(path: Path) -> dict[str, Any]:
    """The cec stage's file: ``kinematic`` and ``mujoco``, each {scenario name: its Rollout /
    MujocoRollout}, and ``guides`` {scenario name: the CEC's guide, or None} (absent from files
    written before it). It holds pickled objects, so only the pipeline's own file is read."""
    payload = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(payload, dict) or payload.get("format") != CEC_RUNS_FORMAT:
        raise ValueError(f"{path}: not a {CEC_RUNS_FORMAT} file")
    return payload


def _cec_mujoco_run(runs: dict[str, Any], name: str, seeds: Sequence[int], path: Path) -> Any:
    """The cec stage's MuJoCo run of scenario ``name``, checked to be on ``seeds``."""
    result = runs["mujoco"].get(name)
    if result is None or tuple(result.rollout.seeds) != tuple(seeds):
        raise ValueError(f"{path}: no MuJoCo CEC run of scenario {name} on seeds {list(seeds)}")
    return result


def _policy(
    method: str,
    files: Mapping[str, Path],
    scenario: Scenario,
    guides: Mapping[str, Any] | None = None,
) -> tuple[str, Any]:
    """(display name, policy) of ``method`` for ``scenario`` (the files' from their files; the
    CEC with the cec stage's guide of the scenario where ``guides`` has it, else solved here)."""
    if method == "cec":
        guide = None if guides is None else guides.get(scenario.name)  # None: solved here
        return "cec", CECPolicy(scenario, record=False, guide=guide)
    named = as_policy("baseline" if method == "baseline" else str(files[method]), scenario)
    return named.name, named.policy


def _figure(
    plan: EvaluationPlan, scenario: Scenario, rollout: Any, method: str, simulator: str
) -> dict[str, str]:
    """Draw a trajectory figure; returns its path (relative to the results) and caption."""
    from torchctrl.plotting import plot_trajectories

    path = plan.figure_path(method, scenario, simulator)
    title = f"{method} on scenario {scenario.name} ({simulator})"
    plot_trajectories(scenario, rollout, path, title=title)
    seeds = rollout.seeds
    plant = f", {scenario.plant} plant" if simulator == "kinematic" else ""
    caption = (
        f"{method} on scenario `{scenario.name}` ({simulator}{plant}; "
        f"the first {min(5, len(seeds))} of seeds {seeds[0]}–{seeds[-1]})"
    )
    return {"path": path.relative_to(plan.figures.parent).as_posix(), "caption": caption}


def _means(record: Mapping[str, Any]) -> dict[str, Any]:
    """{course, aligned} × {err_trans, err_rot} of a record."""
    return {m: {e: record[m][e] for e in ("err_trans", "err_rot")} for m in ("course", "aligned")}


def _log_record(writer: Any, record: Mapping[str, Any], method: str) -> None:
    """The record's means and collision rate as TensorBoard scalars under eval/<scenario>/."""
    scalars = {f"{m}_{e}": v["mean"] for m, errs in _means(record).items() for e, v in errs.items()}
    if "mean_stage_cost" in record:
        scalars["mean_stage_cost"] = record["mean_stage_cost"]["mean"]
    scalars["collision_rate"] = record["collisions"]["seed_rate"]
    for name, value in scalars.items():
        writer.add_scalar(f"eval/{record['scenario']}/{name}/{method}", value, 0)


def _metrics_entry(records: Sequence[Mapping[str, Any]], seeds: Sequence[int]) -> dict[str, Any]:
    """What a policy file's ``meta.json`` records of the pipeline's kinematic evaluation."""
    out: dict[str, Any] = {
        "simulator": "torchctrl.sim (kinematic, common random numbers)",
        "seeds": [seeds[0], seeds[-1]],
    }
    for rec in records:
        entry = _means(rec)
        if "mean_stage_cost" in rec:
            entry["mean_stage_cost"] = rec["mean_stage_cost"]
        entry["collision_seeds"] = rec["collisions"]["seeds"]
        entry["latency_us"] = rec.get("latency_us")
        out[rec["scenario"]] = entry
    return out


@torch_threads(STAGE_THREADS)
def stage_evaluate(plan: EvaluationPlan, cec_runs: Path, workers: int = 1) -> dict[str, Any]:
    """Every method on every scenario in the kinematic simulator with interleaved single-state
    latencies, into the policy files' ``metrics.pipeline``; and the noise sweeps, a scenario a
    task on ``workers`` local processes (1: here). The CEC's closed loops are the
    cec stage's (``cec_runs``). On one torch thread, as those processes (:data:`STAGE_THREADS`)."""
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(plan.logdir))
    records: list[dict[str, Any]] = []
    figures: list[dict[str, str]] = []
    timed: dict[str, tuple[Any, Any]] = {}  # "method/scenario" → (policy, rollout)
    by_key: dict[str, dict[str, Any]] = {}
    runs = load_cec_runs(cec_runs)
    cec_rollouts: dict[str, Rollout] = runs["kinematic"]  # the cec stage's
    guides = runs.get("guides", {})
    for method in METHODS:
        for sc in plan.scenarios:
            name, policy = _policy(method, plan.policy_files, sc, guides)
            if method == "cec":
                rollout = cec_rollouts[sc.name]
                rec = summarize(rollout, name)
                rec["latency_us"] = measure_latency(policy, rollout, calls=CEC_LATENCY_CALLS)
            else:
                (rec,), (rollout,) = evaluate_policy((name, policy), [sc], plan.seeds, 0)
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
    sweep = {"baseline": "baseline", **{m: str(p) for m, p in plan.policy_files.items()}}
    sweeps = []
    if plan.seeds:
        root = plan.figures.parent
        local = ParallelConfig(workers=workers)
        sweeps = noise_sweeps(
            sweep, plan.scenarios, plan.seeds, plan.figures, relative_to=root, parallel=local
        )
    atomic_write_json(plan.out, {"records": records, "figures": figures, "sweeps": sweeps})
    return {"records": len(records)}


def _mujoco_method_worker(
    args: tuple[dict[str, Any], dict[str, Path], tuple[int, ...]],
) -> Callable[[str], tuple[str, Any, dict[str, Any]]]:
    """A process's runner of one method (not the CEC) on one scenario: (display name, its MuJoCo
    run, its kinematic record) on the seeds, each method's whole batch in one task."""
    from torchctrl.mujoco_sim.evaluate import simulate_mujoco

    scenario, files, seeds = Scenario.from_dict(args[0]), args[1], args[2]

    def run(method: str) -> tuple[str, Any, dict[str, Any]]:
        name, policy = _policy(method, files, scenario)
        result = simulate_mujoco(scenario, policy, seeds)
        (kin,), _ = evaluate_policy((name, policy), [scenario], seeds, 0)
        return name, result, kin

    return run


@torch_threads(STAGE_THREADS)
def stage_mujoco(plan: EvaluationPlan, cec_runs: Path, workers: int = 1) -> dict[str, Any]:
    """Every method in MuJoCo on the scenarios, with the gap to the kinematic simulator; the
    CEC's runs (MuJoCo, and the kinematic ones on the same first seeds) are the cec stage's. The
    other methods run a method a task on ``workers`` local processes (1: here), and
    on one torch thread here too (:data:`STAGE_THREADS`)."""
    records: list[dict[str, Any]] = []
    figures: list[dict[str, str]] = []
    runs = load_cec_runs(cec_runs) if plan.seeds else {}
    local = ParallelConfig(workers=workers)
    others = [m for m in METHODS if m != "cec"]
    for sc in plan.scenarios if plan.seeds else ():
        args = (sc.to_dict(), dict(plan.policy_files), tuple(plan.seeds))
        done = dict(
            zip(others, parallel_map(_mujoco_method_worker, args, others, local), strict=True)
        )
        for method in METHODS:
            if method == "cec":
                name, result = "cec", _cec_mujoco_run(runs, sc.name, plan.seeds, cec_runs)
                kin = summarize(first_rows(runs["kinematic"][sc.name], len(plan.seeds)), name)
            else:
                name, result, kin = done[method]
            record = summarize_mujoco(result, name)
            record["gap"] = kinematic_gap(record, kin)
            record["method"] = method
            figures.append(_figure(plan, sc, result.rollout, method, "mujoco"))
            records.append(record)
    atomic_write_json(plan.out, {"records": records, "figures": figures})
    return {"records": len(records)}


def stage_report(plan: PipelinePlan) -> dict[str, Any]:
    """``results.json`` and ``report.md`` from the evaluations' and the bound stage's JSON files."""
    report = plan.report
    bounds = json.loads(plan.bound_out.read_text())
    kinematic = json.loads(report.kinematic.read_text())
    mujoco = json.loads(report.mujoco.read_text())
    gpi_figure = {
        "path": report.gpi_figure.relative_to(report.results).as_posix(),
        "caption": f"GPI convergence on scenario `{report.training}`",
    }
    figures = [gpi_figure, *kinematic["figures"], *mujoco["figures"]]
    meta = provenance()
    tuning = load_policy(plan.mlp).meta.get("training", {}).get("finetune")
    warning = validation_warning(tuning, f"`{plan.mlp.name}`") if tuning else None
    finetuned = (read_stamp(plan.dirs.stamps / "finetune.json") or {}).get("summary", {})
    kept = kept_existing_message(finetuned, f"`{plan.mlp.name}`")
    warnings = [w for w in (warning, kept) if w is not None]
    start = start_note(finetuned, f"`{plan.mlp.name}`") if not kept else None
    notes = [start] if start is not None else []
    record = {
        "config": dict(report.config),
        "quick": report.quick,
        "training_scenario": report.training,
        "scenarios": dict(report.descriptions),
        "provenance": meta,
        "kinematic": kinematic["records"],
        "mujoco": mujoco["records"],
        "figures": figures,
        "bounds": dict(bounds) if bounds else None,
        "noise_sweeps": kinematic.get("sweeps", []),
        "warnings": warnings,
        "notes": notes,
    }
    atomic_write_json(report.json_out, record)
    options = dict(scenarios=report.descriptions, quick=report.quick, bounds=bounds)
    options.update(warnings=warnings, notes=notes)
    options.update(table_i_scenario=report.table_i_scenario, sweeps=kinematic.get("sweeps", ()))
    text = markdown_report(kinematic["records"], mujoco["records"], meta, figures, **options)
    atomic_write_text(report.md_out, text)
    return {"report": str(report.md_out)}


def _state_file(policy_file: Path) -> Path:
    """The ``.state.pt`` beside a policy file (``mlp.pt`` → ``mlp.state.pt``)."""
    return policy_file.with_name(policy_file.stem + ".state.pt")


def _exports(policy_file: Path) -> list[Path]:
    """An exported policy's files: the TorchScript ``.pt``, the ``.pt2`` and the ``.state.pt``."""
    return [policy_file, policy_file.with_suffix(".pt2"), _state_file(policy_file)]


def build_stages(plan: PipelinePlan) -> list[Stage]:
    """The stages of ``plan`` in order (ten; nine without GPI's student): their configurations
    (stamp keys), outputs, work. The first, cec, runs in the background while gpi … bound run."""
    pair, scenarios = plan.pair, plan.pair.to_dict()
    kin, mj, report = plan.kinematic, plan.mujoco, plan.report
    both = f"{pair.training.name} and {pair.twin.name}"
    gpi_key = {k: v for k, v in plan.gpi.to_dict().items() if k != "progress"}
    where = ("backend", "address")  # where the work runs does not change its results
    distilled = {k: v for k, v in plan.distill.to_dict().items() if k not in where}
    distill_key = {"distill": distilled, "summary_seeds": plan.config.seed_count}
    distill_key.update(out=str(plan.mlp), scenarios=scenarios)
    starts = [str(path) for path in _starts(plan)]
    # ``window`` and ``safety`` came later; at their defaults the key stays the old one
    later = (("window", None), ("safety", "margin"), ("keep_better", True))
    tuned = {k: v for k, v in plan.finetune.to_dict().items() if (k, v) not in later}
    finetune_key = {"finetune": tuned, "start": starts[0], "scenarios": scenarios}
    if len(starts) > 1:  # one start: the key of the runs before GPI's student
        finetune_key["starts"] = starts
    imitate = []
    if plan.imitation is not None:
        imitate = [
            Stage(
                "imitate",
                "distil GPI into the MLP (BC + DAgger labelled by gpi.pt), export mlp_gpi.pt/.pt2",
                {"imitation": plan.imitation.to_dict(), "scenarios": scenarios},
                _exports(plan.mlp_gpi),
                functools.partial(stage_imitate, plan),
                depends_on=("gpi",),
            )
        ]
    return [
        Stage(
            "cec",
            f"the CEC on {len(plan.cec.seeds)} seeds × {both} and in MuJoCo, for the evaluations",
            plan.cec.to_dict(),
            [plan.cec.out],
            functools.partial(stage_cec, plan.cec),
            # on Ray the cluster runs the seeds; a second driver process would start its own Ray
            background=plan.cec.parallel.backend == "local",
        ),
        Stage(
            "gpi",
            f"GPI on {pair.training.name}: solve the MDP, export gpi.pt",
            {"gpi": gpi_key, "scenarios": scenarios},
            [Path(plan.gpi.out), plan.gpi.checkpoint_path, report.gpi_figure],
            functools.partial(stage_gpi, plan),
        ),
        Stage(
            "demos",
            f"CEC demonstrations on {both}",
            {"demos": {name: d.to_dict() for name, d, _ in plan.demos}, "scenarios": scenarios},
            [path for _, _, path in plan.demos],
            functools.partial(stage_demos, plan),
        ),
        Stage(
            "distill",
            "distil the CEC into an MLP (BC + DAgger), export mlp_distilled.pt/.pt2",
            distill_key,
            _exports(plan.mlp_distilled),
            functools.partial(stage_distill, plan),
            depends_on=("demos",),
        ),
        *imitate,
        Stage(
            "finetune",
            "fine-tune the MLP in closed loop (validated on held-out seeds), export mlp.pt/.pt2",
            finetune_key,
            # not the .state.pt: a run that keeps the better mlp.pt already there writes nothing
            _exports(plan.mlp)[:2],
            functools.partial(stage_finetune, plan),
            depends_on=("distill", "imitate") if imitate else ("distill",),
        ),
        Stage(
            "bound",
            f"the perfect-information bound on {both}",
            {"bound": dataclasses.asdict(plan.bound), "scenarios": scenarios},
            [plan.bound_out],
            functools.partial(stage_bound, plan),
        ),
        Stage(
            "evaluate",
            f"baseline, CEC, GPI, MLP on {len(kin.seeds)} seeds × {both} (kinematic)",
            kin.to_dict(),
            [kin.out, *kin.figure_paths("kinematic"), *kin.sweep_figures()],
            functools.partial(stage_evaluate, kin, plan.cec.out, plan.distill.workers),
            depends_on=("cec", "gpi", "distill", "finetune"),
            amends=list(kin.policy_files.values()),
        ),
        Stage(
            "mujoco",
            f"the four in MuJoCo on {len(mj.seeds)} seeds × {pair.training.name}",
            mj.to_dict(),
            [mj.out, *mj.figure_paths("mujoco")],
            functools.partial(stage_mujoco, mj, plan.cec.out, plan.distill.workers),
            depends_on=("cec", "evaluate"),
        ),
        Stage(
            "report",
            f"write {report.md_out} and {report.json_out}",
            report.to_dict(),
            [report.json_out, report.md_out],
            functools.partial(stage_report, plan),
            depends_on=("gpi", "bound", "evaluate", "mujoco"),
        ),
    ]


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
