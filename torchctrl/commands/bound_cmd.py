"""``torchctrl bound``: the noise-free optimum and the perfect-information lower bound."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from torchctrl.bound import BoundConfig
from torchctrl.io import check_output_path


@dataclass(frozen=True)
class BoundCommand:
    """Solve one CasADi/IPOPT NLP over the whole episode with the robot disc kept clear of
    every obstacle: once without noise (the noise-free optimum) and once per noise draw
    knowing that draw (the perfect-information, or clairvoyant, lower bound on the expected
    mean stage cost of any non-anticipative policy; docs/bound.md). Prints a table, or JSON."""

    bound: Annotated[BoundConfig, tyro.conf.arg(name="")] = field(default_factory=BoundConfig)
    """The scenario, the draws and the solver."""
    json: bool = False
    """Print the result as JSON."""
    out: Path | None = None
    """Also write the JSON result to this file."""

    def __post_init__(self) -> None:
        self.bound.load_scenario()  # a bad scenario fails before any solve
        if self.out is not None:
            check_output_path(self.out, "out", (".json",))

    def run(self) -> int:
        from torchctrl.bound import compute_bound, format_bound_table

        result = compute_bound(self.bound)
        print(result.to_json() if self.json else format_bound_table(result))
        if self.out is not None:
            result.save(self.out)
        return 0
