"""``torchctrl scenario``: show a preset or scenario file, or write one to start from."""

from __future__ import annotations

import argparse

from torchctrl.scenario import PRESETS, load_scenario


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = subparsers.add_parser(
        "scenario",
        help="show a scenario (preset or file) as JSON, or save it to a .toml/.json file",
        description=(
            "Show a scenario, or write it to a file to edit. A scenario file may start with "
            f'base = "seed" and override only what differs. Presets: {", ".join(PRESETS)}.'
        ),
    )
    parser.add_argument("scenario", nargs="?", default="seed", help="preset name or file")
    parser.add_argument("--save", metavar="PATH", help="write it to PATH (.toml or .json)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario)
    if args.save:
        scenario.to_file(args.save)
        print(f"wrote {args.save}")
    else:
        print(scenario.to_json())
    return 0
