"""Named training recipes (TOML files shipped in ``dawam/recipes/``) and config assembly for the CLI."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import tomllib

from dawam.config import TrainConfig
from dawam_core.config import ConfigError, from_dict, load_toml

RECIPE_DIR = Path(__file__).parent / "recipes"


def recipe_names() -> list[str]:
    return sorted(p.stem for p in RECIPE_DIR.glob("*.toml"))


def recipe_path(name: str) -> Path:
    p = RECIPE_DIR / f"{name}.toml"
    if not p.exists():
        raise ConfigError(f"unknown recipe {name!r}; available: {recipe_names()}")
    return p


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def parse_set(items: list[str]) -> dict[str, Any]:
    """``a.b=value`` overrides → nested dict; values parse as TOML (numbers, booleans, lists) else strings."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE (e.g. optim.lr=1e-3)")
        key, raw = item.split("=", 1)
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        node = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return out


def build_train_config(recipe: str | None = None, config: Path | None = None, sets: list[str] | None = None,
                       extra: dict[str, Any] | None = None) -> TrainConfig:
    """recipe TOML, then the user's TOML, then ``extra`` (CLI flags), then ``--set`` overrides."""
    data: dict[str, Any] = {}
    if recipe:
        data = load_toml(recipe_path(recipe))
    if config:
        data = _merge(data, load_toml(config))
    if extra:
        data = _merge(data, extra)
    if sets:
        data = _merge(data, parse_set(sets))
    return from_dict(TrainConfig, data)


def tiny_cpu(**sets: Any) -> TrainConfig:
    """The ``tiny`` recipe as a Python function (tests use it with small overrides)."""
    return build_train_config("tiny", extra=_nest(sets))


def _nest(flat: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in flat.items():
        node = out
        parts = k.split("__") if "__" in k else k.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = v
    return out
