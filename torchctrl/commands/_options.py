"""Options that several commands share, each defined once: ``--progress/--no-progress``,
``--config FILE``, and the evaluation seeds ``--first-seed F --seeds N``."""

from __future__ import annotations

import typing
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from torchctrl.scenario import require_int


@dataclass(frozen=True)
class ProgressOption:
    progress: bool = True
    """Show progress bars (tqdm, on stderr)."""


@dataclass(frozen=True)
class SeedRange:
    """The evaluation noise seeds first_seed … first_seed + seeds − 1."""

    first_seed: int = 0
    """First evaluation noise seed."""
    seeds: int = 20
    """Number of evaluation noise seeds (first_seed … first_seed + seeds − 1)."""

    def __post_init__(self) -> None:
        require_int(self.first_seed, "first_seed", 0)
        require_int(self.seeds, "seeds", 1)

    @property
    def seed_list(self) -> list[int]:
        return list(range(self.first_seed, self.first_seed + self.seeds))


@dataclass(frozen=True)
class ConfigFileOption:
    """A training command whose library configuration (the field named by
    :attr:`config_field`) can come from a TOML/JSON file."""

    config: Path | None = None
    """Read this command's configuration from a TOML or JSON file (its keys are the field
    names, nested configurations are tables; unknown keys are refused). Flags given on the
    command line override the file."""

    config_field: ClassVar[str]
    """The field that the file fills."""

    @classmethod
    def cli_default(cls, argv: Sequence[str]) -> Any:
        """The defaults the flags in ``argv`` override: those of the ``--config`` file if
        ``argv`` names one, else the dataclass defaults (None)."""
        from torchctrl.io import load_config

        path = option_value(argv, "--config")
        if path is None:
            return None
        hint = typing.get_type_hints(cls)[cls.config_field]
        library = load_config(hint, path)
        return cls(**{cls.config_field: library, "config": Path(path)})


def option_value(argv: Sequence[str], flag: str) -> str | None:
    """The value of ``flag`` in ``argv`` (``flag VALUE`` or ``flag=VALUE``; the last wins)."""
    value = None
    for i, token in enumerate(argv):
        if token == flag and i + 1 < len(argv):
            value = argv[i + 1]
        elif token.startswith(flag + "="):
            value = token[len(flag) + 1 :]
    return value
