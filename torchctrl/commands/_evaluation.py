"""What the evaluating commands (``eval``, ``cec``) share: their options and their outputs."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torchctrl.commands._options import SeedRange
from torchctrl.io import atomic_write_json, check_output_path, plain_config, provenance
from torchctrl.scenario import ConfigError, Scenario, load_scenario
from torchctrl.sim import Rollout


@dataclass(frozen=True)
class EvaluationOptions(SeedRange):
    """Where a policy is evaluated and what is written (checked before the evaluation runs)."""

    scenario: tuple[str, ...] = ("seed", "course2025")
    """Scenarios to evaluate on, each a preset name or a TOML/JSON scenario file."""
    json: bool = False
    """Print the records as JSON instead of the table."""
    out: Path | None = None
    """Also write the JSON record (with the configuration and provenance) to this file."""
    plot: Path | None = None
    """Write trajectory PNGs: PATH with the scenario name added before the suffix."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.scenario:
            raise ConfigError("scenario: give at least one preset name or scenario file")
        if self.out is not None:
            check_output_path(self.out, "out")
        if self.plot is not None:
            check_output_path(self.plot, "plot", (".png",))

    def scenarios(self) -> list[Scenario]:
        """The scenarios, loaded (a bad name or file fails here, before any work)."""
        return [load_scenario(spec) for spec in self.scenario]


def write_outputs(
    options: EvaluationOptions,
    scenarios: Sequence[Scenario],
    records: Sequence[dict[str, Any]],
    rollouts: Sequence[Rollout],
    extra: Mapping[str, Any] | None = None,
) -> None:
    """``--out``: the records with the command's configuration and provenance;
    ``--plot``: one trajectory PNG per scenario."""
    if options.out:
        atomic_write_json(
            options.out,
            {
                "config": plain_config(options),
                **dict(extra or {}),
                "records": list(records),
                "provenance": provenance(),
            },
        )
    if options.plot:
        from torchctrl.plotting import plot_trajectories

        plot = options.plot
        for scenario, rollout, record in zip(scenarios, rollouts, records, strict=True):
            target = plot.with_name(f"{plot.stem}_{scenario.name}{plot.suffix}")
            plot_trajectories(
                scenario, rollout, target, title=f"{record['policy']} on {scenario.name}"
            )
            if not options.json:
                print(f"wrote {target}")
