"""Dataclass configs: help text on fields, dict round-trips, and command-line overrides.

Every hyper-parameter lives in a frozen dataclass field declared with :func:`field`, which
records a one-line help string. :func:`add_arguments` turns a (nested) config dataclass into
argparse flags (``--lr``, ``--encoder.d-model``), :func:`from_args` applies what was given on the
command line on top of a preset, and :func:`to_dict` / :func:`from_dict` round-trip a config
through the run directory's ``config.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import types
import typing
from typing import Any


def field(default: Any, help: str, **kwargs):  # noqa: A002 - mirrors argparse's name
    """A dataclass field with a help string (shown by ``train.py --help``)."""
    if isinstance(default, (list, dict, set)):
        raise TypeError("use tuples for sequence defaults so configs stay hashable")
    if dataclasses.is_dataclass(default):
        return dataclasses.field(default_factory=lambda: default, metadata={"help": help}, **kwargs)
    return dataclasses.field(default=default, metadata={"help": help}, **kwargs)


def to_dict(cfg) -> dict[str, Any]:
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = to_dict(v) if dataclasses.is_dataclass(v) else (list(v) if isinstance(v, tuple) else v)
    return out


def from_dict(cls, data: dict[str, Any]):
    """Rebuild a config of ``cls`` from ``to_dict`` output; unknown keys are an error."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"unknown fields {sorted(unknown)} for {cls.__name__}")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        v, t = data[f.name], hints[f.name]
        if dataclasses.is_dataclass(t):
            v = from_dict(t, v)
        elif isinstance(v, list):
            v = tuple(v)
        kwargs[f.name] = v
    return cls(**kwargs)


def flatten(cfg, prefix: str = "") -> dict[str, Any]:
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out.update(flatten(v, f"{prefix}{f.name}."))
        else:
            out[prefix + f.name] = v
    return out


def diff(a, b) -> dict[str, tuple[Any, Any]]:
    """Fields whose values differ between two configs of the same class: name -> (a, b)."""
    fa, fb = flatten(a), flatten(b)
    return {k: (fa.get(k), fb.get(k)) for k in sorted(set(fa) | set(fb)) if fa.get(k) != fb.get(k)}


def dumps(cfg) -> str:
    return json.dumps(to_dict(cfg), indent=2, sort_keys=True)


# --- argparse ----------------------------------------------------------------------------------
def _parser_for(t):
    origin = typing.get_origin(t)
    if t is bool:
        return _parse_bool
    if origin in (tuple,):
        (elem, *_rest) = typing.get_args(t) or (str,)
        return lambda s: tuple(_parser_for(elem)(x) for x in s.split(",") if x.strip())
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in typing.get_args(t) if a is not type(None)]
        base = _parser_for(inner[0])
        return lambda s: None if s.lower() == "none" else base(s)
    if t in (int, float, str):
        return t
    raise TypeError(f"no command-line parser for type {t}")


def _parse_bool(s: str) -> bool:
    if s.lower() in ("1", "true", "yes", "on"):
        return True
    if s.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected a boolean, got {s!r}")


def add_arguments(parser: argparse.ArgumentParser, cls, prefix: str = "", group=None,
                  skip: tuple[str, ...] = ()) -> None:
    """Add one flag per (nested) field of ``cls``; defaults are None = 'keep the preset'."""
    hints = typing.get_type_hints(cls)
    group = group or parser.add_argument_group(cls.__name__, (cls.__doc__ or "").strip().split("\n")[0])
    for f in dataclasses.fields(cls):
        name = prefix + f.name
        if name in skip:
            continue
        t = hints[f.name]
        if dataclasses.is_dataclass(t):
            sub = parser.add_argument_group(f"{name} ({t.__name__})", f.metadata.get("help", ""))
            add_arguments(parser, t, prefix=f"{name}.", group=sub, skip=skip)
            continue
        default = f.default if f.default is not dataclasses.MISSING else None
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
        group.add_argument(f"--{name.replace('_', '-')}", dest=name, type=_parser_for(t),
                           default=None, metavar=_metavar(t),
                           help=f"{f.metadata.get('help', '')} (default: {shown})")


def _metavar(t) -> str:
    if t is bool:
        return "BOOL"
    if typing.get_origin(t) is tuple:
        return "A,B,..."
    return getattr(t, "__name__", "X").upper()


def apply_overrides(cfg, overrides: dict[str, Any]):
    """``overrides`` maps dotted field names to values (None = not given)."""
    changes: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    names = {f.name for f in dataclasses.fields(cfg)}
    for key, value in overrides.items():
        if value is None:
            continue
        head, _, rest = key.partition(".")
        if head not in names:
            raise ValueError(f"unknown config field {key!r} for {type(cfg).__name__}")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            changes[head] = value
    for head, sub in nested.items():
        changes[head] = apply_overrides(getattr(cfg, head), sub)
    return dataclasses.replace(cfg, **changes) if changes else cfg


def overrides_from_args(args: argparse.Namespace, cls, prefix: str = "") -> dict[str, Any]:
    return {k: v for k, v in vars(args).items() if k in flatten_names(cls, prefix)}


def flatten_names(cls, prefix: str = "") -> set[str]:
    hints = typing.get_type_hints(cls)
    out = set()
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            out |= flatten_names(hints[f.name], f"{prefix}{f.name}.")
        else:
            out.add(prefix + f.name)
    return out
