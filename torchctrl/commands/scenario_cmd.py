"""``torchctrl scenario``: show a preset or scenario file, or write one to start from."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from torchctrl.io import check_output_path

RANDOM = "random"
"""The scenario argument that asks for a random scenario."""


@dataclass(frozen=True)
class ScenarioCommand:
    """Show a scenario as JSON, or write it to a .toml/.json file to edit. A scenario file may
    start with base = "seed" and override only what differs. 'torchctrl scenario random
    --seed N [--obstacles K] [--noise-scale S]' draws a random scenario (a whole-period
    Lissajous, 0–4 obstacles beside the path, a clear start, σ 0.5–2× the default)."""

    scenario: Annotated[str, tyro.conf.Positional] = "seed"
    """A preset name (``torchctrl.scenario.PRESETS``: seed, course2025), a TOML/JSON
    scenario file, or ``random``."""
    seed: int = 0
    """With ``random``: the generator's seed (the same seed gives the same scenario)."""
    obstacles: int | None = None
    """With ``random``: the number of obstacles, 0–4 (None: drawn from the seed)."""
    noise_scale: float | None = None
    """With ``random``: σ as a multiple of the default (None: drawn in 0.5–2)."""
    save: Path | None = None
    """Write the scenario to this file (.toml or .json) instead of printing it."""

    def __post_init__(self) -> None:
        if self.scenario == RANDOM:
            from torchctrl.random_scenario import RandomScenarioConfig

            RandomScenarioConfig(
                seed=self.seed, obstacles=self.obstacles, noise_scale=self.noise_scale
            )
        if self.save is not None:
            check_output_path(self.save, "save", (".toml", ".json"))

    def run(self) -> int:
        from torchctrl.random_scenario import random_scenario
        from torchctrl.scenario import load_scenario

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
