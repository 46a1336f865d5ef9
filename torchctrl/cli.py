"""The ``torchctrl`` command line, parsed by ``tyro`` from the dataclasses of
:mod:`torchctrl.commands` (nested configurations as ``--cec.horizon`` and so on).

Every user error (parser, validation, scenario, policy or missing file) ends the command with
one line ``torchctrl: <message>`` on stderr and exit code 2 before any work starts; Ctrl-C
with one line and exit code 130.
"""

from __future__ import annotations

import contextlib
import io
import re
import sys
from collections.abc import Sequence
from typing import Annotated, Any, Union

from torchctrl import __version__
from torchctrl.export import PolicyFileError
from torchctrl.scenario import ConfigError

COMMANDS: dict[str, str] = dict(
    pipeline="the main job: train GPI and the MLP, evaluate all methods, write the report",
    eval="evaluate a policy (built-in or exported .pt file) in the kinematic simulator",
    gpi="solve the discretised stochastic MDP (GPI/VI/PI) and export the tabular policy",
    cec="run the receding-horizon CEC (CasADi) closed loop and print the results table",
    demos="generate CEC demonstrations (states labelled with CEC controls) for distillation",
    distill="distil the CEC into a small MLP policy (behaviour cloning + DAgger) and export it",
    mujoco="evaluate an exported policy file on the MuJoCo differential-drive robot",
    bound="the noise-free optimum and the perfect-information lower bound of a scenario",
    finetune="fine-tune a distilled MLP by gradient descent through the closed loop, export it",
    imitate="distil a policy file (e.g. gpi.pt) into the MLP (behaviour cloning + DAgger)",
    family="train one network on many random scenarios, or export it for a given scenario",
    scenario="show a scenario (preset, file or random) as JSON, or save it to a .toml/.json file",
)
"""Subcommand name → its line in the command list; its dataclass is
``torchctrl.commands.<Name>Command``."""

DESCRIPTION = (
    "Stochastic optimal control of a differential-drive robot tracking a periodic reference "
    "among obstacles. Run 'torchctrl COMMAND --help' for a command's options."
)


class UsageError(Exception):
    """The command line was refused by the parser (the message is one line)."""


_RULE = re.compile(r"[─━═\-+ ]+(.*[─━═\-+])?")
"""A box border or a horizontal rule (possibly with a title in it), corners stripped."""


def _one_line(box: str, command: str | None) -> str:
    """tyro's parse error as one line: its first block of text without the title, borders
    and rules (a value error's list of attempted types left out), and for a parse error a
    pointer to the command's ``--help``."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", box)
    rows = [line.strip().strip("│╭╮╰╯|+").strip() for line in text.splitlines()]
    rows = [row for row in rows if row]
    blocks: list[list[str]] = [[]]
    for row in rows:
        if _RULE.fullmatch(row):
            blocks.append([])
        else:
            blocks[-1].append(row)
    if rows and not _RULE.fullmatch(rows[0]):
        blocks = blocks[1:]  # plain text (no box): the first block is the title
    first = next((block for block in blocks if block), [])
    message = " ".join(" ".join(first).split()).split(" Got errors:")[0]
    message = re.sub(r"^Error parsing [\w.\-]+: (?=[\w.]+: )", "", message)
    message = re.sub(r"\s+\.$", ".", message) or "invalid command line"
    if "For full helptext, run" not in text:
        return message
    return message + f" (see 'torchctrl {command + ' ' if command else ''}--help')"


def _parse(argv: Sequence[str]) -> Any:
    """The command dataclass for ``argv``; None if help was printed."""
    import tyro

    from torchctrl import commands

    name = argv[0] if argv else None
    options = []
    for command, summary in COMMANDS.items():
        cls = getattr(commands, f"{command.capitalize()}Command")
        settings: dict[str, Any] = {"description": summary if command != name else None}
        if command == name and hasattr(cls, "cli_default"):
            default = cls.cli_default(argv[1:])  # a --config file's values, or None
            if default is not None:
                settings["default"] = default
        options.append(Annotated[cls, tyro.conf.subcommand(command, **settings)])
    union: Any = Union[tuple(options)]  # noqa: UP007
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            parsed = tyro.cli(union, args=list(argv), prog="torchctrl", description=DESCRIPTION)
    except SystemExit as exc:
        if exc.code in (0, None):
            return None
        command = name if name in COMMANDS else None
        raise UsageError(_one_line(captured.getvalue(), command)) from None
    sys.stderr.write(captured.getvalue())
    return parsed


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``torchctrl ARGV``; returns the exit code (0, 2 for a user error, 130 for Ctrl-C)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--version"]:
        print(f"torchctrl {__version__}")
        return 0
    try:
        command = _parse(argv)
        return 0 if command is None else int(command.run() or 0)
    except KeyboardInterrupt:
        print("torchctrl: interrupted", file=sys.stderr)
        return 130
    except (UsageError, ConfigError, PolicyFileError) as exc:
        message = str(exc)
    except (FileNotFoundError, IsADirectoryError, PermissionError) as exc:
        message = f"{exc.filename}: {exc.strerror}" if exc.filename else str(exc)
    print(f"torchctrl: {' '.join(message.split())}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
