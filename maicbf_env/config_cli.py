"""Dataclass configs as the one definition of a trainer's options: the command line, the checks and
the stored dict all come from the fields.

    @dataclass
    class ESConfig:
        cli_prefix = "es"                                   # its flags: --es-<field>
        sigma: float = option(0.02, help="perturbation scale")

        def __post_init__(self):
            positive(self, "sigma")                         # ValueError naming ESConfig.sigma (--es-sigma)

    @dataclass
    class Config:
        steps: int = option(1000, help="env steps")
        es: ESConfig = group(ESConfig, "evolution strategies")

    p = argparse.ArgumentParser()
    add_config_arguments(p, Config)                         # --steps, --es-sigma, ... with help and defaults
    cfg = build_config(Config, p.parse_args(argv), p)       # a failed check is p.error(<the same message>)
    d = to_dict(cfg)                                        # nested plain dict (JSON, checkpoints)
    cfg = from_dict(Config, d, legacy={"es_sigma": "es.sigma"})   # older flat keys map into the groups

Flags: ``--<prefix>-<name>`` with underscores as dashes (a nested dataclass's ``cli_prefix``, empty at
the top level); a field's ``option(flag=..., aliases=...)`` overrides or adds names.  Types come from
the annotations: ``int``, ``float``, ``str`` (choices are shown, checked by the dataclass), ``bool``
(``--x`` / ``--no-x``), ``tuple[X, ...]`` (one or more values), ``tuple[X, X]`` (exactly two), each
optionally ``| None``.  argparse converts only the type (so "abc" for an int is argparse's error);
every range, choice and cross-field rule lives in ``__post_init__``, so ``Config(...)`` from Python and
the command line refuse the same values with the same message.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import types
import typing
from dataclasses import MISSING, field, fields, is_dataclass
from typing import Any

__all__ = [
    "option",
    "group",
    "add_config_arguments",
    "build_config",
    "to_dict",
    "from_dict",
    "flag_of",
    "describe",
    "finite",
    "positive",
    "non_negative",
    "positive_int",
    "non_negative_int",
    "one_of",
    "in_range",
    "require",
    "config_leaves",
]

_KEY = "maicbf_cli"


def option(
    default: Any = MISSING,
    *,
    help: str = "",
    flag: str | None = None,
    aliases: tuple = (),
    choices: tuple | None = None,
    values: dict | None = None,
    metavar: str | None = None,
    default_factory: Any = MISSING,
    cli: bool = True,
):
    """A dataclass field with its command-line description.  ``choices``: shown in the help (the
    dataclass checks them); ``values``: the command line's words for the field's values (e.g.
    ``{"direct": False, "residual": True}``); ``cli=False``: not a command-line option."""
    md = {
        _KEY: {
            "help": help,
            "flag": flag,
            "aliases": tuple(aliases),
            "choices": choices,
            "values": values,
            "metavar": metavar,
            "cli": cli,
        }
    }
    if default_factory is not MISSING:
        return field(default_factory=default_factory, metadata=md)
    return field(default=default, metadata=md)


def group(cls: type, help: str = ""):
    """A nested config (a dataclass with an optional ``cli_prefix``) as a field with its defaults."""
    return field(default_factory=cls, metadata={_KEY: {"help": help, "group": True}})


def _meta(f: dataclasses.Field) -> dict:
    return dict(f.metadata.get(_KEY, {}))


def _hints(cls: type) -> dict:
    return typing.get_type_hints(cls)


def _strip_optional(tp) -> tuple[Any, bool]:
    args = typing.get_args(tp)
    if typing.get_origin(tp) in (typing.Union, types.UnionType) and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        return (rest[0] if len(rest) == 1 else typing.Union[tuple(rest)]), True
    return tp, False


def _prefix(cls: type) -> str:
    return str(getattr(cls, "cli_prefix", "") or "")


def flag_of(cls: type, name: str) -> str:
    """The command-line flag of field ``name`` of dataclass ``cls``."""
    f = next((f for f in fields(cls) if f.name == name), None)
    if f is None:
        raise KeyError(f"{cls.__name__} has no field {name!r}")
    md = _meta(f)
    if md.get("flag"):
        return md["flag"]
    pre = _prefix(cls)
    return "--" + (f"{pre}-" if pre else "") + name.replace("_", "-")


def describe(cfg, name: str) -> str:
    """``ClassName.field (--flag)``: how a check's message names a field, for Python and CLI alike."""
    cls = type(cfg)
    return f"{cls.__name__}.{name} ({flag_of(cls, name)})"


# ---------------------------------------------------------------------- checks for __post_init__
def require(ok: bool, message: str) -> None:
    """A cross-field rule: ``ValueError(message)`` unless ``ok``."""
    if not ok:
        raise ValueError(message)


def _number(cfg, name: str) -> float:
    v = getattr(cfg, name)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{describe(cfg, name)} must be a finite number, got {v!r}")
    return v


def finite(cfg, *names: str) -> None:
    for n in names:
        _number(cfg, n)


def positive(cfg, *names: str) -> None:
    for n in names:
        if not _number(cfg, n) > 0:
            raise ValueError(f"{describe(cfg, n)} must be > 0, got {getattr(cfg, n)!r}")


def non_negative(cfg, *names: str) -> None:
    for n in names:
        if not _number(cfg, n) >= 0:
            raise ValueError(f"{describe(cfg, n)} must be >= 0, got {getattr(cfg, n)!r}")


def _integer(cfg, names, low: int, what: str) -> None:
    import numbers

    for n in names:
        v = getattr(cfg, n)
        if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < low:
            raise ValueError(f"{describe(cfg, n)} must be {what}, got {v!r}")


def positive_int(cfg, *names: str) -> None:
    _integer(cfg, names, 1, "a positive integer")


def non_negative_int(cfg, *names: str) -> None:
    _integer(cfg, names, 0, "an integer >= 0")


def one_of(cfg, name: str, choices, allow_none: bool = False) -> None:
    v = getattr(cfg, name)
    if not ((allow_none and v is None) or v in tuple(choices)):
        shown = ", ".join(repr(c) for c in choices) + (" or None" if allow_none else "")
        raise ValueError(f"{describe(cfg, name)} must be one of {shown}, got {v!r}")


def in_range(cfg, name: str, lo: float, hi: float, lo_open: bool = False, hi_open: bool = False) -> None:
    v = _number(cfg, name)
    ok = (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
    if not ok:
        rng = ("(" if lo_open else "[") + f"{lo:g}, {hi:g}" + (")" if hi_open else "]")
        raise ValueError(f"{describe(cfg, name)} must be in {rng}, got {v!r}")


# ---------------------------------------------------------------------- the command line
class _Switch(argparse.BooleanOptionalAction):
    """``--x`` / ``--no-x`` with its help as given (some Python versions append the default themselves)."""

    def __init__(self, *args, help=None, **kwargs):
        super().__init__(*args, help=help, **kwargs)
        self.help = help


@dataclasses.dataclass
class Leaf:
    path: tuple  # field names from the top config down
    cls: type  # the dataclass that holds it
    field: dataclasses.Field
    type: Any  # the annotation without "| None"
    optional: bool

    @property
    def key(self) -> str:
        return ".".join(self.path)

    @property
    def dest(self) -> str:
        return "__".join(self.path)


def config_leaves(cls: type, path: tuple = ()) -> list[Leaf]:
    """Every option field of ``cls`` and of its nested groups, in declaration order."""
    out = []
    hints = _hints(cls)
    for f in fields(cls):
        tp, opt = _strip_optional(hints[f.name])
        if is_dataclass(tp) and isinstance(tp, type):
            out += config_leaves(tp, path + (f.name,))
        elif _meta(f).get("cli", True):
            out.append(Leaf(path + (f.name,), cls, f, tp, opt))
    return out


def _default(f: dataclasses.Field):
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    return MISSING


def _selected(leaf: Leaf, include, exclude) -> bool:
    def hit(keys):
        return any(leaf.key == k or leaf.key.startswith(k + ".") for k in keys)

    return (include is None or hit(include)) and not hit(exclude)


def add_config_arguments(
    parser: argparse.ArgumentParser,
    cls: type,
    *,
    defaults: dict | None = None,
    include=None,
    exclude=(),
    help_defaults: dict | None = None,
) -> list[Leaf]:
    """Add an option per field of ``cls`` (nested groups as argument groups) to ``parser``.

    ``defaults``: {"es.sigma": 0.05, ...} command-line defaults other than the dataclass's (None: the
    caller resolves it after parsing, ``help_defaults`` says how); ``include`` / ``exclude``: dotted
    field paths (a group's name takes the whole group).  Returns the leaves added."""
    defaults, help_defaults = dict(defaults or {}), dict(help_defaults or {})
    leaves = [lf for lf in config_leaves(cls) if _selected(lf, include, exclude)]
    unknown = set(defaults) - {lf.key for lf in leaves}
    if unknown:
        raise KeyError(f"defaults for options that are not there: {sorted(unknown)}")
    groups: dict[tuple, Any] = {}
    for lf in leaves:
        parent = lf.path[:-1]
        if parent not in groups:
            if parent:
                owner = cls
                for name in parent[:-1]:
                    owner = _strip_optional(_hints(owner)[name])[0]
                gf = next(f for f in fields(owner) if f.name == parent[-1])
                title = ".".join(parent)
                groups[parent] = parser.add_argument_group(title, _meta(gf).get("help") or None)
            else:
                groups[parent] = parser
        target = groups[parent]
        md = _meta(lf.field)
        default = defaults[lf.key] if lf.key in defaults else _default(lf.field)
        names = [flag_of(lf.cls, lf.field.name), *md.get("aliases", ())]
        kw: dict[str, Any] = {"dest": lf.dest, "default": default}
        help_ = md.get("help", "") or ""
        choices, values = md.get("choices"), md.get("values")
        tp = lf.type
        if values:
            kw["type"], kw["metavar"] = str, "{" + ",".join(values) + "}"
            shown = next((k for k, v in values.items() if v == default), default)
            kw["default"] = shown
        elif tp is bool:
            kw["action"] = _Switch
        elif typing.get_origin(tp) is tuple:
            args = typing.get_args(tp)
            if len(args) == 2 and args[1] is Ellipsis:
                kw["nargs"], kw["type"] = "+", args[0]
            else:
                kw["nargs"], kw["type"] = len(args), args[0]
            if default not in (None, MISSING):
                kw["default"] = list(default)
        elif tp in (int, float, str):
            kw["type"] = tp
        else:
            raise TypeError(f"{lf.key}: no command-line form for the type {tp!r}")
        if choices and not values:
            kw["metavar"] = "{" + ",".join(str(c) for c in choices) + "}"
        if md.get("metavar"):
            kw["metavar"] = md["metavar"]
        if "action" not in kw and "metavar" not in kw:
            kw["metavar"] = {int: "N", float: "X"}.get(kw.get("type"), "S")
        shown_default = help_defaults.get(lf.key, kw["default"])
        if isinstance(shown_default, list):
            shown_default = " ".join(str(v) for v in shown_default)
        kw["help"] = ((help_ + " " if help_ else "") + f"(default: {shown_default})").replace("%", "%%")
        target.add_argument(*names, **kw)
    parser.set_defaults(**{f"_config_cls_{id(cls)}": leaves})
    return leaves


def _convert(leaf: Leaf, value):
    values = _meta(leaf.field).get("values")
    if values:
        if isinstance(value, str):
            if value not in values:
                raise ValueError(
                    f"{flag_of(leaf.cls, leaf.field.name)} must be one of {', '.join(values)}, got {value!r}"
                )
            return values[value]
        return value
    if value is not None and typing.get_origin(leaf.type) is tuple:
        return tuple(value)
    return value


def _construct(cls: type, values: dict, path: tuple = ()):
    kw = {}
    hints = _hints(cls)
    for f in fields(cls):
        tp, _ = _strip_optional(hints[f.name])
        key = ".".join(path + (f.name,))
        if is_dataclass(tp) and isinstance(tp, type):
            if any(k == key or k.startswith(key + ".") for k in values):
                kw[f.name] = _construct(tp, values, path + (f.name,))
        elif key in values:
            kw[f.name] = values[key]
    return cls(**kw)


def build_config(
    cls: type, ns: argparse.Namespace, parser: argparse.ArgumentParser | None = None, overrides: dict | None = None
):
    """The config of parsed options (``add_config_arguments``'s), ``overrides`` ({"es.sigma": v})
    on top.  A failed check is ``parser.error(message)`` (exit 2) with the dataclass's own message;
    without ``parser`` the ValueError propagates."""
    leaves = getattr(ns, f"_config_cls_{id(cls)}", None)
    if leaves is None:
        raise ValueError(f"these options were not added by add_config_arguments(parser, {cls.__name__})")
    try:
        values = {lf.key: _convert(lf, getattr(ns, lf.dest)) for lf in leaves}
        values.update(overrides or {})
        return _construct(cls, values)
    except (ValueError, TypeError) as err:
        if parser is None:
            raise
        parser.error(str(err))


# ---------------------------------------------------------------------- dicts
def _plain(v):
    if is_dataclass(v) and not isinstance(v, type):
        return to_dict(v)
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    return v


def to_dict(cfg) -> dict:
    """The config as a nested dict of plain values (tuples as lists): JSON and weights-only safe."""
    return {f.name: _plain(getattr(cfg, f.name)) for f in fields(cfg)}


def _typed(tp, v):
    tp, _ = _strip_optional(tp)
    if v is None:
        return None
    if is_dataclass(tp) and isinstance(tp, type):
        return from_dict(tp, v)
    if typing.get_origin(tp) is tuple and isinstance(v, (list, tuple)):
        args = typing.get_args(tp)
        item = args[0] if args else None
        return tuple(item(x) if item in (int, float) else x for x in v)
    return v


def from_dict(cls: type, d: dict, legacy: dict | None = None):
    """The config of a dict (``to_dict``'s, or an older one): unknown keys are ignored, missing ones
    take their defaults, and ``legacy`` {"old_flat_key": "group.field"} moves older keys into their
    groups (a nested value, when present too, wins)."""
    d = dict(d)
    moved = [(new, d.pop(old)) for old, new in (legacy or {}).items() if old in d and not isinstance(d[old], dict)]
    for new, v in moved:
        parts = new.split(".")
        node = d
        for p in parts[:-1]:
            sub = node.get(p)
            node[p] = dict(sub) if isinstance(sub, dict) else {}
            node = node[p]
        node.setdefault(parts[-1], v)
    hints = _hints(cls)
    kw = {f.name: _typed(hints[f.name], d[f.name]) for f in fields(cls) if f.name in d}
    return cls(**kw)
