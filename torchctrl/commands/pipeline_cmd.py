"""``torchctrl pipeline``: the main job, from nothing to trained, exported, evaluated policies."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Annotated, ClassVar

import tyro

from torchctrl.commands._options import ConfigFileOption
from torchctrl.pipeline import PipelineConfig

QUICK_SEEDS = {"seeds": 5, "mujoco_seeds": 2}
"""The evaluation sizes of a ``--quick`` run unless flags or the file give others."""


@dataclass(frozen=True)
class PipelineCommand(ConfigFileOption):
    """Solve GPI and export checkpoints/gpi.pt; generate CEC demonstrations and distil
    checkpoints/mlp.pt (+ mlp.pt2); evaluate the baseline, CEC, GPI and MLP on both scenarios
    in the kinematic simulator and in MuJoCo; write results/report.md, results/results.json
    and figures; log to one TensorBoard directory. Stages whose outputs are up to date are
    skipped (--force STAGE … or --force all to redo). With --quick the evaluation uses 5
    kinematic and 2 MuJoCo seeds unless --seeds/--mujoco-seeds say otherwise."""

    config_field: ClassVar[str] = "pipeline"
    pipeline: Annotated[PipelineConfig, tyro.conf.arg(name="")] = field(
        default_factory=PipelineConfig
    )
    """What to train, evaluate and report, and where the files go."""

    @classmethod
    def cli_default(cls, argv: Sequence[str]) -> PipelineCommand | None:
        """The file's (or the dataclass) defaults; a quick run evaluates on fewer seeds."""
        command = super().cli_default(argv)
        if "--quick" not in argv and not (command and command.pipeline.quick):
            return command
        base = command.pipeline if command else PipelineConfig()
        untouched = {
            k: v for k, v in QUICK_SEEDS.items() if getattr(base, k) == getattr(PipelineConfig(), k)
        }
        pipeline = dataclasses.replace(base, quick=True, **untouched)
        return cls(pipeline=pipeline, config=command.config if command else None)

    def run(self) -> int:
        from torchctrl.pipeline import run_pipeline

        start = time.perf_counter()
        run_pipeline(self.pipeline)
        print(
            f"pipeline finished in {time.perf_counter() - start:.0f} s; "
            f"report: {self.pipeline.results}/report.md"
        )
        return 0
