"""``torchctrl pipeline``: the main job, from nothing to trained, exported, evaluated policies."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Annotated, ClassVar

import tyro

from torchctrl.commands._options import ConfigFileOption
from torchctrl.pipeline import PipelineConfig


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

    def run(self) -> int:
        from torchctrl.pipeline import run_pipeline
        from torchctrl.pipeline.config import output_dirs

        start = time.perf_counter()
        run_pipeline(self.pipeline)
        print(
            f"pipeline finished in {time.perf_counter() - start:.0f} s; "
            f"report: {output_dirs(self.pipeline).results / 'report.md'}"
        )
        return 0
