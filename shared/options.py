"""Command-line options generated from settings dataclasses, so that each setting is defined once.

A settings field becomes an option when it is declared with `option(...)`: its flag, help and unit sit in the
field's metadata, its type and default in the field itself. From that one definition come the parser's options
(`add_options`), the settings read back from parsed arguments (`from_options`) and the argv a launcher hands a
child process (`to_argv`), so the three cannot disagree.

    @dataclass(frozen=True, kw_only=True)
    class Sensor:
        range_m: float = option(10.0, flag="--range", help="sensor range", unit="m")
        team: tuple[str, ...] = option((), flag="--team", help="drone ids, comma-separated")
        resume: bool = option(False, flag="--resume", help="continue the last belief")

    add_options(parser, Sensor)          # --range RANGE_M, --team TEAM, --resume
    s = from_options(Sensor, parser.parse_args(["--range", "12"]))   # Sensor(range_m=12.0, team=(), ...)
    to_argv(s)                           # ['--range', '12']: only what differs from the defaults

Types an option may have: `bool` (a flag that sets the opposite of the default: `--no-x` sets False), `int`,
`float`, `str`, a `Literal` of strings (choices), `tuple[T, ...]` of those (comma-separated, or one flag per item
with `repeat=True`), any of them `| None`; other types give `parse` and `show`. A field whose type is itself a
settings dataclass contributes its own options (its defaults are the outer field's default instance). A setting
that another class also holds (a launcher's copy of a child's setting) is declared with `same_as`, which takes the
child's default, type, help and unit and records where the value goes (`forwarded_to`).
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from collections.abc import Callable, Iterator
from dataclasses import MISSING, Field, dataclass
from typing import Any, Literal

from shared.errors import ConfigError

OPTION_KEY = "option"
"""Field metadata key of an option's `Option`."""


@dataclass(frozen=True)
class Option:
    """How one settings field appears on the command line.

    Attributes:
        flag: The option's flag (`--range`); for a bool, the flag that sets the opposite of the default.
        help: What the setting is, in a few words (no default: it is added from the field).
        unit: Unit shown after the help (`m`, `s`, `Hz`, `deg`); empty for none.
        parse: Text to value, for types this module does not know.
        show: Value to text (the inverse of `parse`).
        metavar: The value's name in `--help`.
        repeat: A tuple given as one flag per item (`--connect A --connect B`), not comma-separated.
        const: The value of the flag given without one (`--resume` alone: `latest`).
        forward: Where a launcher's copy of a child's setting goes: (settings class name, field name), in order.
        hidden: Left out of `--help` (settings for tests and for the launcher's own children, not for operators).
    """

    flag: str
    help: str
    unit: str = ""
    parse: Callable[[str], Any] | None = None
    show: Callable[[Any], str] | None = None
    metavar: str | None = None
    repeat: bool = False
    const: str | None = None
    forward: tuple[tuple[str, str], ...] = ()
    hidden: bool = False


def option(default: Any = MISSING, *, flag: str, help: str, unit: str = "", factory: Callable[[], Any] | None = None,
           parse: Callable[[str], Any] | None = None, show: Callable[[Any], str] | None = None,
           metavar: str | None = None, repeat: bool = False, const: str | None = None, hidden: bool = False) -> Any:
    """A dataclass field that is also a command-line option (no default and no `factory`: a required option)."""
    meta = {OPTION_KEY: Option(flag, help, unit, parse, show, metavar, repeat, const, hidden=hidden)}
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def same_as(cls: type, name: str, *, flag: str | None = None, help: str | None = None,
            also: tuple[tuple[type, str], ...] = ()) -> Any:
    """A field that holds the same setting as `cls.name` (and the `also` fields): that field's default, help and
    unit, its flag unless `flag` is given; the launcher hands the value on to each of them (`forwarded_to`)."""
    src = _field(cls, name)
    opt: Option = src.metadata[OPTION_KEY]
    for other, other_name in also:
        _field(other, other_name)  # exists
    forward = ((cls.__name__, name), *((o.__name__, n) for o, n in also))
    meta = {OPTION_KEY: dataclasses.replace(opt, flag=flag or opt.flag, help=help or opt.help, forward=forward)}
    if src.default_factory is not MISSING:
        return dataclasses.field(default_factory=src.default_factory, metadata=meta)
    return dataclasses.field(default=src.default, metadata=meta)


def _field(cls: type, name: str) -> Field[Any]:
    for f in dataclasses.fields(cls):
        if f.name == name:
            return f
    raise TypeError(f"{cls.__name__} has no field {name!r}")


# ------------------------------------------------------------------------------------------------------ field walks
@dataclass(frozen=True)
class _Spec:
    """One option field found in a settings class (nested classes flattened)."""

    path: tuple[str, ...]  # field names from the outer class down
    field: Field[Any]
    option: Option
    kind: type | None  # element type: bool, int, float, str (None: parse/show)
    many: bool  # a tuple of `kind`
    optional: bool  # `| None`
    choices: tuple[str, ...]

    @property
    def dest(self) -> str:
        """The argparse attribute: the flag's name (`--no-realtime` -> `no_realtime`)."""
        return self.option.flag.lstrip("-").replace("-", "_")


def _unoptional(tp: Any) -> tuple[Any, bool]:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return tp, False


def _scalar(tp: Any) -> tuple[type | None, tuple[str, ...]]:
    if typing.get_origin(tp) is Literal:
        values = typing.get_args(tp)
        if not all(isinstance(v, str) for v in values):
            raise TypeError(f"only Literals of strings are options, got {tp}")
        return str, tuple(values)
    if tp in (bool, int, float, str):
        return tp, ()
    return None, ()


def _specs(cls: type, path: tuple[str, ...] = ()) -> Iterator[_Spec]:
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        opt = f.metadata.get(OPTION_KEY)
        if opt is None:
            if dataclasses.is_dataclass(tp) and isinstance(tp, type):
                yield from _specs(tp, (*path, f.name))
            continue
        inner, optional = _unoptional(tp)
        if opt.parse is not None and opt.show is not None:  # its own text form
            yield _Spec((*path, f.name), f, opt, None, opt.repeat, optional, ())
            continue
        many = typing.get_origin(inner) is tuple
        if many:
            elems = typing.get_args(inner)
            if len(elems) != 2 or elems[1] is not Ellipsis:
                raise TypeError(f"{cls.__name__}.{f.name}: tuples must be tuple[T, ...]")
            inner = elems[0]
        kind, choices = _scalar(inner)
        if kind is None:
            raise TypeError(f"{cls.__name__}.{f.name}: type {tp} needs parse and show")
        if kind is bool and (many or optional):
            raise TypeError(f"{cls.__name__}.{f.name}: a flag is a plain bool")
        yield _Spec((*path, f.name), f, opt, kind, many, optional, choices)


def option_fields(cls: type) -> list[str]:
    """Dotted paths of every option field of `cls` (`rules.min_separation_m` for a nested one)."""
    return [".".join(s.path) for s in _specs(cls)]


def _default(f: Field[Any]) -> Any:
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    return MISSING


# ------------------------------------------------------------------------------------------------------ text <-> value
def _parse_one(spec: _Spec, text: str) -> Any:
    if spec.option.parse is not None:
        return spec.option.parse(text)
    return (spec.kind or str)(text)


def _parser(spec: _Spec) -> Callable[[str], Any]:
    """argparse `type` of a valued option (errors become argparse's usage errors)."""

    def convert(text: str) -> Any:
        try:
            if spec.optional and text == "none":
                return None
            if spec.many and spec.option.parse is None and not spec.option.repeat:
                value: Any = tuple(_parse_one(spec, t.strip()) for t in text.split(",") if t.strip())
                bad = [v for v in value if spec.choices and v not in spec.choices]
            else:
                value = _parse_one(spec, text)
                bad = [value] if spec.choices and value not in spec.choices else []
        except (ValueError, ConfigError) as e:
            if spec.option.parse is None and not spec.many:
                raise  # argparse's own "invalid float value: 'abc'"
            if spec.option.parse is None:
                what = {int: "whole numbers", float: "numbers"}.get(spec.kind or str, "values")
                raise argparse.ArgumentTypeError(f"expected comma-separated {what}, got {text!r}") from None
            raise argparse.ArgumentTypeError(f"{text!r}: {e}") from None
        if bad:
            raise argparse.ArgumentTypeError(f"{bad[0]!r}: choose from {', '.join(spec.choices)}")
        return value

    convert.__name__ = (spec.kind or str).__name__  # argparse's "invalid <name> value" message
    return convert


def _text(spec: _Spec, value: Any) -> str:
    """One value (one item of a repeated option) as the text its option parses."""
    if value is None:
        return "none"
    if spec.option.show is not None:
        return spec.option.show(value)
    if spec.many and not spec.option.repeat:
        return ",".join(number_text(v) for v in value)
    return number_text(value)


def number_text(v: Any) -> str:
    """A value as text that reads back exactly: a float as short as it can be (`2`, `0.5`, `0.6666666666666666`)."""
    if isinstance(v, float):
        short = f"{v:g}"
        return short if float(short) == v else repr(v)
    return str(v)


def _help(spec: _Spec, default: Any) -> str:
    text = spec.option.help + (f" [{spec.option.unit}]" if spec.option.unit else "")
    if spec.kind is bool:
        return text.replace("%", "%%")
    if default is MISSING:
        shown = "required"
    elif spec.field.default_factory is not MISSING:
        shown = f"default: {_text(spec, default) if default != () else 'none'}"
    elif default is None or default == ():
        shown = ""
    else:
        shown = f"default: {_text(spec, default)}"
    return (text + (f" ({shown})" if shown else "")).replace("%", "%%")


# ------------------------------------------------------------------------------------------------------ the three uses
def add_options(p: argparse.ArgumentParser | Any, cls: type, skip: tuple[str, ...] = ()) -> None:
    """Add an option to `p` (a parser or an argument group) for every option field of `cls`, except the dotted
    paths in `skip`. An option not given is its default in the parsed namespace, or absent from it when the
    default is made at construction (a factory), the option is required, or it repeats."""
    for spec in _specs(cls):
        if ".".join(spec.path) in skip:
            continue
        opt, default = spec.option, _nested_default(cls, spec.path)
        fixed = default is not MISSING and spec.field.default_factory is MISSING and not opt.repeat
        common: dict[str, Any] = {"dest": spec.dest, "default": default if fixed else argparse.SUPPRESS,
                                  "help": argparse.SUPPRESS if opt.hidden else _help(spec, default)}
        if spec.kind is bool:
            p.add_argument(opt.flag, action="store_const", const=not opt.flag.startswith("--no-"), **common)
            continue
        metavar = opt.metavar or (spec.dest.upper() if not spec.choices else "{" + ",".join(spec.choices) + "}")
        if spec.many and opt.repeat:
            p.add_argument(opt.flag, action="append", type=_parser(spec), metavar=metavar, **common)
        elif opt.const is not None:
            p.add_argument(opt.flag, nargs="?", const=opt.const, type=_parser(spec), metavar=metavar, **common)
        else:
            p.add_argument(opt.flag, type=_parser(spec), metavar=metavar, required=default is MISSING, **common)


def from_options(cls: type, ns: argparse.Namespace, **given: Any) -> Any:
    """`cls` from the options in `ns` that were given, `given` (field name -> value) and defaults for the rest.

    Raises:
        ConfigError: a value the settings class refuses (its message).
    """
    values: dict[tuple[str, ...], Any] = {}
    for spec in _specs(cls):
        if hasattr(ns, spec.dest):
            value = getattr(ns, spec.dest)
            values[spec.path] = tuple(value) if spec.many and spec.option.repeat else value
    return _build(cls, (), values, given)


def _changes(cls: type, path: tuple[str, ...], values: dict[tuple[str, ...], Any], base: Any) -> dict[str, Any]:
    """Field name -> value for the fields of `cls` at `path` that `values` sets: directly, or inside a nested
    settings class (that field's `base` value, or its default, with the given ones replaced)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        here = (*path, f.name)
        if here in values:
            out[f.name] = values[here]
        elif any(k[:len(here)] == here for k in values):  # a nested settings class with options given
            inner = getattr(base, f.name) if base is not None else _default(f)
            out[f.name] = dataclasses.replace(inner, **_changes(type(inner), here, values, inner))
    return out


def _build(cls: type, path: tuple[str, ...], values: dict[tuple[str, ...], Any], given: dict[str, Any]) -> Any:
    return cls(**{**_changes(cls, path, values, None), **given})


def to_argv(settings: Any, skip: tuple[str, ...] = ()) -> list[str]:
    """The options that give `settings` back through `from_options`: every required one and each that differs
    from its default, as `--flag value` (`--flag=value` for a value that starts with `-`), a bool as its bare
    flag; none for the dotted paths in `skip`."""
    out: list[str] = []
    for spec in _specs(type(settings)):
        if ".".join(spec.path) in skip:
            continue
        value: Any = settings
        for name in spec.path:
            value = getattr(value, name)
        default = _nested_default(type(settings), spec.path)
        if default is not MISSING and value == default:
            continue
        if spec.kind is bool:
            if value == spec.option.flag.startswith("--no-"):
                raise ConfigError(f"{'.'.join(spec.path)} = {value} is its flag's opposite and not the default")
            out.append(spec.option.flag)
        elif spec.many and spec.option.repeat:
            for v in value:
                out.extend(_pair(spec.option.flag, _text(spec, v)))
        else:
            out.extend(_pair(spec.option.flag, _text(spec, value)))
    return out


def _pair(flag: str, text: str) -> list[str]:
    """`[flag, text]`, or `[flag=text]` where the text could pass for a flag (a leading `-`) or is empty."""
    return [f"{flag}={text}"] if not text or text.startswith("-") else [flag, text]


def _nested_default(cls: type, path: tuple[str, ...]) -> Any:
    """The default of an option field: of a nested one, the attribute of its outer field's default instance."""
    value = _default(_field(cls, path[0]))
    for name in path[1:]:
        value = getattr(value, name)
    return value


def forwarded_to(settings: Any, target: type) -> dict[str, Any]:
    """The values of `settings` declared `same_as` a field of `target`, by that field's name."""
    out: dict[str, Any] = {}
    for spec in _specs(type(settings)):
        for cls_name, name in spec.option.forward:
            if cls_name == target.__name__:
                out[name] = getattr(settings, spec.path[0])
    return out
