"""``torchctrl gpi``: build and solve the tabular MDP, export the policy, evaluate it."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Annotated, Any, ClassVar

import tyro

from torchctrl.commands._options import ConfigFileOption
from torchctrl.gpi.train import GpiConfig
from torchctrl.io import check_output_path
from torchctrl.scenario import require_int


@dataclass(frozen=True)
class GpiCommand(ConfigFileOption):
    """Build the error-state MDP of a scenario on a grid, solve it with sparse matmuls
    (Gauss–Seidel in time), save a solver checkpoint and the TorchScript policy, and print a
    closed-loop summary on the evaluation scenarios. A --config file holds a GpiConfig
    ([grid], [mdp] and [solver] tables)."""

    config_field: ClassVar[str] = "gpi"
    gpi: Annotated[GpiConfig, tyro.conf.arg(name="")] = field(default_factory=GpiConfig)
    """What to build, solve, export and evaluate."""
    threads: int | None = None
    """torch CPU threads (None: torch's choice)."""
    json: bool = False
    """Print the summary as JSON."""

    def __post_init__(self) -> None:
        if self.threads is not None:
            require_int(self.threads, "threads", 1)
        check_output_path(self.gpi.out, "out", (".pt",))

    def run(self) -> int:
        from torchctrl.gpi.train import train
        from torchctrl.scenario import load_scenario

        load_scenario(self.gpi.scenario)  # a bad name or file fails before the MDP is built
        if self.threads is not None:
            import torch

            torch.set_num_threads(self.threads)
        summary = train(self.gpi)
        if self.json:
            print(json.dumps(summary, indent=2, default=str))
        else:
            print_summary(summary)
        return 0


def print_summary(summary: dict[str, Any]) -> None:
    """The solve, the files written and the closed-loop table of :func:`train`'s summary."""
    solve, grid = summary["solve"], summary["grid"]
    check = solve.get("bellman_residual_float64")
    print(
        f"grid {grid['shape']}×{grid['period']}, {grid['actions']} actions; "
        f"nnz {solve['nnz']:,}; build {solve['build_s']:.2f} s, solve {solve['solve_s']:.2f} s, "
        f"{solve['improvements']} improvements, converged={solve['converged']}, "
        f"Bellman residual {solve['bellman_residual']:.2e}"
        + (f" (float64 check {check:.2e})" if check is not None else "")
    )
    print(
        f"policy → {summary['out']} (mode {summary['mode']}); checkpoint → {summary['checkpoint']}"
    )
    print(
        f"TensorBoard run → {summary['run_dir']}; convergence plot → {summary['convergence_png']}"
    )
    if "table" not in summary:
        return
    print(summary["table"])
    for mode in ("nearest", "lookahead"):
        for scen, m in summary["metrics"].get(mode, {}).items():
            lat = m.get("latency_us") or {}
            print(
                f"  {mode:<9} {scen:<11} single-state call: median "
                f"{lat.get('median', float('nan')):.1f} µs, p95 {lat.get('p95', float('nan')):.1f} µs"
            )
