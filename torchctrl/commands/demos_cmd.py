"""``torchctrl demos``: closed-loop CEC demonstrations for distillation, in one file."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from torchctrl.cec.demos import DemoConfig, generate_demos
from torchctrl.commands.cec_cmd import add_cec_arguments, cec_config_from_args


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    defaults = DemoConfig()
    parser = subparsers.add_parser(
        "demos",
        help="generate CEC demonstrations (states labelled with CEC controls) for distillation",
        description=(
            "Run closed-loop CEC episodes from perturbed initial states and phases, optionally "
            "with DART noise on the executed controls, and save every visited state with its "
            "CEC control, plan, status and solve time in one .pt file (see "
            "torchctrl.cec.demos for the format; load it with torchctrl.cec.demos.load_demos)."
        ),
    )
    parser.add_argument("--scenario", default=defaults.scenario, help="preset or scenario file")
    parser.add_argument("--episodes", type=int, default=defaults.episodes)
    parser.add_argument("--steps", type=int, default=defaults.steps, help="steps per episode")
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--workers", type=int, default=defaults.workers, help="processes")
    parser.add_argument("--init-pos-std", type=float, default=defaults.init_pos_std)
    parser.add_argument("--init-heading-std", type=float, default=defaults.init_heading_std)
    parser.add_argument("--fixed-phase", action="store_true", help="start every episode at k = 0")
    parser.add_argument(
        "--dart-std",
        type=float,
        nargs=2,
        default=list(defaults.dart_std),
        metavar=("V", "W"),
        help="std of the executed-control noise (v, ω) in DART episodes",
    )
    parser.add_argument(
        "--dart-fraction", type=float, default=defaults.dart_fraction, help="0 disables DART"
    )
    parser.add_argument(
        "--out", type=Path, default=Path("data/cec_demos.pt"), help="output file (.pt)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_cec_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = DemoConfig(
        scenario=args.scenario,
        episodes=args.episodes,
        steps=args.steps,
        seed=args.seed,
        random_phase=not args.fixed_phase,
        init_pos_std=args.init_pos_std,
        init_heading_std=args.init_heading_std,
        dart_std=tuple(args.dart_std),
        dart_fraction=args.dart_fraction,
        workers=args.workers,
        cec=cec_config_from_args(args),
    )
    demos = generate_demos(cfg, out=args.out, progress=not args.no_progress)
    s = demos.summary
    print(
        f"wrote {args.out}: {s['samples']} labelled states from {s['episodes']} episodes in "
        f"{s['wall_s']:.1f} s ({s['states_per_s']:.0f} states/s on {s['workers']} workers; "
        f"{s['projected_states_per_s']:.0f}/s projected on dedicated cores); "
        f"solve median {s['solve_ms']['median']:.2f} ms, p95 {s['solve_ms']['p95']:.2f} ms; "
        f"statuses {json.dumps(s['status_counts'])}; DART samples {s['dart_samples']}"
    )
    return 0
