"""Configs as files: TOML documents mapped onto (nested) dataclasses. Unknown keys are
rejected, every value is checked against its field's type (an `int` field takes no 1.5, no
"abc" and no `true`; a `float` field only finite numbers; a `tuple[float, float, float]` field
exactly three of them) and against the bounds a field declares with
`Annotated[int, Range(ge=1)]` or `Annotated[tuple[int, ...], NonEmpty()]`; each error is one
line naming the dotted key. The configs of the documented commands ship inside the package
(`SHIPPED`, the checkout's configs/): a path that names none of the user's files is looked up
there by its file name, so that `configs/experiment-quickstart.toml` works from any folder
after `pip install`."""

from __future__ import annotations

import dataclasses
import math
import os
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import tomllib

T = TypeVar("T")


class ConfigError(ValueError):
    pass


# The most gradient steps, epochs or environment steps a config may ask for: far beyond any run
# (robomimic's longest are a few million steps), low enough that a typo is refused, not run.
MAX_STEPS = 10**9


@dataclasses.dataclass(frozen=True)
class Range:
    """Bounds of a numeric field (or of each element of a tuple field)."""

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None

    def check(self, key: str, value: float) -> None:
        for bound, ok, word in (
            (self.ge, lambda b: value >= b, ">="),
            (self.gt, lambda b: value > b, ">"),
            (self.le, lambda b: value <= b, "<="),
            (self.lt, lambda b: value < b, "<"),
        ):
            if bound is not None and not ok(bound):
                shown = int(bound) if float(bound).is_integer() else f"{bound:g}"  # 4294967295, not 4.29497e+09
                raise ConfigError(f"{key} must be {word} {shown}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class NonEmpty:
    """A tuple field that must hold at least one element."""

    def check(self, key: str, value: tuple) -> None:
        if not value:
            raise ConfigError(f"{key} must name at least one value, got an empty list")


@dataclasses.dataclass(frozen=True)
class Unique:
    """A tuple field whose elements all differ (a seed listed twice would train, and count, twice)."""

    def check(self, key: str, value: tuple) -> None:
        twice = sorted({v for v in value if value.count(v) > 1}, key=repr)
        if twice:
            raise ConfigError(f"{key} must list each value once, got {list(twice)} more than once")


_WORDS = {int: "an integer", float: "a finite number", bool: "true or false", str: "a string"}


def _typed(key: str, hint: Any, value: Any) -> Any:
    """`value` as field type `hint` requires (lists become tuples), or a ConfigError."""
    extras = ()
    if typing.get_origin(hint) is typing.Annotated:
        hint, *extras = typing.get_args(hint)
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in args if a is not type(None)]
        hint = options[0] if len(options) == 1 else Any
        origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key} must be a list, got {value!r}")
        fixed = bool(args) and args[-1] is not Ellipsis  # tuple[float, float, float]: exactly that many
        if fixed and len(value) != len(args):
            raise ConfigError(f"{key} must hold {len(args)} values, got {len(value)}: {list(value)!r}")
        value = tuple(_typed(f"{key}[{i}]", args[i] if fixed else (args[0] if args else Any), v) for i, v in enumerate(value))
    elif origin is dict or hint is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key} must be a table, got {value!r}")
    elif origin is list or hint is list:
        if not isinstance(value, list):
            raise ConfigError(f"{key} must be a list, got {value!r}")
    elif origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{key} must be one of {list(args)}, got {value!r}")
    elif hint in _WORDS:
        ok = isinstance(value, hint) and not (hint is not bool and isinstance(value, bool))
        if hint is float and isinstance(value, int) and not isinstance(value, bool):
            value, ok = float(value), True
        if hint is float and ok and not math.isfinite(value):
            ok = False
        if not ok:
            raise ConfigError(f"{key} must be {_WORDS[hint]}, got {value!r}")
    elif hint is Path:
        if not isinstance(value, (str, Path)):
            raise ConfigError(f"{key} must be a path (a string), got {value!r}")
    for extra in extras:
        if isinstance(extra, (NonEmpty, Unique)):
            extra.check(key, value)
        elif isinstance(extra, Range) and value is not None:  # None: an optional field left unset
            for i, v in enumerate(value if isinstance(value, tuple) else (value,)):
                extra.check(key if not isinstance(value, tuple) else f"{key}[{i}]", v)
    return value


def from_dict(cls: type[T], values: dict[str, Any], where: str = "") -> T:
    """Build dataclass `cls` from a mapping; nested dataclass fields take tables."""
    if not isinstance(values, dict):
        raise ConfigError(f"{where or 'config'}: expected a table, got {type(values).__name__}")
    hints = typing.get_type_hints(cls, include_extras=True)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ConfigError(f"{where or 'config'}: unknown key(s) {unknown}; known: {sorted(fields)}")
    kwargs = {}
    for name, value in values.items():
        hint = hints[name]
        key = f"{where}.{name}" if where else name
        if dataclasses.is_dataclass(hint):
            kwargs[name] = from_dict(hint, value, key)
        else:
            kwargs[name] = _typed(key, hint, value)
    return cls(**kwargs)


def to_dict(obj) -> dict[str, Any]:
    return dataclasses.asdict(obj)


SHIPPED = Path(__file__).parent / "configs"


def shipped() -> dict[str, Path]:
    """The configs that ship with qsgf, by name (the file name without .toml)."""
    return {p.stem: p for p in sorted(SHIPPED.glob("*.toml"), key=lambda p: p.stem)}


def locate(path: str | os.PathLike) -> Path:
    """The config file `path` names: the user's file where one exists, else the shipped config
    of that name (`configs/rl-lowdim.toml`, `rl-lowdim.toml` or `rl-lowdim`)."""
    given = Path(path)
    if given.exists():
        return given
    name = given.name.removesuffix(".toml")
    if name in shipped() and (given.parent == Path(".") or given.parent.name == "configs"):
        return shipped()[name]
    raise ConfigError(f"config file {given} does not exist (and qsgf ships no config {name!r}: `qsgf config list` names those it does)")


def load(cls: type[T], path: str | os.PathLike, overrides: dict[str, Any] | None = None) -> T:
    """Read a TOML file (`locate`) into `cls`; `overrides` maps dotted keys ("train.epochs") to
    values, or keys to tables of them, which merge into the file's tables key by key."""
    path = locate(path)
    if path.is_dir():
        raise ConfigError(f"config file {path} is a directory, not a TOML file")
    if not path.is_file():
        raise ConfigError(f"config file {path} is not a regular file (a device, a pipe or a socket): give a TOML file")
    try:
        values = tomllib.loads(path.read_text(encoding="utf-8-sig"))  # a BOM (Windows editors write one) is not TOML, but harmless
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path} is not valid TOML: {str(err).splitlines()[0]}") from None
    except RecursionError:
        raise ConfigError(f"{path} is not a config: its tables or lists are nested too deeply to read") from None
    for dotted, value in _dotted(overrides or {}):
        node = values
        *parents, leaf = dotted.split(".")
        for i, p in enumerate(parents):
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {dotted}: {'.'.join(parents[: i + 1])} is a value, not a table")
        node[leaf] = value
    return from_dict(cls, values)


def merge_overrides(*tables: dict[str, Any]) -> dict[str, Any]:
    """One table of dotted overrides from several, leaf by leaf, a later table's value winning
    ({"eval": {"every": 5}} after {"eval.episodes": 50} keeps both)."""
    return {key: value for table in tables for key, value in _dotted(table)}


def _dotted(overrides: dict[str, Any], prefix: str = ""):
    """(dotted key, value) of every leaf of `overrides`: a table given as a value merges into the
    config's table key by key ({"train": {"epochs": 2}} sets train.epochs alone, as
    "train.epochs" = 2 does) instead of replacing the whole table; an empty table changes nothing."""
    for key, value in overrides.items():
        dotted = f"{prefix}.{key}" if prefix else key
        if isinstance(value, dict):
            yield from _dotted(value, dotted)  # an empty table merges nothing
        else:
            yield dotted, value


def parse_override(text: str) -> tuple[str, Any]:
    """ "train.epochs=3" -> ("train.epochs", 3): the value is read as TOML, else kept as a string."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like section.key=value")
    key, raw = text.split("=", 1)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key.strip(), value


def parse_overrides(texts: list[str]) -> dict[str, Any]:
    """Command-line `--set` values -> the overrides mapping of `load`."""
    return dict(parse_override(t) for t in texts)
