"""Named training recipes (TOML files shipped in ``dawam/recipes/``) and config assembly for the CLI."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dawam.config import TrainConfig
from dawam_core.config import ConfigError, from_dict, load_toml, merge, nest, parse_set

RECIPE_DIR = Path(__file__).parent / "recipes"


def recipe_names() -> list[str]:
    return sorted(p.stem for p in RECIPE_DIR.glob("*.toml"))


def recipe_path(name: str) -> Path:
    p = RECIPE_DIR / f"{name}.toml"
    if not p.exists():
        raise ConfigError(f"unknown recipe {name!r}; available: {recipe_names()}")
    return p


def build_train_config(recipe: str | None = None, config: Path | None = None, sets: list[str] | None = None,
                       extra: dict[str, Any] | None = None) -> TrainConfig:
    """recipe TOML, then the user's TOML, then ``extra`` (CLI flags), then ``--set`` overrides."""
    data: dict[str, Any] = {}
    if recipe:
        data = load_toml(recipe_path(recipe))
    if config:
        config = Path(config)
        if config.is_dir():
            raise ConfigError(f"--config {config}: is a directory, expected a TOML file")
        data = merge(data, load_toml(config))
    if extra:
        data = merge(data, extra)
    if sets:
        data = merge(data, parse_set(sets))
    return from_dict(TrainConfig, data)


def tiny_cpu(**sets: Any) -> TrainConfig:
    """The ``tiny`` recipe as a Python function (tests use it with small overrides): keys are dotted
    (``**{"optim.lr": 1e-3}``) or use ``__`` for the dots (``optim__lr=1e-3``)."""
    return build_train_config("tiny", extra=nest({k.replace("__", "."): v for k, v in sets.items()}))

