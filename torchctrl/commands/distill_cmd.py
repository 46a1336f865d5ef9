"""``torchctrl distill``: distil the CEC into a small MLP (behaviour cloning + DAgger), export
it (TorchScript ``mlp.pt`` + ``torch.export`` ``mlp.pt2``) and compare it with the CEC."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, ClassVar

import tyro

from torchctrl.commands._options import ConfigFileOption, ProgressOption
from torchctrl.distill.config import DistillConfig
from torchctrl.io import check_output_path
from torchctrl.scenario import ConfigError, require_int


@dataclass(frozen=True)
class DistillCommand(ConfigFileOption, ProgressOption):
    """Behaviour cloning on CEC demonstrations (files from 'torchctrl demos', or --collect to
    generate them), then DAgger rounds (the MLP drives the simulator, the CEC labels the
    states it visits). Exports the TorchScript policy (kind 'mlp', frozen) and a torch.export
    program beside it (.pt2), then prints the closed-loop summary of the MLP next to the
    CEC's on the same noise seeds. TensorBoard logs go to LOGDIR/<run name>. A --config file
    holds a DistillConfig (its network as a [network] table)."""

    config_field: ClassVar[str] = "distill"
    demo_files: Annotated[tuple[Path, ...], tyro.conf.Positional] = ()
    """CEC demonstration file(s) from 'torchctrl demos' (or --collect)."""
    collect: bool = False
    """Generate the demonstrations now (every training scenario's plant), instead of files."""
    distill: Annotated[DistillConfig, tyro.conf.arg(name="")] = field(default_factory=DistillConfig)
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
        if self.save_data is not None:
            check_output_path(self.save_data, "save_data")

    def run(self) -> int:
        from torchctrl.distill.run import ratio_line, train_and_export
        from torchctrl.evaluate import print_records
        from torchctrl.scenario import load_scenario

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
