"""``torchctrl scenario``: show a preset or scenario file, or write one to start from."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from torchctrl.io import check_output_path


@dataclass(frozen=True)
class ScenarioCommand:
    """Show a scenario as JSON, or write it to a .toml/.json file to edit. A scenario file may
    start with base = "seed" and override only what differs."""

    scenario: Annotated[str, tyro.conf.Positional] = "seed"
    """A preset name (``torchctrl.scenario.PRESETS``: seed, course2025) or a TOML/JSON
    scenario file."""
    save: Path | None = None
    """Write the scenario to this file (.toml or .json) instead of printing it."""

    def __post_init__(self) -> None:
        if self.save is not None:
            check_output_path(self.save, "save", (".toml", ".json"))

    def run(self) -> int:
        from torchctrl.scenario import load_scenario

        scenario = load_scenario(self.scenario)
        if self.save:
            scenario.to_file(self.save)
            print(f"wrote {self.save}")
        else:
            print(scenario.to_json())
        return 0
