"""``torchctrl distill``: distil the CEC into a small MLP (behaviour cloning + DAgger), export
it (TorchScript ``mlp.pt`` + ``torch.export`` ``mlp.pt2``) and compare it with the CEC."""

from __future__ import annotations

import argparse
from pathlib import Path

from torchctrl.distill.config import DistillConfig, NetworkConfig

DEFAULT_OUT = Path("checkpoints/mlp.pt")


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = subparsers.add_parser(
        "distill",
        help="distil the CEC into a small MLP policy (behaviour cloning + DAgger) and export it",
        description=(
            "Behaviour cloning on CEC demonstrations (files from 'torchctrl demos', or "
            "--collect to generate them), then DAgger rounds (the MLP drives the simulator, "
            "the CEC labels the states it visits). Exports the TorchScript policy (kind 'mlp', "
            "frozen) and a torch.export program beside it (.pt2), then prints the closed-loop "
            "summary of the MLP next to the CEC's on the same noise seeds. TensorBoard logs go "
            "to LOGDIR/<run name>."
        ),
    )
    parser.add_argument(
        "demos",
        nargs="*",
        type=Path,
        help="CEC demonstration file(s) (torchctrl demos); or use --collect",
    )
    parser.add_argument(
        "--collect",
        action="store_true",
        help="generate the demonstrations now (both training scenarios' plants)",
    )
    defaults = DistillConfig()
    parser.add_argument(
        "--dagger-rounds", type=int, default=defaults.dagger_rounds, help="DAgger rounds"
    )
    parser.add_argument("--logdir", type=Path, default=Path("runs"), help="TensorBoard root")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="TorchScript policy file")
    parser.add_argument("--seed", type=int, default=0, help="training seed")
    parser.add_argument(
        "--summary-seeds",
        type=int,
        default=100,
        help="noise seeds 0..N-1 of the final MLP-vs-CEC summary (0 skips it)",
    )
    parser.add_argument(
        "--scenarios",
        default=",".join(defaults.scenarios),
        help="comma list of training scenarios (presets or files); the first is the policy's",
    )
    parser.add_argument(
        "--demo-episodes",
        type=int,
        default=defaults.demo_episodes,
        help="with --collect: demonstration episodes per scenario",
    )
    parser.add_argument(
        "--dagger-seeds",
        type=int,
        default=defaults.dagger_seeds,
        help="MLP rollouts per scenario and DAgger round",
    )
    parser.add_argument(
        "--eval-seeds",
        type=int,
        default=defaults.eval_seeds,
        help="held-out seeds per scenario for the per-round evaluation",
    )
    parser.add_argument("--epochs", type=int, default=defaults.epochs, help="max epochs per phase")
    parser.add_argument(
        "--hidden",
        default=",".join(str(h) for h in defaults.network.hidden),
        help="hidden-layer widths, comma separated",
    )
    parser.add_argument(
        "--teacher-extra-margin",
        type=float,
        default=defaults.teacher_extra_margin,
        help="metres added to the CEC's obstacle back-off for the labelling CEC (0: default CEC)",
    )
    parser.add_argument("--save-data", type=Path, help="also save the aggregated training data")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.set_defaults(func=run)


def _config(args: argparse.Namespace) -> DistillConfig:
    try:
        hidden = tuple(int(h) for h in str(args.hidden).split(",") if h.strip())
    except ValueError as exc:
        from torchctrl.scenario import ConfigError

        raise ConfigError(
            f"hidden: expected comma-separated integers, got {args.hidden!r}"
        ) from exc
    return DistillConfig(
        network=NetworkConfig(hidden=hidden),
        scenarios=tuple(s.strip() for s in str(args.scenarios).split(",") if s.strip()),
        seed=args.seed,
        dagger_rounds=args.dagger_rounds,
        demo_episodes=args.demo_episodes,
        dagger_seeds=args.dagger_seeds,
        eval_seeds=args.eval_seeds,
        epochs=args.epochs,
        teacher_extra_margin=args.teacher_extra_margin,
    )


def run(args: argparse.Namespace) -> int:
    from torchctrl.distill.run import ratio_line, train_and_export
    from torchctrl.evaluate import print_records

    if bool(args.demos) == bool(args.collect):
        raise SystemExit(
            "torchctrl distill: give demonstration file(s) (from 'torchctrl demos') or "
            "--collect, not both and not neither"
        )
    outcome = train_and_export(
        _config(args),
        args.demos or None,
        args.out,
        args.logdir,
        summary_seeds=args.summary_seeds,
        progress=not args.no_progress,
        save_data=args.save_data,
    )
    print(
        f"distilled in {outcome.train_s:.1f} s: {outcome.description}; wrote {outcome.pt}, "
        f"{outcome.pt2} and {outcome.state}" + (f" and {args.save_data}" if args.save_data else "")
    )
    if not outcome.records:
        return 0
    print(f"closed loop on noise seeds 0..{args.summary_seeds - 1} (same noise for both):")
    print_records([r for pair in outcome.records for r in pair])
    for mine, cec in outcome.records:
        print(ratio_line(mine, cec))
    print(f"total {outcome.total_s:.1f} s (distillation {outcome.train_s:.1f} s)")
    return 0
