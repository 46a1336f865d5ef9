"""``torchctrl pipeline``: the main job, from nothing to trained, exported, evaluated policies."""

from __future__ import annotations

import argparse
import time

from torchctrl.pipeline import PipelineConfig, run_pipeline


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    defaults = PipelineConfig()
    parser = subparsers.add_parser(
        "pipeline",
        help="the main job: train GPI and the MLP, evaluate all methods, write the report",
        description=(
            "Solve GPI and export checkpoints/gpi.pt; generate CEC demonstrations and distil "
            "checkpoints/mlp.pt (+ mlp.pt2); evaluate the baseline, CEC, GPI and MLP on both "
            "scenarios in the kinematic simulator and in MuJoCo; write results/report.md, "
            "results/results.json and figures; log to one TensorBoard directory. Stages whose "
            "outputs are up to date are skipped (--force to redo)."
        ),
    )
    parser.add_argument("--scenario", default=defaults.scenario, help="training scenario")
    parser.add_argument("--quick", action="store_true", help="reduced run for CI (minutes)")
    parser.add_argument(
        "--seeds",
        type=int,
        default=None,
        help="kinematic evaluation seeds (default 100; 5 with --quick)",
    )
    parser.add_argument(
        "--mujoco-seeds",
        type=int,
        default=None,
        help="MuJoCo evaluation seeds (default 10; 2 with --quick)",
    )
    parser.add_argument("--first-seed", type=int, default=defaults.first_seed)
    parser.add_argument("--seed", type=int, default=defaults.seed, help="training seed")
    parser.add_argument("--results", default=defaults.results, help="report directory")
    parser.add_argument("--checkpoints", default=defaults.checkpoints, help="checkpoint directory")
    parser.add_argument("--logdir", default=defaults.logdir, help="TensorBoard directory")
    parser.add_argument(
        "--force",
        nargs="*",
        default=None,
        metavar="STAGE",
        help="redo these stages (gpi demos distill evaluate mujoco report); no name: all",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    force: tuple[str, ...] = ()
    if args.force is not None:
        force = tuple(args.force) or ("all",)
    config = PipelineConfig(
        scenario=args.scenario,
        quick=args.quick,
        seeds=args.seeds if args.seeds is not None else (5 if args.quick else 100),
        mujoco_seeds=(
            args.mujoco_seeds if args.mujoco_seeds is not None else (2 if args.quick else 10)
        ),
        first_seed=args.first_seed,
        seed=args.seed,
        results=args.results,
        checkpoints=args.checkpoints,
        logdir=args.logdir,
        force=force,
    )
    start = time.perf_counter()
    run_pipeline(config)
    print(
        f"pipeline finished in {time.perf_counter() - start:.0f} s; report: {config.results}/report.md"
    )
    return 0
