"""``torchctrl demos``: closed-loop CEC demonstrations for distillation, in one file."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, ClassVar

import tyro

from torchctrl.cec.demos import DemoConfig
from torchctrl.commands._options import ConfigFileOption, ProgressOption
from torchctrl.io import check_output_path


@dataclass(frozen=True)
class DemosCommand(ConfigFileOption, ProgressOption):
    """Run closed-loop CEC episodes from perturbed initial states and phases, optionally with
    DART noise on the executed controls, and save every visited state with its CEC control,
    plan, status and solve time in one .pt file (see torchctrl.cec.demos for the format; load
    it with torchctrl.cec.demos.load_demos). A --config file holds a DemoConfig (its CEC as a
    [cec] table)."""

    config_field: ClassVar[str] = "demos"
    demos: Annotated[DemoConfig, tyro.conf.arg(name="")] = field(default_factory=DemoConfig)
    """What to generate."""
    out: Path = Path("data/cec_demos.pt")
    """Output file (.pt)."""

    def __post_init__(self) -> None:
        check_output_path(self.out, "out", (".pt",))

    def run(self) -> int:
        from torchctrl.cec.demos import generate_demos
        from torchctrl.scenario import load_scenario

        load_scenario(self.demos.scenario)  # a bad name or file fails before the workers start
        demos = generate_demos(self.demos, out=self.out, progress=self.progress)
        s = demos.summary
        print(
            f"wrote {self.out}: {s['samples']} labelled states from {s['episodes']} episodes in "
            f"{s['wall_s']:.1f} s ({s['states_per_s']:.0f} states/s on {s['workers']} workers; "
            f"{s['projected_states_per_s']:.0f}/s projected on dedicated cores); "
            f"solve median {s['solve_ms']['median']:.2f} ms, p95 {s['solve_ms']['p95']:.2f} ms; "
            f"statuses {json.dumps(s['status_counts'])}; DART samples {s['dart_samples']}"
        )
        return 0
