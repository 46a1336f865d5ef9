"""``torchctrl finetune``: closed-loop fine-tuning of a distilled MLP, exported as a policy."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from torchctrl.commands._options import ProgressOption
from torchctrl.distill.finetune import FinetuneConfig
from torchctrl.io import check_output_path
from torchctrl.scenario import ConfigError, load_scenario


@dataclass(frozen=True)
class FinetuneCommand(ProgressOption):
    """Start from a distilled network (its .state.pt, written beside mlp.pt by 'torchctrl
    distill') and minimise the closed-loop mean stage cost plus a collision barrier by
    backpropagating through the simulator over batches of noise draws. After every few
    updates the policy is checked on held-out seeds in the exact simulator; a policy that
    collides there is never kept. Exports the kept network as a TorchScript policy (+ .pt2)."""

    start: Path = Path("checkpoints/mlp.state.pt")
    """The distilled network to start from (a ``.state.pt`` file)."""
    out: Path = Path("checkpoints/mlp_finetuned.pt")
    """The exported TorchScript policy (``.pt2`` and ``.state.pt`` are written beside it)."""
    finetune: Annotated[FinetuneConfig, tyro.conf.arg(name="")] = field(
        default_factory=FinetuneConfig
    )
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
        from torchctrl.distill.finetune import finetune_and_export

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
        return 0
