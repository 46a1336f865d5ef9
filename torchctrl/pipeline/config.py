"""The pipeline's configuration, the training scenario's other-plant twin and where the outputs go
(:func:`output_dirs`)."""

from __future__ import annotations

import dataclasses
import re
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torchctrl.bound import BoundConfig
from torchctrl.distill.config import DistillConfig
from torchctrl.distill.finetune import FinetuneConfig
from torchctrl.distill.imitate import ImitationConfig
from torchctrl.gpi.grid import GridConfig
from torchctrl.gpi.solver import SolverConfig
from torchctrl.gpi.train import GpiConfig
from torchctrl.gpi.transitions import MDPConfig
from torchctrl.io import dataclass_from_dict, plain_config
from torchctrl.scenario import (
    ConfigError,
    Scenario,
    load_scenario,
    preset,
    require_int,
    scenario_digest,
)

DEFAULT_SCENARIO = "seed"
"""The scenario whose full run writes the shipped ``checkpoints/`` and ``results/``."""

QUICK_GRID = {"x_points": 13, "y_points": 13, "theta_bins": 12}
"""A quick run's GPI grid (nodes per axis)."""

QUICK_DISTILL = dict(demo_episodes=24, demo_steps=100, dagger_rounds=2, dagger_seeds=6)
QUICK_DISTILL.update(eval_seeds=4, safety_seeds=8, epochs=200, patience=20)
"""A quick run's distillation sizes."""

QUICK_FINETUNE = {"iterations": 20, "batch": 32, "val_seeds": 20, "val_every": 10}
"""A quick run's fine-tuning sizes."""

QUICK_IMITATION = {"episodes": 8, "robust_episodes": 4, "dagger_rounds": 1, "dagger_episodes": 8}
"""A quick run's sizes for GPI's student."""

QUICK_BOUND = {"draws": 2, "restarts": 0}
"""A quick run's bound: two draws, no perturbed restarts."""


def pipeline_gpi_config() -> GpiConfig:
    """The report's grid (29 × 29 × 20, 5 × 5 actions) over the scenario's error range
    (``xy_range = "auto"``) instead of ±3 m, with γ = 0.9 and the MDP's collision margin
    widened by half a cell and by the noise the slowest motion cannot outrun, and transition
    windows that span the noise (``MDPConfig.cell_margin``, ``drift_margin``, ``noise_window``)."""
    return GpiConfig(
        grid=GridConfig(xy_range="auto"),
        solver=SolverConfig(gamma=0.9),
        mdp=MDPConfig(cell_margin=True, drift_margin=True, noise_window=True),
    )


@dataclass(frozen=True)
class PipelineConfig:
    """Options of ``torchctrl pipeline`` (GPI → demonstrations → distillation → evaluation)."""

    scenario: str = DEFAULT_SCENARIO
    """The scenario to train and evaluate on (preset or file), and under the other plant model."""
    quick: bool = False
    """A reduced run for CI (13 × 13 × 12 grid, less training, 5 + 2 seeds) in its own directory."""
    seeds: int | None = None
    """Kinematic evaluation noise seeds first_seed … first_seed + seeds − 1 (None: 100, quick 5)."""
    mujoco_seeds: int | None = None
    """MuJoCo evaluation: the first this many of those seeds (None: 10, quick 2)."""
    first_seed: int = 0
    """First evaluation noise seed."""
    seed: int = 0
    """Training seed of every stage (GPI's closed-loop check uses seeds seed, seed + 1, …)."""
    checkpoints: str | None = None
    """Where gpi.pt, mlp.pt and mlp.pt2 go (None: see :func:`output_dirs`)."""
    results: str | None = None
    """Where the report, the JSON record and the figures go (None: see :func:`output_dirs`)."""
    logdir: str | None = None
    """The TensorBoard directory, one run per stage (None: see :func:`output_dirs`)."""
    gpi: GpiConfig = field(default_factory=pipeline_gpi_config)
    """GPI (default :func:`pipeline_gpi_config`; scenario, files and seeds set by the pipeline)."""
    distill: DistillConfig = field(default_factory=DistillConfig)
    """Demonstrations and distillation (scenarios and seed set by the pipeline)."""
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    """Closed-loop fine-tuning of the distilled MLP into ``mlp.pt`` (scenario and seed set)."""
    gpi_student: bool = True
    """Also distil ``gpi.pt`` into the MLP (``mlp_gpi.pt``, ``torchctrl imitate``) and start the
    fine-tuning from whichever of the two students, the CEC's and GPI's, ranks first on the
    fine-tuning's validation (:func:`torchctrl.distill.finetune.choose_start`: the cheaper of
    those that pass it, else the one with fewer colliding seeds). False: the CEC's student
    only."""
    imitation: ImitationConfig = field(default_factory=ImitationConfig)
    """GPI's student (teacher, scenario and training set by the pipeline: the teacher is the
    run's ``gpi.pt``, the network and its training the distillation's)."""
    bound: BoundConfig = field(default_factory=BoundConfig)
    """The perfect-information lower bound the mean stage costs are compared with."""
    force: tuple[str, ...] = ()
    """Stages to redo even if up to date (``"all"`` for every stage)."""
    progress: bool = True
    """Show the training stages' progress bars."""

    def __post_init__(self) -> None:
        for name, minimum in (("seeds", 1), ("mujoco_seeds", 0)):
            if (value := getattr(self, name)) is not None:
                require_int(value, name, minimum)
        require_int(self.first_seed, "first_seed", 0)
        require_int(self.seed, "seed", 0)
        if not isinstance(self.gpi_student, bool):
            raise ConfigError(f"gpi_student: must be a bool, got {self.gpi_student!r}")
        if self.mujoco_seed_count > self.seed_count:
            raise ConfigError(
                f"mujoco_seeds: must be ≤ seeds ({self.seed_count}), got {self.mujoco_seed_count}"
            )
        for name, cls in typing.get_type_hints(PipelineConfig).items():  # the nested configs
            if dataclasses.is_dataclass(cls) and not isinstance(value := getattr(self, name), cls):
                raise ConfigError(f"{name}: must be a {cls.__name__}, got {type(value).__name__}")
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

    def gpi_settings(self) -> GpiConfig:
        """``gpi``, with the quick grid when ``quick``, and there the MDP's plain margin: its
        cells are about twice as wide, and the half-cell term only made GPI dearer (README);
        the drift term and the noise window were not measured on that grid."""
        if not self.quick:
            return self.gpi
        grid = dataclasses.replace(self.gpi.grid, **QUICK_GRID)
        plain = {"cell_margin": False, "drift_margin": False, "noise_window": False}
        mdp = dataclasses.replace(self.gpi.mdp, **plain)
        return dataclasses.replace(self.gpi, grid=grid, mdp=mdp)

    def distill_settings(self) -> DistillConfig:
        """``distill``, with the quick sizes when ``quick``."""
        return dataclasses.replace(self.distill, **QUICK_DISTILL) if self.quick else self.distill

    def finetune_settings(self) -> FinetuneConfig:
        """``finetune``, with the quick sizes when ``quick``."""
        return dataclasses.replace(self.finetune, **QUICK_FINETUNE) if self.quick else self.finetune

    def imitation_settings(self) -> ImitationConfig:
        """``imitation``, with the quick sizes when ``quick``."""
        if self.quick:
            return dataclasses.replace(self.imitation, **QUICK_IMITATION)
        return self.imitation

    def bound_settings(self) -> BoundConfig:
        """``bound``, with the quick sizes when ``quick``."""
        return dataclasses.replace(self.bound, **QUICK_BOUND) if self.quick else self.bound

    def to_dict(self) -> dict[str, Any]:
        """Nested plain dict (tuples as lists); :meth:`from_dict` inverts it."""
        return plain_config(self)  # type: ignore[no-any-return]

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PipelineConfig:
        """From a dict like :meth:`to_dict`'s, e.g. a parsed TOML file (keys may be omitted)."""
        return dataclass_from_dict(cls, data)


def slug(name: str) -> str:
    """A scenario name as a file-name part (runs of characters not in [A-Za-z0-9_.-] → '-')."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", name).strip("-.") or "scenario"


def run_directory(scenario: Scenario, quick: bool) -> Path:
    """``runs/<scenario name>-<digest>[-quick]``: a run's own directory."""
    suffix = "-quick" if quick else ""
    return Path("runs") / f"{slug(scenario.name)}-{scenario_digest(scenario)[:8]}{suffix}"


@dataclass(frozen=True)
class OutputDirs:
    """Where one pipeline run writes."""

    checkpoints: Path  #: gpi.pt, mlp.pt, mlp.pt2 and their state files.
    results: Path  #: report.md, results.json, figures/, data/ and the stage stamps.
    logdir: Path  #: TensorBoard runs, one per stage.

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
    """``checkpoints``, ``results``, ``runs/pipeline`` for the default scenario's full run, else
    ``<run_directory>/checkpoints``, ``…/results``, ``…/tb``; the config's paths override them."""
    scenario = scenario if scenario is not None else load_scenario(config.scenario)
    if scenario == preset(DEFAULT_SCENARIO) and not config.quick:
        defaults = (Path("checkpoints"), Path("results"), Path("runs") / "pipeline")
    else:
        run = run_directory(scenario, config.quick)
        defaults = (run / "checkpoints", run / "results", run / "tb")
    given = (config.checkpoints, config.results, config.logdir)
    return OutputDirs(*(Path(g) if g else d for g, d in zip(given, defaults, strict=True)))
