"""The ``torchctrl`` command line: one subcommand per job.

Each subcommand lives in a module listed in :data:`COMMAND_MODULES`; the module exposes
``register(subparsers)`` which adds its parser and sets ``func`` (called with the parsed
arguments, returning an exit code).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

__all__ = ["main", "build_parser", "COMMAND_MODULES"]

COMMAND_MODULES: tuple[str, ...] = (
    "torchctrl.commands.pipeline_cmd",
    "torchctrl.commands.eval_cmd",
    "torchctrl.commands.gpi_cmd",
    "torchctrl.commands.cec_cmd",
    "torchctrl.commands.demos_cmd",
    "torchctrl.commands.distill_cmd",
    "torchctrl.commands.mujoco_cmd",
    "torchctrl.commands.scenario_cmd",
)
"""Modules that each contribute one subcommand."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="torchctrl",
        description=(
            "Stochastic optimal control of a differential-drive robot tracking a periodic "
            "reference among obstacles. Run 'torchctrl COMMAND --help' for a command's options."
        ),
    )
    from torchctrl import __version__

    parser.add_argument("--version", action="version", version=f"torchctrl {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module_name in COMMAND_MODULES:
        importlib.import_module(module_name).register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from torchctrl.scenario import ConfigError

    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"torchctrl: configuration error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
