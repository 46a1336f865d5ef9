"""``torchctrl gpi``: build and solve the tabular MDP, export the policy, evaluate it."""

from __future__ import annotations

import argparse
import dataclasses
import json
from typing import Any

from torchctrl.gpi.train import GpiConfig, config_from_file, train


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = subparsers.add_parser(
        "gpi",
        help="solve the discretised stochastic MDP (GPI/VI/PI) and export the tabular policy",
        description=(
            "Build the error-state MDP of a scenario on a grid (defaults: 29×29×20×100 states, "
            "25 actions), solve it with sparse matmuls (Gauss–Seidel in time), save a solver "
            "checkpoint and the TorchScript policy, and print a closed-loop summary on both "
            "scenarios. Flags override the config file, which overrides the defaults."
        ),
    )
    parser.add_argument(
        "--config",
        metavar="FILE",
        help="a .toml/.json GpiConfig ([grid], [mdp], [solver] sections)",
    )
    parser.add_argument(
        "--scenario", help="scenario preset or file the MDP is built on (default seed)"
    )
    parser.add_argument(
        "--grid", metavar="NX,NY,NTHETA", help="grid points per axis, e.g. 29,29,20"
    )
    parser.add_argument(
        "--grading", type=float, help="non-uniform position axes: > 0 is denser near 0"
    )
    parser.add_argument(
        "--xy-range",
        type=float,
        metavar="R",
        help="position-error axes over [−R, R] m (default 3, the report's grid)",
    )
    parser.add_argument("--method", choices=("gpi", "vi", "pi"), help="solver (default gpi)")
    parser.add_argument("--gamma", type=float, help="discount factor (default 0.95)")
    parser.add_argument("--tol", type=float, help="Bellman-residual tolerance (default 1e-3)")
    parser.add_argument(
        "--eval-sweeps", type=int, help="GPI evaluation sweeps per improvement (default 2)"
    )
    parser.add_argument("--max-sweeps", type=int, help="cap on improvement sweeps (default 100)")
    parser.add_argument(
        "--precision", choices=("mixed", "float32", "float64"), help="backup arithmetic"
    )
    parser.add_argument(
        "--lookahead", action="store_true", default=None, help="export the one-step lookahead mode"
    )
    parser.add_argument(
        "--nearest", dest="lookahead", action="store_false", help="export the nearest-cell mode"
    )
    parser.add_argument(
        "--lookahead-margin",
        type=float,
        help="lookahead collision back-off in m (default 0.08 = 2σ)",
    )
    parser.add_argument(
        "--eval-seeds", type=int, help="closed-loop noise seeds (0 skips the evaluation)"
    )
    parser.add_argument("--device", help="cpu or cuda")
    parser.add_argument("--logdir", help="TensorBoard root (default runs)")
    parser.add_argument("--run-name", help="run directory name under --logdir")
    parser.add_argument("--out", help="exported policy (default checkpoints/gpi.pt)")
    parser.add_argument("--checkpoint", help="solver checkpoint path (default <out>.state.pt)")
    parser.add_argument(
        "--resume", metavar="CKPT", help="resume from a solver checkpoint (same grid/scenario)"
    )
    parser.add_argument("--seed", type=int, help="run seed (evaluation noise seeds start here)")
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.set_defaults(func=run)


def config_from_args(args: argparse.Namespace) -> GpiConfig:
    """Defaults ← config file ← flags."""
    config = config_from_file(args.config) if args.config else GpiConfig()
    top: dict[str, object] = {}
    for flag, name in (
        ("scenario", "scenario"),
        ("device", "device"),
        ("logdir", "logdir"),
        ("run_name", "run_name"),
        ("out", "out"),
        ("checkpoint", "checkpoint"),
        ("resume", "resume"),
        ("seed", "seed"),
        ("eval_seeds", "eval_seeds"),
        ("lookahead", "lookahead"),
        ("lookahead_margin", "lookahead_margin"),
    ):
        value = getattr(args, flag)
        if value is not None:
            top[name] = value
    if args.no_progress:
        top["progress"] = False
    grid_changes: dict[str, Any] = {}
    if args.grid:
        from torchctrl.scenario import ConfigError

        try:
            nx, ny, nt = (int(v) for v in args.grid.split(","))
        except ValueError as exc:
            raise ConfigError(
                f"grid: expected NX,NY,NTHETA (three integers), got {args.grid!r}"
            ) from exc
        grid_changes.update(x_points=nx, y_points=ny, theta_bins=nt)
    if args.grading is not None:
        grid_changes["grading"] = args.grading
    if args.xy_range is not None:
        grid_changes["x_range"] = (-args.xy_range, args.xy_range)
        grid_changes["y_range"] = (-args.xy_range, args.xy_range)
    solver_changes = {
        name: getattr(args, name)
        for name in ("method", "gamma", "tol", "eval_sweeps", "max_sweeps", "precision")
        if getattr(args, name) is not None
    }
    if grid_changes:
        top["grid"] = dataclasses.replace(config.grid, **grid_changes)
    if solver_changes:
        top["solver"] = dataclasses.replace(config.solver, **solver_changes)
    return config.replace(**top)


def run(args: argparse.Namespace) -> int:
    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)
    config = config_from_args(args)
    summary = train(config)
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
        return 0
    solve = summary["solve"]
    print(
        f"grid {summary['grid']['shape']}×{summary['grid']['period']}, {summary['grid']['actions']} actions; "
        f"nnz {solve['nnz']:,}; build {solve['build_s']:.2f} s, solve {solve['solve_s']:.2f} s, "
        f"{solve['improvements']} improvements, converged={solve['converged']}, "
        f"Bellman residual {solve['bellman_residual']:.2e}"
        + (
            f" (float64 check {solve['bellman_residual_float64']:.2e})"
            if "bellman_residual_float64" in solve
            else ""
        )
    )
    print(
        f"policy → {summary['out']} (mode {summary['mode']}); checkpoint → {summary['checkpoint']}"
    )
    print(
        f"TensorBoard run → {summary['run_dir']}; convergence plot → {summary['convergence_png']}"
    )
    if "table" in summary:
        print(summary["table"])
        for mode in ("nearest", "lookahead"):
            if mode in summary["metrics"]:
                for scen, m in summary["metrics"][mode].items():
                    lat = m.get("latency_us") or {}
                    print(
                        f"  {mode:<9} {scen:<11} single-state call: median {lat.get('median', float('nan')):.1f} µs, p95 {lat.get('p95', float('nan')):.1f} µs"
                    )
    return 0
