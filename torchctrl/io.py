"""Atomic file writes, configuration files (TOML/JSON tables → frozen config dataclasses, with
one-line :class:`torchctrl.scenario.ConfigError` messages naming the key) and provenance."""

from __future__ import annotations

import dataclasses
import datetime as _dt
import functools
import json
import os
import subprocess
import tempfile
import tomllib
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar

T = TypeVar("T")


def _config_error(message: str) -> Exception:
    from torchctrl.scenario import ConfigError  # not at the top: torchctrl.scenario imports io

    return ConfigError(message)


def atomic_write(path: str | Path, write: Callable[[Path], object]) -> None:
    """Call ``write(tmp_path)`` then rename onto ``path``, so a crash never leaves half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(Path(tmp))
        # mkstemp creates the file 0600; give it the permissions a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write bytes atomically."""
    atomic_write(path, lambda p: p.write_bytes(data))


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write text (UTF-8) atomically."""
    atomic_write_bytes(path, text.encode())


def atomic_write_json(path: str | Path, obj: Any) -> None:
    """Write indented JSON atomically."""
    atomic_write_text(path, json.dumps(obj, indent=2, default=str) + "\n")


def check_output_path(
    path: str | Path | None, field_name: str, suffixes: Iterable[str] | None = None
) -> None:
    """``ConfigError("field_name: …")`` if ``path`` (None: no output) is a directory, lacks one of
    ``suffixes`` (None: any) or its nearest existing parent is not a directory."""
    if path is None:
        return
    path = Path(path)
    if path.is_dir():
        raise _config_error(f"{field_name}: {path} is a directory; give a file path")
    if suffixes is not None and path.suffix.lower() not in tuple(suffixes):
        raise _config_error(
            f"{field_name}: {path.name!r} must end in {' or '.join(sorted(suffixes))}"
        )
    parent = next((p for p in path.parents if p.exists()), None)
    if parent is not None and not parent.is_dir():
        raise _config_error(f"{field_name}: {parent} is not a directory")


def read_config_file(path: str | Path, what: str = "config file") -> dict[str, Any]:
    """The top-level table of a ``.toml`` or ``.json`` file; else ``ConfigError("what: …")``."""
    path = Path(path)
    if path.suffix not in (".toml", ".json"):
        raise _config_error(f"{what}: expected a .toml or .json file, got {path.name!r}")
    if not path.is_file():
        raise _config_error(f"{what}: {path} does not exist or is not a file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise _config_error(f"{what}: {path} cannot be read as UTF-8 text: {exc}") from exc
    if not text.strip():
        raise _config_error(f"{what}: {path} is empty")
    try:
        data: Any = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except ValueError as exc:  # tomllib.TOMLDecodeError and JSONDecodeError
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise _config_error(f"{what}: {path} is not valid {path.suffix[1:]}: {reason}") from exc
    if not isinstance(data, dict):
        raise _config_error(
            f"{what}: {path} must hold a table/object at the top level, got a {type(data).__name__}"
        )
    return data


def check_keys(data: Mapping[str, Any], known: Iterable[str], where: str) -> None:
    """``ConfigError("where: unknown key(s) […]; known: […]")`` unless every key is known."""
    known = sorted(known)
    unknown = sorted(set(data) - set(known))
    if unknown:
        prefix = f"{where}: " if where else ""
        raise _config_error(f"{prefix}unknown key(s) {unknown}; known: {known}")


def _convert(value: Any, hint: Any, where: str) -> Any:
    """``value`` (parsed TOML/JSON) as the annotated type ``hint``; ConfigError if it is not."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if dataclasses.is_dataclass(hint) and isinstance(hint, type):
        return dataclass_from_dict(hint, value, where)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        return _convert(value, options[0], where) if len(options) == 1 else value
    if origin is Literal:
        if value not in args:
            raise _config_error(f"{where}: must be one of {list(args)}, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise _config_error(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], where) for v in value)
        if args and len(value) != len(args):
            raise _config_error(f"{where}: expected {len(args)} values, got {value!r}")
        return tuple(_convert(v, a, where) for v, a in zip(value, args, strict=True))
    if hint in _SCALARS:
        description, accepts = _SCALARS[hint]
        if not accepts(value):
            raise _config_error(f"{where}: expected {description}, got {value!r}")
        return hint(value) if hint in (float, Path) else value
    return value


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


_SCALARS: dict[Any, tuple[str, Callable[[Any], bool]]] = {
    bool: ("true or false", lambda v: isinstance(v, bool)),
    int: ("an integer", _is_int),
    float: ("a number", lambda v: _is_int(v) or isinstance(v, float)),
    str: ("a string", lambda v: isinstance(v, str)),
    Path: ("a path", lambda v: isinstance(v, str)),
}
"""Annotation → (what the message calls it, which parsed TOML/JSON values it accepts)."""


def dataclass_from_dict(cls: type[T], data: Any, where: str = "") -> T:
    """The dataclass ``cls`` from a parsed TOML/JSON table, each value checked against its
    annotation, unknown keys refused, errors naming the dotted key (``grid.x_points: …``)."""
    if not isinstance(data, Mapping):
        raise _config_error(f"{where or 'config'}: must be a table/object, got {data!r}")
    fields = {f.name for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    check_keys(data, fields, where)
    hints = typing.get_type_hints(cls)
    values = {k: _convert(v, hints[k], f"{where}.{k}" if where else k) for k, v in data.items()}
    return cls(**values)


def load_config(cls: type[T], path: str | Path) -> T:
    """:func:`dataclass_from_dict` on a ``.toml``/``.json`` file; errors start with the file."""
    from torchctrl.scenario import ConfigError

    data = read_config_file(path)
    try:
        return dataclass_from_dict(cls, data)
    except ConfigError as exc:
        raise _config_error(f"{path}: {exc}") from None


def git_commit() -> str | None:
    """The current git commit (with ``-dirty`` if the tree has changes), or None outside git."""
    where = Path(__file__).resolve().parent
    git = functools.partial(subprocess.run, cwd=where, capture_output=True, text=True, timeout=10)
    try:
        commit = git(["git", "rev-parse", "HEAD"])
        if commit.returncode != 0:
            return None
        dirty = git(["git", "status", "--porcelain", "--untracked-files=no"]).stdout.strip()
        return commit.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return None


def provenance() -> dict[str, Any]:
    """What every artifact records: torchctrl version, git commit, UTC date, library versions."""
    import torch

    from torchctrl import __version__

    return {
        "torchctrl_version": __version__,
        "git_commit": git_commit(),
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "torch_version": torch.__version__,
    }


def plain_config(obj: Any) -> Any:
    """A JSON-ready copy of a (nested) config dataclass (tuples as lists, paths as strings)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: plain_config(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [plain_config(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def config_markdown(config: Any) -> str:
    """A ``| key | value |`` Markdown table of a config (``to_dict()`` or a mapping)."""
    lines = ["| key | value |", "| --- | --- |"]

    def walk(prefix: str, obj: Any) -> None:
        if isinstance(obj, Mapping):
            for key, value in obj.items():
                walk(f"{prefix}.{key}" if prefix else str(key), value)
        else:
            lines.append(f"| {prefix} | `{obj}` |")

    walk("", config if isinstance(config, Mapping) else config.to_dict())
    return "\n".join(lines)
