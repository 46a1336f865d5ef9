"""The pipeline's configuration, the scenario pair it evaluates on, and where its outputs go.

:class:`PipelineConfig` is what ``torchctrl pipeline`` builds (``--config FILE`` loads it from
a TOML table through :meth:`PipelineConfig.from_dict`). The training scenario is evaluated
under its own plant and under the other plant model (:func:`other_plant_twin`); the default
``seed`` scenario's twin is the ``course2025`` preset, the report's Table I setting.

Outputs (:func:`output_dirs`): the default scenario's full run writes ``checkpoints/``,
``results/`` and ``runs/pipeline``; any other scenario and every quick run write under
``runs/<scenario>-<digest>[-quick]/`` (``checkpoints``, ``results``, ``tb``), so that they
never overwrite the shipped files. Directories given explicitly are used as they are.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torchctrl.bound import BoundConfig
from torchctrl.distill.config import DistillConfig
from torchctrl.distill.finetune import FinetuneConfig
from torchctrl.gpi.grid import GridConfig
from torchctrl.gpi.solver import SolverConfig
from torchctrl.gpi.train import GpiConfig
from torchctrl.io import dataclass_from_dict, plain_config
from torchctrl.model import other_plant
from torchctrl.scenario import (
    PRESETS,
    ConfigError,
    Scenario,
    load_scenario,
    preset,
    require_int,
    scenario_digest,
)

__all__ = [
    "DEFAULT_SCENARIO",
    "PipelineConfig",
    "OutputDirs",
    "output_dirs",
    "run_directory",
    "other_plant_twin",
    "pipeline_gpi_config",
]

DEFAULT_SCENARIO = "seed"
"""The scenario whose full run writes the shipped ``checkpoints/`` and ``results/``."""

QUICK_GRID = {"x_points": 13, "y_points": 13, "theta_bins": 12}
"""A quick run's GPI grid (nodes per axis; range and actions as configured)."""

QUICK_DISTILL = {
    "demo_episodes": 24,
    "demo_steps": 100,
    "dagger_rounds": 2,
    "dagger_seeds": 6,
    "eval_seeds": 4,
    "safety_seeds": 8,
    "epochs": 200,
    "patience": 20,
}
"""A quick run's distillation sizes (the rest of the distillation configuration applies)."""

QUICK_FINETUNE = {"iterations": 20, "batch": 32, "val_seeds": 20, "val_every": 10}
"""A quick run's fine-tuning sizes."""

QUICK_BOUND = {"draws": 2, "restarts": 0}
"""A quick run's bound: two draws, no perturbed restarts."""


def pipeline_gpi_config() -> GpiConfig:
    """The pipeline's GPI settings: the report's grid (29 × 29 × 20 nodes per reference phase,
    5 × 5 actions) over the position-error range derived from the scenario
    (``xy_range = "auto"``, :func:`torchctrl.gpi.grid.auto_xy_range`: the largest error the
    reference's excess speed and turn rate and its obstacles force, plus 3σ and a guard cell)
    instead of the report's ±3 m, with γ = 0.9.

    The derived range spends the same nodes on the errors the closed loop actually visits; a
    closed loop that leaves it enters the absorbing lost state, which the MDP charges
    ``mdp.lost_cost`` per step.
    """
    return GpiConfig(grid=GridConfig(xy_range="auto"), solver=SolverConfig(gamma=0.9))


@dataclass(frozen=True)
class PipelineConfig:
    """Options of ``torchctrl pipeline``: GPI → CEC demonstrations → distillation →
    kinematic and MuJoCo evaluation → report, all on one scenario."""

    scenario: str = DEFAULT_SCENARIO
    """The scenario every stage trains and evaluates on (a preset name or a .toml/.json
    file); it is also evaluated under the other plant model (exact ↔ Euler)."""
    quick: bool = False
    """A reduced run for CI and smoke tests (a 13 × 13 × 12 GPI grid, fewer demonstrations,
    DAgger rounds and epochs, 5 kinematic and 2 MuJoCo seeds by default), written to a
    directory of its own; its report says it is not comparable with a full run."""
    seeds: int | None = None
    """Kinematic evaluation: noise seeds first_seed … first_seed + seeds − 1 (None: 100, or 5
    with quick)."""
    mujoco_seeds: int | None = None
    """MuJoCo evaluation: the first this many of those seeds (None: 10, or 2 with quick)."""
    first_seed: int = 0
    """First evaluation noise seed."""
    seed: int = 0
    """Training seed of every stage (GPI's closed-loop check uses seeds seed, seed + 1, …)."""
    checkpoints: str | None = None
    """Where gpi.pt, mlp.pt and mlp.pt2 go (None: see :func:`output_dirs`)."""
    results: str | None = None
    """Where the report, the JSON record and the figures go (None: see :func:`output_dirs`)."""
    logdir: str | None = None
    """The one TensorBoard directory; each stage writes a run under it (None: see
    :func:`output_dirs`)."""
    gpi: GpiConfig = field(default_factory=pipeline_gpi_config)
    """GPI's grid, MDP, solver and exported-policy settings (default
    :func:`pipeline_gpi_config`). The pipeline sets its scenario, out, checkpoint, logdir,
    run_name, seed, seeds, first_seed, eval_scenarios and progress."""
    distill: DistillConfig = field(default_factory=DistillConfig)
    """Demonstrations (demo_episodes, demo_steps, demo_seed, workers, teacher margin) and the
    distillation. The pipeline sets its scenarios (the training scenario and its other-plant
    twin) and seed."""
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    """Closed-loop fine-tuning of the distilled MLP (the shipped ``mlp.pt``; the distilled-only
    network stays as ``mlp_distilled.pt``, the ablation). The pipeline sets its scenario and
    seed."""
    bound: BoundConfig = field(default_factory=BoundConfig)
    """The perfect-information lower bound every policy's mean stage cost is compared with.
    The pipeline sets its scenario (it is computed for both scenarios)."""
    force: tuple[str, ...] = ()
    """Stages to redo even if up to date (``"all"`` for every stage)."""
    progress: bool = True
    """Show the training stages' progress bars."""

    def __post_init__(self) -> None:
        for name, minimum in (("seeds", 1), ("mujoco_seeds", 0)):
            value = getattr(self, name)
            if value is not None:
                require_int(value, name, minimum)
        require_int(self.first_seed, "first_seed", 0)
        require_int(self.seed, "seed", 0)
        if self.mujoco_seed_count > self.seed_count:
            raise ConfigError(
                f"mujoco_seeds: must be ≤ seeds ({self.seed_count}), got {self.mujoco_seed_count}"
            )
        if not isinstance(self.gpi, GpiConfig):
            raise ConfigError(f"gpi: must be a GpiConfig, got {type(self.gpi).__name__}")
        for name, cls in (("finetune", FinetuneConfig), ("bound", BoundConfig)):
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"{name}: must be a {cls.__name__}")
        if not isinstance(self.distill, DistillConfig):
            raise ConfigError(
                f"distill: must be a DistillConfig, got {type(self.distill).__name__}"
            )
        force = (self.force,) if isinstance(self.force, str) else tuple(self.force)
        object.__setattr__(self, "force", force)
        load_scenario(self.scenario)  # fails early, with the field named

    @property
    def seed_count(self) -> int:
        """The number of kinematic evaluation seeds."""
        return self.seeds if self.seeds is not None else (5 if self.quick else 100)

    @property
    def mujoco_seed_count(self) -> int:
        """The number of MuJoCo evaluation seeds."""
        if self.mujoco_seeds is not None:
            return self.mujoco_seeds
        return min(2 if self.quick else 10, self.seed_count)

    @property
    def eval_seeds(self) -> list[int]:
        """The kinematic evaluation's noise seeds."""
        return list(range(self.first_seed, self.first_seed + self.seed_count))

    def gpi_settings(self) -> GpiConfig:
        """``gpi``, with the quick grid when ``quick``."""
        if not self.quick:
            return self.gpi
        return dataclasses.replace(self.gpi, grid=dataclasses.replace(self.gpi.grid, **QUICK_GRID))

    def distill_settings(self) -> DistillConfig:
        """``distill``, with the quick sizes when ``quick``."""
        return dataclasses.replace(self.distill, **QUICK_DISTILL) if self.quick else self.distill

    def finetune_settings(self) -> FinetuneConfig:
        """``finetune``, with the quick sizes when ``quick``."""
        return dataclasses.replace(self.finetune, **QUICK_FINETUNE) if self.quick else self.finetune

    def bound_settings(self) -> BoundConfig:
        """``bound``, with the quick sizes when ``quick``."""
        return dataclasses.replace(self.bound, **QUICK_BOUND) if self.quick else self.bound

    def to_dict(self) -> dict[str, Any]:
        """Nested plain dict (tuples as lists); :meth:`from_dict` inverts it."""
        return plain_config(self)  # type: ignore[no-any-return]

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PipelineConfig:
        """From a dict like :meth:`to_dict`'s, e.g. a parsed TOML file (keys may be omitted;
        unknown keys fail, naming the table)."""
        return dataclass_from_dict(cls, data)


def other_plant_twin(scenario: Scenario) -> Scenario:
    """The same task under the other plant model (exact ↔ Euler).

    It is named like the preset it equals apart from the name (the ``seed`` preset's twin is
    ``course2025``, and vice versa), else ``<name>-<plant>``.
    """
    plant = other_plant(scenario.plant)
    twin = dataclasses.replace(scenario, plant=plant)
    for name, shipped in PRESETS.items():
        if dataclasses.replace(twin, name=name) == shipped:
            return shipped
    return dataclasses.replace(twin, name=f"{scenario.name}-{plant}")


def slug(name: str) -> str:
    """A scenario name as a file-name part: runs of other characters than [A-Za-z0-9_.-]
    become one '-'."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", name).strip("-.") or "scenario"


def run_directory(scenario: Scenario, quick: bool) -> Path:
    """``runs/<scenario name>-<digest>[-quick]``: a run's own directory."""
    suffix = "-quick" if quick else ""
    return Path("runs") / f"{slug(scenario.name)}-{scenario_digest(scenario)[:8]}{suffix}"


@dataclass(frozen=True)
class OutputDirs:
    """Where one pipeline run writes."""

    checkpoints: Path
    """gpi.pt, mlp.pt, mlp.pt2 and their state files."""
    results: Path
    """report.md, results.json, figures/, data/ and the stage stamps."""
    logdir: Path
    """TensorBoard runs, one per stage."""

    @property
    def figures(self) -> Path:
        return self.results / "figures"

    @property
    def data(self) -> Path:
        return self.results / "data"

    @property
    def stamps(self) -> Path:
        return self.results / "stamps"


def output_dirs(config: PipelineConfig, scenario: Scenario | None = None) -> OutputDirs:
    """The directories of a run (relative to the working directory unless given absolute).

    The default scenario's full run: ``checkpoints``, ``results``, ``runs/pipeline``. Any
    other scenario, and every quick run: ``<run_directory>/checkpoints``, ``…/results``,
    ``…/tb``. Each of ``config.checkpoints``, ``config.results`` and ``config.logdir`` that is
    given replaces its default.
    """
    scenario = scenario if scenario is not None else load_scenario(config.scenario)
    if scenario == preset(DEFAULT_SCENARIO) and not config.quick:
        defaults = (Path("checkpoints"), Path("results"), Path("runs") / "pipeline")
    else:
        run = run_directory(scenario, config.quick)
        defaults = (run / "checkpoints", run / "results", run / "tb")
    given = (config.checkpoints, config.results, config.logdir)
    checkpoints, results, logdir = (
        Path(g) if g else d for g, d in zip(given, defaults, strict=True)
    )
    return OutputDirs(checkpoints=checkpoints, results=results, logdir=logdir)
