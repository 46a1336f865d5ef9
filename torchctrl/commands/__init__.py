"""The subcommands of :mod:`torchctrl.cli`, one frozen dataclass each (fields: the flags, field
docstrings: their help; ``run()`` calls the library), the shared options as base classes."""

from __future__ import annotations

import json
import math
import os
import sys
import time
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import torch
import tyro
from tqdm import tqdm

from torchctrl.bound import BoundConfig, compute_bound, format_bound_table
from torchctrl.cec import CECConfig
from torchctrl.cec.closed_loop import simulate_cec
from torchctrl.cec.demos import DemoConfig, generate_demos
from torchctrl.distill.config import DistillConfig
from torchctrl.distill.family import FamilyConfig, export_family, train_family
from torchctrl.distill.finetune import FinetuneConfig, finetune_and_export
from torchctrl.distill.imitate import ImitationConfig, imitate_and_export, load_teacher
from torchctrl.distill.run import ratio_line, train_and_export
from torchctrl.evaluate import evaluate_mujoco, evaluate_policy, format_mujoco_report, print_records
from torchctrl.export import load_policy
from torchctrl.gpi.train import GpiConfig, train
from torchctrl.io import (
    atomic_write_json,
    atomic_write_text,
    check_output_path,
    load_config,
    plain_config,
    provenance,
)
from torchctrl.metrics import summarize
from torchctrl.parallel import ParallelConfig
from torchctrl.pipeline import PipelineConfig, output_dirs, run_pipeline
from torchctrl.policies.shield import ShieldConfig
from torchctrl.random_scenario import RandomScenarioConfig, random_scenario
from torchctrl.scenario import ConfigError, Scenario, load_scenario, require_int
from torchctrl.sim import Rollout, as_policy

RANDOM = "random"
"""The scenario argument of ``torchctrl scenario`` that asks for a random scenario."""

Flat = tyro.conf.arg(name="")
"""A nested configuration whose flags are not prefixed (``--seeds``, not ``--demos.seeds``)."""


@dataclass(frozen=True)
class ProgressOption:
    progress: bool = True
    """Show progress bars (tqdm, on stderr)."""


@dataclass(frozen=True)
class SeedRange:
    first_seed: int = 0
    """First evaluation noise seed."""
    seeds: int = 20
    """Number of evaluation noise seeds (first_seed … first_seed + seeds − 1)."""

    def __post_init__(self) -> None:
        require_int(self.first_seed, "first_seed", 0)
        require_int(self.seeds, "seeds", 1)

    @property
    def seed_list(self) -> list[int]:
        return list(range(self.first_seed, self.first_seed + self.seeds))


@dataclass(frozen=True)
class ConfigFileOption:
    """A command whose configuration (the field named like it: ``cec`` of CecCommand) can come
    from a file."""

    config: Path | None = None
    """Read this command's configuration from a TOML/JSON file; flags given override it."""

    @classmethod
    def cli_default(cls, argv: Sequence[str]) -> Any:
        """The defaults the flags in ``argv`` override: the ``--config`` file's if ``argv``
        names one, else None (the dataclass defaults)."""
        path = option_value(argv, "--config")
        if path is None:
            return None
        name = cls.__name__.removesuffix("Command").lower()
        library = load_config(typing.get_type_hints(cls)[name], path)
        return cls(**{name: library, "config": Path(path)})


def option_value(argv: Sequence[str], flag: str) -> str | None:
    """The value of ``flag`` in ``argv`` (``flag VALUE`` or ``flag=VALUE``; the last wins)."""
    value = None
    for i, token in enumerate(argv):
        if token == flag and i + 1 < len(argv):
            value = argv[i + 1]
        elif token.startswith(flag + "="):
            value = token[len(flag) + 1 :]
    return value


@dataclass(frozen=True)
class EvaluationOptions(SeedRange):
    """Where a policy is evaluated and what is written (checked before the evaluation runs)."""

    scenario: tuple[str, ...] = ("seed", "course2025")
    """Scenarios to evaluate on, each a preset name or a TOML/JSON scenario file."""
    json: bool = False
    """Print the records as JSON instead of the table."""
    out: Path | None = None
    """Also write the JSON record (with the configuration and provenance) to this file."""
    plot: Path | None = None
    """Write trajectory PNGs: PATH with the scenario name added before the suffix."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.scenario:
            raise ConfigError("scenario: give at least one preset name or scenario file")
        check_output_path(self.out, "out")
        check_output_path(self.plot, "plot", (".png",))

    def scenarios(self) -> list[Scenario]:
        """The scenarios, loaded (a bad name or file fails here, before any work)."""
        return [load_scenario(spec) for spec in self.scenario]

    def write_outputs(
        self, scenarios: list[Scenario], records: list[dict[str, Any]], rollouts: list[Rollout]
    ) -> None:
        """``--out``: the records, configuration and provenance; ``--plot``: a PNG per scenario."""
        if self.out:
            config = plain_config(self)
            record = {"config": config, "records": list(records), "provenance": provenance()}
            atomic_write_json(self.out, record)
        if self.plot:
            from torchctrl.plotting import plot_trajectories

            plot = self.plot
            for scenario, rollout, record in zip(scenarios, rollouts, records, strict=True):
                target = plot.with_name(f"{plot.stem}_{scenario.name}{plot.suffix}")
                title = f"{record['policy']} on {scenario.name}"
                plot_trajectories(scenario, rollout, target, title=title)
                if not self.json:
                    print(f"wrote {target}")


@dataclass(frozen=True)
class PipelineCommand(ConfigFileOption):
    """Solve GPI, distil the CEC into an MLP and fine-tune it, evaluate every method (kinematic
    and MuJoCo), write results/report.md; up-to-date stages are skipped (--force STAGE … / all)."""

    pipeline: Annotated[PipelineConfig, Flat] = field(default_factory=PipelineConfig)
    """What to train, evaluate and report, and where the files go."""

    def run(self) -> int:
        start = time.perf_counter()
        run_pipeline(self.pipeline)
        report = output_dirs(self.pipeline).results / "report.md"
        print(f"pipeline finished in {time.perf_counter() - start:.0f} s; report: {report}")
        return 0


@dataclass(frozen=True)
class EvalCommand(EvaluationOptions, ProgressOption):
    """Run a policy closed-loop over N noise seeds (common random numbers) and print both
    tracking metrics, collisions of the robot disc, clearance, effort and controller time."""

    policy: str = "baseline"
    """The built-in ``baseline`` or an exported policy file (``docs/policy.md``)."""
    seeds: int = 100
    """Number of evaluation noise seeds (first_seed … first_seed + seeds − 1)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        policy = self.policy
        if policy != "baseline" and not (policy.endswith(".pt") or Path(policy).exists()):
            raise ConfigError(
                f"policy: {policy!r} is neither the built-in 'baseline' nor a .pt file"
            )

    def run(self) -> int:
        scenarios = self.scenarios()  # a policy file is loaded once, named <kind>:<file stem>
        spec = self.policy if self.policy == "baseline" else as_policy(self.policy)
        records, rollouts = evaluate_policy(spec, scenarios, self.seed_list, progress=self.progress)
        print_records(records, as_json=self.json)
        self.write_outputs(scenarios, records, rollouts)
        return 0


@dataclass(frozen=True)
class GpiCommand(ConfigFileOption):
    """Solve a scenario's error-state MDP on a grid (sparse matmuls, Gauss–Seidel in time), save a
    checkpoint and the TorchScript policy, print a closed-loop summary (--config: a GpiConfig)."""

    gpi: Annotated[GpiConfig, Flat] = field(default_factory=GpiConfig)
    """What to build, solve, export and evaluate."""
    threads: int | None = None
    """torch CPU threads (None: torch's choice)."""
    json: bool = False
    """Print the summary as JSON."""

    def __post_init__(self) -> None:
        if self.threads is not None:
            require_int(self.threads, "threads", 1)
        check_output_path(self.gpi.out, "out", (".pt",))

    def run(self) -> int:
        load_scenario(self.gpi.scenario)  # a bad name or file fails before the MDP is built
        if self.threads is not None:
            torch.set_num_threads(self.threads)
        summary = train(self.gpi)
        if self.json:
            print(json.dumps(summary, indent=2, default=str))
        else:
            _print_gpi_summary(summary)
        return 0


def _print_gpi_summary(s: dict[str, Any]) -> None:
    """The solve, the files written and the closed-loop table of :func:`train`'s summary ``s``."""
    solve, grid = s["solve"], s["grid"]
    check = solve.get("bellman_residual_float64")
    print(
        f"grid {grid['shape']}×{grid['period']}, {grid['actions']} actions; "
        f"nnz {solve['nnz']:,}; build {solve['build_s']:.2f} s, solve {solve['solve_s']:.2f} s, "
        f"{solve['improvements']} improvements, converged={solve['converged']}, "
        f"Bellman residual {solve['bellman_residual']:.2e}"
        + (f" (float64 check {check:.2e})" if check is not None else "")
    )
    print(f"policy → {s['out']} (mode {s['mode']}); checkpoint → {s['checkpoint']}")
    print(f"TensorBoard run → {s['run_dir']}; convergence plot → {s['convergence_png']}")
    if "table" not in s:
        return
    print(s["table"])
    nan = float("nan")
    for mode in ("nearest", "lookahead"):
        for scen, m in s["metrics"].get(mode, {}).items():
            lat = m.get("latency_us") or {}
            median, p95 = lat.get("median", nan), lat.get("p95", nan)
            print(
                f"  {mode:<9} {scen:<11} single-state call: "
                f"median {median:.1f} µs, p95 {p95:.1f} µs"
            )


@dataclass(frozen=True)
class CecCommand(EvaluationOptions, ConfigFileOption, ProgressOption):
    """Run the certainty-equivalent controller (a warm-started NLP per step) over N noise seeds per
    scenario; print the metrics, solve times and statuses (--config: the --cec.* fields)."""

    cec: CECConfig = field(default_factory=CECConfig)
    """The controller."""
    backend: Literal["local", "ray"] = "local"
    """Where the seeds run, one task each: local processes or Ray (``pip install -e '.[ray]'``);
    the results do not depend on it."""
    workers: int = 1
    """Local processes or Ray actors, each with one compiled NLP (1 local: this process)."""
    address: str | None = None
    """Ray only: the cluster to join (None: ``RAY_ADDRESS``, or a local Ray)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        ParallelConfig(self.backend, self.workers, self.address)  # validates the three

    def run(self) -> int:
        records, rollouts, scenarios = [], [], self.scenarios()
        where = ParallelConfig(self.backend, self.workers, self.address)
        for scenario in scenarios:
            start = time.perf_counter()
            seeds = self.seed_list
            desc = f"cec {scenario.name}"
            with tqdm(total=len(seeds), desc=desc, unit="seed", disable=not self.progress) as bar:
                rollout, stats = simulate_cec(
                    scenario, self.cec, seeds, where, on_seed=lambda _run: bar.update(1)
                )
            record = summarize(rollout, "cec")
            record["cec"] = {**stats, "wall_s": time.perf_counter() - start}
            records.append(record)
            rollouts.append(rollout)
        print_records(records, as_json=self.json)
        if not self.json:
            for rec in records:
                c, ms = rec["cec"], rec["cec"]["solve_ms"]
                print(
                    f"{rec['scenario']}: {c['solves']} solves, per solve median "
                    f"{ms['median']:.3f} ms, p95 {ms['p95']:.3f} ms, max {ms['max']:.1f} ms; "
                    f"statuses {c['status_counts']}"
                )
        self.write_outputs(scenarios, records, rollouts)
        return 0


@dataclass(frozen=True)
class DemosCommand(ConfigFileOption, ProgressOption):
    """Run CEC episodes from perturbed starts (optionally DART noise); save every state with its
    CEC control, plan, status and solve time in one .pt file (--config: a DemoConfig)."""

    demos: Annotated[DemoConfig, Flat] = field(default_factory=DemoConfig)
    """What to generate."""
    out: Path = Path("data/cec_demos.pt")
    """Output file (.pt)."""

    def __post_init__(self) -> None:
        check_output_path(self.out, "out", (".pt",))

    def run(self) -> int:
        load_scenario(self.demos.scenario)  # a bad name or file fails before the workers start
        s = generate_demos(self.demos, out=self.out, progress=self.progress).summary
        print(
            f"wrote {self.out}: {s['samples']} labelled states from {s['episodes']} episodes in "
            f"{s['wall_s']:.1f} s ({s['states_per_s']:.0f} states/s on {s['workers']} workers; "
            f"{s['projected_states_per_s']:.0f}/s projected on dedicated cores); "
            f"solve median {s['solve_ms']['median']:.2f} ms, p95 {s['solve_ms']['p95']:.2f} ms; "
            f"statuses {json.dumps(s['status_counts'])}; DART samples {s['dart_samples']}"
        )
        return 0


@dataclass(frozen=True)
class DistillCommand(ConfigFileOption, ProgressOption):
    """Behaviour cloning on CEC demonstrations (files or --collect), then DAgger; export the
    TorchScript policy and a .pt2; print the MLP's closed loop beside the CEC's."""

    demo_files: Annotated[tuple[Path, ...], tyro.conf.Positional] = ()
    """CEC demonstration file(s) from 'torchctrl demos' (or --collect)."""
    collect: bool = False
    """Generate the demonstrations now (every training scenario's plant), instead of files."""
    distill: Annotated[DistillConfig, Flat] = field(default_factory=DistillConfig)
    """How the network is trained."""
    out: Path = Path("checkpoints/mlp.pt")
    """The TorchScript policy file (the .pt2 and .state.pt go beside it)."""
    logdir: Path = Path("runs")
    """TensorBoard root."""
    first_seed: int = 0
    """First noise seed of the final MLP-vs-CEC summary."""
    seeds: int = 100
    """Number of noise seeds of the final MLP-vs-CEC summary (0 skips it)."""
    save_data: Path | None = None
    """Also save the aggregated training data to this file."""

    def __post_init__(self) -> None:
        if bool(self.demo_files) == self.collect:
            raise ConfigError(
                "demo_files: give demonstration file(s) (from 'torchctrl demos') or --collect, "
                "not both and not neither"
            )
        missing = [str(p) for p in self.demo_files if not p.is_file()]
        if missing:
            raise ConfigError(f"demo_files: no such demonstration file(s) {missing}")
        require_int(self.first_seed, "first_seed", 0)
        require_int(self.seeds, "seeds", 0)
        check_output_path(self.out, "out", (".pt",))
        check_output_path(self.save_data, "save_data")

    def run(self) -> int:
        for spec in self.distill.scenarios:  # a bad name or file fails before any training
            load_scenario(spec)
        outcome = train_and_export(
            self.distill,
            self.demo_files or None,
            self.out,
            self.logdir,
            summary_seeds=self.seeds,
            first_seed=self.first_seed,
            progress=self.progress,
            save_data=self.save_data,
        )
        print(
            f"distilled in {outcome.train_s:.1f} s: {outcome.description}; wrote {outcome.pt}, "
            f"{outcome.pt2} and {outcome.state}"
            + (f" and {self.save_data}" if self.save_data else "")
        )
        if not outcome.records:
            return 0
        last = self.first_seed + self.seeds - 1
        print(f"closed loop on noise seeds {self.first_seed}..{last} (same noise for both):")
        print_records([r for pair in outcome.records for r in pair])
        for mine, cec in outcome.records:
            print(ratio_line(mine, cec))
        print(f"total {outcome.total_s:.1f} s (distillation {outcome.train_s:.1f} s)")
        return 0


@dataclass(frozen=True, kw_only=True)
class MujocoCommand(SeedRange, ProgressOption):
    """Drive a MuJoCo robot with an exported policy over N noise seeds (the kinematic draws); print
    the metrics, the chassis-obstacle contacts and the gap to the kinematic simulator."""

    policy: Annotated[Path, tyro.conf.Positional]
    """The exported TorchScript policy file (``docs/policy.md``)."""
    scenario: str | None = None
    """A preset name or a TOML/JSON scenario file (None: the scenario in the policy file)."""
    json: bool = False
    """Print the JSON object instead of the table."""
    out: Path | None = None
    """Also write the JSON object (with config and provenance) to this file."""
    plot: Path | None = None
    """Trajectory PNG (MuJoCo paths of the first seeds and the kinematic path of the first)."""
    video: Path | None = None
    """Render the first seed's episode to .gif or .mp4 (sets MUJOCO_GL=egl unless it is set)."""
    video_steps: int | None = None
    """Film only this many control steps (None: the whole episode)."""
    mjcf: Path | None = None
    """Also write the generated MJCF model (robot and obstacles) to this file."""
    kinematic: bool = True
    """Also run the kinematic evaluator on the same seeds and report the gap."""
    timestep: float = 0.002
    """MuJoCo integration step in seconds (Δ must be a whole multiple)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        outputs = {"out": None, "plot": (".png",), "video": (".gif", ".mp4"), "mjcf": (".xml",)}
        for name, suffixes in outputs.items():
            check_output_path(getattr(self, name), name, suffixes)
        if self.video_steps is not None and self.video_steps < 1:
            raise ConfigError(f"video_steps: must be ≥ 1, got {self.video_steps!r}")
        if not (math.isfinite(self.timestep) and self.timestep > 0):
            raise ConfigError(f"timestep: must be > 0, got {self.timestep!r}")

    def run(self) -> int:
        if self.video is not None:
            # MuJoCo picks its OpenGL back-end when it is first imported: headless needs EGL.
            os.environ.setdefault("MUJOCO_GL", "egl")
        from torchctrl.mujoco_sim.mjcf import RobotConfig, build_mjcf

        robot = RobotConfig(timestep=self.timestep)
        evaluation = evaluate_mujoco(
            self.policy,
            self.seed_list,
            scenario=self.scenario,
            robot=robot,
            kinematic=self.kinematic,
            progress=self.progress,
        )
        result = evaluation.to_json()
        messages: list[str] = []
        if self.mjcf is not None:
            atomic_write_text(self.mjcf, build_mjcf(evaluation.scenario, robot))
            result["mjcf"] = str(self.mjcf)
            messages.append(f"wrote {self.mjcf}")
        if self.plot is not None:
            self._plot(evaluation)
            result["plot"] = str(self.plot)
            messages.append(f"wrote {self.plot}")
        if self.video is not None:
            video = result["video"] = self._video(evaluation, robot)
            gl = video["gl_backend"]
            messages.append(f"wrote {self.video} ({video['frames']} frames, MUJOCO_GL={gl})")
        if self.json:
            print(json.dumps(result, indent=2))
        else:
            print("\n".join([format_mujoco_report(evaluation), *messages]))
        if self.out is not None:
            payload = {**result, "config": plain_config(self), "provenance": provenance()}
            atomic_write_json(self.out, payload)
        return 0

    def _plot(self, evaluation: Any) -> None:
        """MuJoCo paths of the first three seeds and the kinematic path of the first."""
        from torchctrl.plotting import plot_trajectories

        mj_states = evaluation.mujoco_rollout.rollout.states
        shown = min(3, mj_states.shape[0])
        parts = [mj_states[:shown]]
        labels = [f"MuJoCo seed {s}" for s in self.seed_list[:shown]]
        if evaluation.kinematic_rollout is not None:
            parts.append(evaluation.kinematic_rollout.states[:1])
            labels.append(f"kinematic seed {self.seed_list[0]}")
        sc, paths = evaluation.scenario, torch.cat(parts)
        title = f"{evaluation.mujoco['policy']} on {sc.name}: MuJoCo"
        plot_trajectories(sc, paths, self.plot, title=title, max_paths=len(labels), labels=labels)

    def _video(self, evaluation: Any, robot: Any) -> dict[str, Any]:
        """Render the first seed's episode to :attr:`video`; what the JSON records of it."""
        from torchctrl.mujoco_sim.render import VideoConfig, gl_backend, render_episode, write_video

        assert self.video is not None
        video, seed = VideoConfig(max_steps=self.video_steps), self.seed_list[0]
        module, name = load_policy(self.policy).module, evaluation.mujoco["policy"]
        sc = evaluation.scenario
        frames = render_episode(sc, module, seed, robot=robot, video=video, name=name)
        write_video(frames, self.video, fps=video.fps)
        info = dict(path=str(self.video), frames=len(frames), seed=seed)
        return {**info, "gl_backend": gl_backend()}


@dataclass(frozen=True)
class BoundCommand(ProgressOption):
    """Solve the whole episode as one collision-free NLP, without noise (the optimum) and per known
    noise draw (the perfect-information lower bound on the mean stage cost; docs/bound.md)."""

    bound: Annotated[BoundConfig, Flat] = field(default_factory=BoundConfig)
    """The scenario, the draws and the solver."""
    json: bool = False
    """Print the result as JSON."""
    out: Path | None = None
    """Also write the JSON result to this file."""

    def __post_init__(self) -> None:
        self.bound.load_scenario()  # a bad scenario fails before any solve
        check_output_path(self.out, "out", (".json",))

    def run(self) -> int:
        draws = self.bound.draws
        with tqdm(total=draws, desc="bound draws", unit="draw", disable=not self.progress) as bar:
            result = compute_bound(self.bound, on_draw=lambda _draw: bar.update(1))
        print(result.to_json() if self.json else format_bound_table(result))
        if self.out is not None:
            result.save(self.out)
        return 0


@dataclass(frozen=True)
class FinetuneCommand(ProgressOption):
    """Minimise a distilled network's closed-loop mean stage cost plus a collision barrier through
    the simulator (never keeping one that collides on held-out seeds); export it (+ .pt2)."""

    start: Path = Path("checkpoints/mlp.state.pt")
    """The distilled network to start from (a ``.state.pt`` file)."""
    out: Path = Path("checkpoints/mlp_finetuned.pt")
    """The exported TorchScript policy (``.pt2`` and ``.state.pt`` are written beside it)."""
    finetune: Annotated[FinetuneConfig, Flat] = field(default_factory=FinetuneConfig)
    """The optimisation."""
    logdir: Path = Path("runs/finetune")
    """TensorBoard run directory (tags finetune/…)."""
    checkpoint: Path | None = None
    """Resumable state (default: ``out`` with the suffix ``.ckpt``)."""
    resume: bool = False
    """Continue from ``checkpoint`` (same configuration only)."""

    def __post_init__(self) -> None:
        if not self.start.is_file():
            raise ConfigError(f"start: {self.start} does not exist (run 'torchctrl distill')")
        check_output_path(self.out, "out", (".pt",))
        load_scenario(self.finetune.scenario)

    def run(self) -> int:
        outcome = finetune_and_export(
            self.start,
            self.out,
            self.finetune,
            logdir=self.logdir,
            checkpoint=self.checkpoint,
            resume=self.resume,
            progress=self.progress,
        )
        print(outcome)
        if outcome["warning"] is not None:
            print(f"warning: {outcome['warning']}", file=sys.stderr)
        return 0


@dataclass(frozen=True)
class ImitateCommand(ProgressOption):
    """Distil a policy file (e.g. ``gpi.pt``) into the MLP: behaviour cloning on its closed
    loops, then DAgger labelled by it (``torchctrl.distill.imitate``); export it (+ .pt2 and
    the .state.pt that ``torchctrl finetune --start`` takes)."""

    out: Path = Path("checkpoints/mlp_imitated.pt")
    """The exported TorchScript policy (``.pt2`` and ``.state.pt`` are written beside it)."""
    imitation: Annotated[ImitationConfig, Flat] = field(default_factory=ImitationConfig)
    """The teacher, the scenario and the sizes."""

    def __post_init__(self) -> None:
        if not Path(self.imitation.teacher).is_file():
            raise ConfigError(f"teacher: {self.imitation.teacher} does not exist")
        check_output_path(self.out, "out", (".pt",))
        load_teacher(self.imitation.teacher, load_scenario(self.imitation.scenario))

    def run(self) -> int:
        summary = imitate_and_export(self.imitation, self.out, progress=self.progress)
        print(json.dumps({k: summary[k] for k in ("out", "pt2", "state", "samples", "seconds")}))
        return 0


@dataclass(frozen=True)
class FamilyCommand(ProgressOption):
    """'torchctrl family train': one network for many random scenarios (CEC rollouts, then
    DAgger; local processes or Ray); 'torchctrl family export --scenario S --out X.pt': that
    network as a policy file for any scenario with ≤ 4 obstacles, in seconds (no solve)."""

    action: Annotated[Literal["train", "export"], tyro.conf.Positional] = "export"
    """``train`` (writes ``--state``) or ``export`` (reads it)."""
    state: Path = Path("checkpoints/family.state.pt")
    """The family network file."""
    scenario: str = "seed"
    """With ``export``: the scenario (preset or file) to export the network for."""
    out: Path = Path("checkpoints/family.pt")
    """With ``export``: the policy file (``.pt2`` is written beside it)."""
    family: Annotated[FamilyConfig, Flat] = field(default_factory=FamilyConfig)
    """With ``train``: the scenarios, rollouts, network and where the labelling runs."""
    logdir: Path = Path("runs/family")
    """With ``train``: TensorBoard run directory (tags distill/…, family/…)."""
    shield: ShieldConfig = field(default_factory=ShieldConfig)
    """With ``export``: the predictive safety shield on the scenario's obstacles
    (``torchctrl.policies.shield``: look-ahead, risk, motion primitives)."""
    bare: bool = False
    """With ``export``: write the network without the shield (it does not keep clear of
    obstacles it was not trained on)."""
    pt2: bool | None = None
    """With ``export``: also write the ``torch.export`` file beside ``--out`` (None: only with
    ``--bare``; behind the shield it adds about 10 s to the export)."""

    def __post_init__(self) -> None:
        if self.action == "train":
            check_output_path(self.state, "state", (".pt",))
            return
        if not self.state.is_file():
            raise ConfigError(f"state: {self.state} does not exist (run 'torchctrl family train')")
        check_output_path(self.out, "out", (".pt",))
        load_scenario(self.scenario)

    def run(self) -> int:
        if self.action == "train":
            summary = train_family(self.family, self.state, self.logdir, self.progress)
            print(json.dumps(summary, indent=1))
            return 0
        start = time.perf_counter()
        shield = None if self.bare else self.shield
        pt, pt2 = export_family(
            self.state, load_scenario(self.scenario), self.out, shield, self.pt2
        )
        wrote = f"{pt} and {pt2}" if pt2 is not None else str(pt)
        print(f"wrote {wrote} in {time.perf_counter() - start:.1f} s")
        return 0


@dataclass(frozen=True)
class ScenarioCommand:
    """Show a scenario as JSON or write it to .toml/.json (a file may start with base = "seed");
    'torchctrl scenario random --seed N' draws one (a Lissajous, 0–4 obstacles, σ 0.5–2×)."""

    scenario: Annotated[str, tyro.conf.Positional] = "seed"
    """A preset name (seed, course2025), a TOML/JSON scenario file, or ``random``."""
    seed: int = 0
    """With ``random``: the generator's seed (the same seed gives the same scenario)."""
    obstacles: int | None = None
    """With ``random``: the number of obstacles, 0–4 (None: drawn from the seed)."""
    noise_scale: float | None = None
    """With ``random``: σ as a multiple of the default (None: drawn in 0.5–2)."""
    save: Path | None = None
    """Write the scenario to this file (.toml or .json) instead of printing it."""

    def __post_init__(self) -> None:
        if self.scenario == RANDOM:  # a bad seed, obstacles or noise_scale fails here
            RandomScenarioConfig(self.seed, self.obstacles, self.noise_scale)
        check_output_path(self.save, "save", (".toml", ".json"))

    def run(self) -> int:
        if self.scenario == RANDOM:
            scenario = random_scenario(self.seed, self.obstacles, self.noise_scale)
        else:
            scenario = load_scenario(self.scenario)
        if self.save:
            scenario.to_file(self.save)
            print(f"wrote {self.save}")
        else:
            print(scenario.to_json())
        return 0
