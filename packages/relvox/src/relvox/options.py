"""Command-line flags made from config dataclasses, and configs saved to and read from JSON files.

A small helper in place of tyro or draccus, to keep the workspace's dependencies few. A field declared
with :func:`option` is a flag: ``foo_bar`` -> ``--foo-bar``, a bool -> ``--foo-bar/--no-foo-bar``, a
tuple -> that many values (``tuple[int, ...]``: one or more), a ``Literal`` -> its choices, ``Path`` and
``X | None`` as they read. The default shown is the config's; a flag given overrides the base config (the
dataclass defaults, a preset or a ``--config`` file). Fields of nested config dataclasses add their flags.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import types
import typing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from relvox.argtypes import bounded

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

Config = TypeVar("Config", bound="DataclassInstance")


def option(
    default: Any = dataclasses.MISSING,
    *,
    help: str,
    default_factory: Callable[[], Any] | Any = dataclasses.MISSING,
    choices: Sequence[Any] | None = None,
    minimum: float | None = None,
    maximum: float | None = None,
    exclusive_minimum: bool = False,
    flag: str | None = None,
    aliases: Sequence[str] = (),
    metavar: str | tuple[str, ...] | None = None,
    parse: Callable[[str], Any] | None = None,
    show: Callable[[Any], list[str]] | None = None,
    default_text: str | None = None,
) -> Any:
    """A dataclass field that is also a command-line flag.

    Args:
        default, default_factory: as :func:`dataclasses.field`.
        help: the flag's help text; the default is appended.
        choices, minimum, maximum, exclusive_minimum: allowed values (bounds of numbers, see
            :func:`relvox.argtypes.bounded`).
        flag: the flag's name without dashes when it is not the field's; aliases: further names ("--old").
        metavar: as argparse's.
        parse, show: for a flag that does not give the value itself (e.g. a count of seeds): ``parse`` makes
            the value from the flag's text, ``show`` the flag's words (after its name) from a value.
        default_text: the help's default where a command chooses it, not the config (e.g. "one per core").
    """
    metadata: dict[str, Any] = {
        "help": help,
        "choices": None if choices is None else tuple(choices),
        "minimum": minimum,
        "maximum": maximum,
    }
    metadata.update(exclusive_minimum=exclusive_minimum, flag=flag, aliases=tuple(aliases), metavar=metavar)
    metadata.update(parse=parse, show=show, default_text=default_text)
    return dataclasses.field(default=default, default_factory=default_factory, metadata=metadata)


@dataclasses.dataclass(frozen=True)
class _Flag:
    path: tuple[str, ...]
    hint: Any
    meta: dict[str, Any]

    @property
    def dest(self) -> str:
        return ".".join(self.path)

    @property
    def name(self) -> str:
        return "--" + (self.meta["flag"] or self.path[-1]).replace("_", "-")


def _fields(cls: type) -> list[tuple[dataclasses.Field, Any]]:
    hints = typing.get_type_hints(cls)
    return [(f, hints[f.name]) for f in dataclasses.fields(cls) if f.init]


def _is_config(hint: Any) -> bool:
    return isinstance(hint, type) and dataclasses.is_dataclass(hint)


def _flags(cls: type, prefix: tuple[str, ...] = ()) -> list[_Flag]:
    flags = []
    for f, hint in _fields(cls):
        if _is_config(hint):
            flags += _flags(hint, (*prefix, f.name))
        elif "help" in f.metadata:
            flags.append(_Flag((*prefix, f.name), hint, dict(f.metadata)))
    return flags


def _flags_of(cls: type, skip: Sequence[str]) -> list[_Flag]:
    flags = [flag for flag in _flags(cls) if flag.dest not in skip]
    names = [flag.name for flag in flags]
    twice = sorted({name for name in names if names.count(name) > 1})
    if twice:
        raise TypeError(f"{cls.__name__}: fields of nested configs share the flags {', '.join(twice)}; give them flag=...")
    return flags


def _members(hint: Any) -> tuple[Any, bool]:
    """The type a flag parses for ``hint`` (the first of a union) and whether None is allowed."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return args[0], len(args) < len(typing.get_args(hint))
    return hint, False


def _value_of(config: Any, path: tuple[str, ...]) -> Any:
    for name in path:
        config = getattr(config, name)
    return config


def _default_of(cls: type, path: tuple[str, ...]) -> Any:
    """The dataclass default of the field at ``path`` (MISSING for a required one)."""
    for name in path[:-1]:
        cls = typing.get_type_hints(cls)[name]
    f = next(f for f in dataclasses.fields(cls) if f.name == path[-1])
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else dataclasses.MISSING


def _shown(flag: _Flag, value: Any) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    if flag.meta["show"] is not None:
        return " ".join(flag.meta["show"](value))
    if isinstance(value, tuple):
        return " ".join(str(v) for v in value)
    return str(value)


def _argparse_options(flag: _Flag) -> dict[str, Any]:
    meta, (kind, _) = flag.meta, _members(flag.hint)
    metavar = meta["metavar"] or flag.name[2:].upper().replace("-", "_")
    options: dict[str, Any] = {"dest": flag.dest, "default": argparse.SUPPRESS, "metavar": metavar}
    if meta["parse"] is not None:
        return {**options, "type": meta["parse"]}
    if kind is bool:
        del options["metavar"]
        return {**options, "action": argparse.BooleanOptionalAction}
    if typing.get_origin(kind) is tuple:
        items = typing.get_args(kind)
        options["nargs"] = "+" if len(items) == 2 and items[1] is Ellipsis else len(items)
        kind = items[0]
    if typing.get_origin(kind) is typing.Literal:
        options["choices"] = typing.get_args(kind)
        kind = type(options["choices"][0])
    if meta["choices"] is not None:
        options["choices"] = meta["choices"]
    if "choices" in options and meta["metavar"] is None:
        del options["metavar"]  # argparse shows the choices
    if kind in (int, float):
        bounds = {k: meta[k] for k in ("minimum", "maximum", "exclusive_minimum")}
        options["type"] = bounded(kind, **bounds)
    elif kind in (str, Path):
        options["type"] = kind
    else:
        raise TypeError(f"{flag.dest}: no flag for a field of type {kind!r}; give parse=... or leave help out")
    return options


def add_options(
    parser: argparse.ArgumentParser,
    cls: type,
    *,
    defaults: Any = None,
    skip: Sequence[str] = (),
    config_file: bool = True,
) -> None:
    """Add a flag for every :func:`option` field of the config dataclass ``cls`` (and its nested configs).

    Args:
        defaults: the config whose values the help shows as defaults (default: the dataclass defaults).
        skip: dotted field names ("physics.dt") that get no flag here (a command that sets them itself).
        config_file: also add ``--config FILE``, a JSON config of ``cls`` (see :func:`read_config`).
    """
    if config_file:
        parser.add_argument(
            "--config", type=Path, metavar="FILE.json", help="start from this saved config (JSON); flags given override it"
        )
    for flag in _flags_of(cls, skip):
        value = _value_of(defaults, flag.path) if defaults is not None else _default_of(cls, flag.path)
        if flag.meta["default_text"] is not None:
            default = f" (default {flag.meta['default_text']})"
        else:
            unset = value is dataclasses.MISSING or value is None or (isinstance(value, tuple) and not value)
            default = "" if unset else f" (default {_shown(flag, value)})"
        names = [flag.name, *flag.meta["aliases"]]
        parser.add_argument(*names, help=flag.meta["help"] + default, **_argparse_options(flag))


def given_options(cls: type, args: argparse.Namespace, *, skip: Sequence[str] = ()) -> dict[str, Any]:
    """The flags of :func:`add_options` given on the command line: {dotted field name: value}."""
    given = {}
    for flag in _flags_of(cls, skip):
        if hasattr(args, flag.dest):
            value = getattr(args, flag.dest)
            given[flag.dest] = tuple(value) if isinstance(value, list) else value
    return given


def replace_options(config: Config, given: dict[str, Any]) -> Config:
    """``config`` with the dotted fields of ``given`` replaced (its checks run again)."""
    top: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    for dest, value in given.items():
        head, _, rest = dest.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            top[head] = value
    for head, inner in nested.items():
        top[head] = replace_options(getattr(config, head), inner)
    return dataclasses.replace(config, **top)


def parse_config(cls: type[Config], args: argparse.Namespace, *, base: Config | None = None, skip: Sequence[str] = ()) -> Config:
    """The config a command line asks for: ``--config FILE`` if given, else ``base`` (a preset), else the
    dataclass defaults; with the flags given in place of their values.

    Raises:
        ValueError: in one line, for a bad config file or value, or a required field not given.
    """
    given = given_options(cls, args, skip=skip)
    path = getattr(args, "config", None)
    if path is not None:
        return replace_options(read_config(cls, path), given)
    if base is not None:
        return replace_options(base, given)
    required = [flag for flag in _flags_of(cls, skip) if flag.dest not in given]
    required = [flag for flag in required if _default_of(cls, flag.path) is dataclasses.MISSING]
    if required:
        raise ValueError(f"give {', '.join(flag.name for flag in required)} (or --config FILE)")
    top = {dest: value for dest, value in given.items() if "." not in dest}
    return replace_options(cls(**top), {dest: value for dest, value in given.items() if "." in dest})


def config_flags(config: Any, *, skip: Sequence[str] = ()) -> list[str]:
    """The command-line words that give every flag of ``config`` its value (fields of value None or an empty
    tuple, which no flag can give, are left out)."""
    words: list[str] = []
    for flag in _flags_of(type(config), skip):
        value = _value_of(config, flag.path)
        if value is None or (isinstance(value, tuple) and not value and flag.meta["show"] is None):
            continue
        if isinstance(value, bool) and flag.meta["show"] is None:
            words.append(flag.name if value else "--no-" + flag.name[2:])
        elif flag.meta["show"] is not None:
            words += [flag.name, *flag.meta["show"](value)]
        elif isinstance(value, tuple):
            words += [flag.name, *(str(v) for v in value)]
        else:
            words += [flag.name, str(value)]
    return words


def config_to_dict(config: Any) -> dict[str, Any]:
    """``config`` as JSON-compatible data (paths as strings, tuples as lists)."""
    return json.loads(json.dumps(dataclasses.asdict(config), default=str))


def write_config(config: Any, path: Path) -> None:
    """Save ``config`` as JSON at ``path``: written beside and renamed, so ``path`` is never half a file."""
    path = Path(path)
    temporary = path.with_name(path.name + ".partial")
    temporary.write_text(json.dumps(config_to_dict(config), indent=2) + "\n")
    os.replace(temporary, path)


def read_config(cls: type[Config], path: Path, *, unwrap: Callable[[Any], Any] | None = None) -> Config:
    """The config of class ``cls`` saved at ``path`` (:func:`write_config`); every field must be there.

    Args:
        unwrap: takes the file's JSON data to the config's (a file that holds its config among other
            things); it raises ValueError for a file without one.

    Raises:
        ValueError: in one line, naming the file: unreadable, not JSON, a missing or unknown key, a value
            of the wrong type or refused by the config's checks.
    """
    try:
        data = json.loads(Path(path).read_text())
    except OSError as error:
        raise ValueError(f"--config {path}: cannot read it ({error.strerror})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"--config {path}: not a JSON file ({error})") from None
    try:
        return config_from_dict(cls, data if unwrap is None else unwrap(data))
    except ValueError as error:
        raise ValueError(f"--config {path}: {error}") from None


def config_from_dict(cls: type[Config], data: Any, *, where: str = "") -> Config:
    """A ``cls`` from JSON data of exactly its fields, each checked against its type.

    Raises:
        ValueError: in one line, for a missing or unknown key or a value of the wrong type.
    """
    what = f"{where} " if where else ""
    if not isinstance(data, dict):
        raise ValueError(f"{what}must be a JSON object of {cls.__name__}'s fields, got {type(data).__name__}")
    fields = dict((f.name, hint) for f, hint in _fields(cls))
    unknown = sorted(set(data) - set(fields))
    missing = [name for name in fields if name not in data]
    if unknown:
        raise ValueError(f"unknown key{'s' if len(unknown) > 1 else ''} {', '.join(f'{where}.{k}'.lstrip('.') for k in unknown)}")
    if missing:
        raise ValueError(f"missing key{'s' if len(missing) > 1 else ''} {', '.join(f'{where}.{k}'.lstrip('.') for k in missing)}")
    values = {name: _typed(hint, data[name], f"{where}.{name}".lstrip(".")) for name, hint in fields.items()}
    try:
        return cls(**values)
    except TypeError as error:
        raise ValueError(f"{what}{error}") from None


def _typed(hint: Any, value: Any, name: str) -> Any:
    """``value`` (JSON data) as a value of type ``hint``; ValueError naming ``name`` if it is none."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        for member in args:
            try:
                return _typed(member, value, name)
            except ValueError:
                continue
        raise ValueError(f"{name} must be {_describe(hint)}, got {value!r}")
    if _is_config(hint):
        return config_from_dict(hint, value, where=name)
    if origin is tuple:
        fixed = not (len(args) == 2 and args[1] is Ellipsis)
        if not isinstance(value, list) or (fixed and len(value) != len(args)):
            raise ValueError(f"{name} must be {_describe(hint)}, got {value!r}")
        kinds = args if fixed else [args[0]] * len(value)
        return tuple(_typed(kind, item, f"{name}[{i}]") for i, (kind, item) in enumerate(zip(kinds, value, strict=True)))
    if origin is typing.Literal:
        if value in args and not isinstance(value, bool):
            return value
    elif origin is dict or hint is dict:
        if isinstance(value, dict) and args:  # dict[str, V]: each value a V
            return {key: _typed(args[1], item, f"{name}.{key}") for key, item in value.items()}
        if isinstance(value, dict):
            return value
    elif hint is type(None):
        if value is None:
            return None
    elif hint is bool:
        if isinstance(value, bool):
            return value
    elif hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif hint is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
    elif hint in (str, Path):
        if isinstance(value, str):
            return hint(value)
    raise ValueError(f"{name} must be {_describe(hint)}, got {value!r}")


def _describe(hint: Any) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_describe(args[0])}"
        return f"a list of {len(args)} values ({', '.join(_describe(a) for a in args)})"
    if origin is typing.Literal:
        return "one of " + ", ".join(json.dumps(a) for a in args)
    names = {bool: "true or false", int: "an integer", float: "a number", str: "a string", Path: "a path (string)"}
    return names.get(hint, "null" if hint is type(None) else getattr(hint, "__name__", str(hint)))
