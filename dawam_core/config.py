"""Typed, frozen stage configs loaded from TOML and/or CLI flags; unknown keys are rejected.

Each stage declares ``@dataclass(frozen=True, kw_only=True)`` with field metadata ``help=...`` and validates its
values in ``__post_init__``. :func:`load_config` merges a TOML file (optionally one table of it) with overrides;
:func:`add_config_args` turns the fields into argparse flags so ``--help`` documents every key.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import types
import typing
from pathlib import Path
from typing import Any, TypeVar, get_args, get_origin

import tomllib

T = TypeVar("T")


class ConfigError(ValueError):
    """A config file or flag is invalid; the message names the key."""


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(value: Any, tp: Any, key: str) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin is typing.Literal:
        choices = get_args(tp)
        if value not in choices:
            raise ConfigError(f"{key}: {value!r} is not one of {list(choices)}")
        return value
    if origin in (types.UnionType, typing.Union):
        args = [a for a in get_args(tp) if a is not type(None)]
        if value is None:
            return None
        errors = []
        for a in args:
            try:
                return _coerce(value, a, key)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError("; ".join(errors))
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a table, got {type(value).__name__}")
        return from_dict(tp, value, prefix=f"{key}.")
    if origin in (tuple, list):
        if isinstance(value, str):
            value = [v for v in value.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        args = get_args(tp)
        elem = args[0] if args else Any
        out = [_coerce(v, elem, key) for v in value]
        return tuple(out) if origin is tuple else out
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("1", "true", "yes", "on", "0", "false", "no", "off"):
            return value.lower() in ("1", "true", "yes", "on")
        raise ConfigError(f"{key}: expected true/false, got {value!r}")
    if tp is int:
        if isinstance(value, bool):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        try:
            if isinstance(value, float) and not value.is_integer():
                raise ValueError
            return int(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{key}: expected an integer, got {value!r}") from None
    if tp is float:
        if isinstance(value, bool):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        try:
            out = float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{key}: expected a number, got {value!r}") from None
        if not math.isfinite(out):  # nan/inf would silently poison every computation downstream
            raise ConfigError(f"{key}: expected a finite number, got {value!r}")
        return out
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    if tp is Path:
        return Path(value)
    return value


def from_dict(cls: type[T], data: dict[str, Any], prefix: str = "") -> T:
    """Build ``cls`` from a dict, rejecting unknown keys and coercing values to the declared types."""
    hints = _field_types(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"unknown config key(s) {[prefix + u for u in unknown]}; valid keys: {sorted(names)}")
    kwargs = {k: _coerce(v, hints[k], prefix + k) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        if isinstance(e, ConfigError):
            raise
        raise ConfigError(f"{prefix.rstrip('.') or cls.__name__}: {e}") from e


def to_dict(cfg: Any) -> dict[str, Any]:
    """JSON/TOML-friendly dict of a config (paths as strings, tuples as lists)."""

    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [conv(x) for x in v]
        if isinstance(v, Path):
            return str(v)
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        return v

    return conv(cfg)


EXECUTION_KEYS: tuple[str, ...] = ("workers", "backend", "force")


def manifest_config(cfg: Any) -> dict[str, Any]:
    """The config as a manifest records it: without the keys that change only how a stage runs
    (:data:`EXECUTION_KEYS`), so the same outputs get the same manifest whatever ``--workers`` was."""
    return {k: v for k, v in to_dict(cfg).items() if k not in EXECUTION_KEYS}


def load_toml(path: str | Path, table: str | None = None) -> dict[str, Any]:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, expected a TOML config file") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text (TOML) file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML: {e}") from None
    if table is not None and table in data and isinstance(data[table], dict):
        return data[table]
    return data


def load_config(cls: type[T], path: str | Path | None = None, overrides: dict[str, Any] | None = None,
                table: str | None = None) -> T:
    """TOML file (optional) then overrides (None values ignored) → validated frozen config."""
    data: dict[str, Any] = load_toml(path, table) if path else {}
    data = merge(data, nest({k: v for k, v in (overrides or {}).items() if v is not None}))
    try:
        return from_dict(cls, data)
    except ConfigError as e:
        where = f"{path}: " if path else ""
        raise ConfigError(f"{where}{e}") from None


def add_config_args(parser: argparse.ArgumentParser, cls: type, skip: tuple[str, ...] = ()) -> None:
    """Add one ``--flag`` per config field (dashes for underscores), default None so TOML values win unless set."""
    hints = _field_types(cls)
    group = parser.add_argument_group(f"{cls.__name__} options (also settable in the TOML config)")
    for f in dataclasses.fields(cls):
        if f.name in skip or not f.init or dataclasses.is_dataclass(hints[f.name]):
            continue
        tp = hints[f.name]
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        help_text = f.metadata.get("help", "")
        origin = get_origin(tp)
        kw: dict[str, Any] = {"default": None, "dest": f.name}
        if origin is typing.Literal:
            kw["choices"] = list(get_args(tp))
        if tp is bool:
            kw["action"] = argparse.BooleanOptionalAction
        else:
            kw["metavar"] = f.name.upper()
        shown = ",".join(map(str, default)) if isinstance(default, (list, tuple)) else default
        group.add_argument("--" + f.name.replace("_", "-"), help=f"{help_text} (default: {shown})", **kw)


def overrides_from_args(args: argparse.Namespace, cls: type) -> dict[str, Any]:
    names = {f.name for f in dataclasses.fields(cls)}
    return {k: v for k, v in vars(args).items() if k in names and v is not None}


def field_help(text: str, **kw: Any) -> Any:
    """``dataclasses.field`` with a help string (shown by ``--help`` and in docs)."""
    return dataclasses.field(metadata={"help": text}, **kw)


def merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Nested dict ``over`` laid on ``base`` (tables merge key by key, other values replace)."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def nest(flat: dict[str, Any], sep: str = ".") -> dict[str, Any]:
    """``{"a.b": 1}`` → ``{"a": {"b": 1}}``: the one override syntax (dotted keys) every entry point uses."""
    out: dict[str, Any] = {}
    for key, value in flat.items():
        node = out
        parts = key.strip().split(sep)
        for part in parts[:-1]:
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"{key}: {part!r} is a value, not a table")
            node = nxt
        node[parts[-1]] = value
    return out


def parse_set(items: list[str]) -> dict[str, Any]:
    """``KEY=VALUE`` strings (dotted keys) → nested dict; values parse as TOML (numbers, booleans, lists, quoted
    strings), anything else stays a string."""
    flat: dict[str, Any] = {}
    for item in items:
        key, eq, raw = item.partition("=")
        if not eq or not key.strip():
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE (e.g. optim.lr=1e-3)")
        try:
            flat[key.strip()] = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            flat[key.strip()] = raw
    return nest(flat)
