"""Mobility models in YAML: {name: cap, beta: 2}, {name: pheromone}, {name: cacoc2, ...},
{name: bscap, beta: 1.5}."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from .config import ConfigError, load_dataclass
from .core.mobility import BsCapModel, Cacoc2Model, CapModel, Model, RepelModel

MODEL_CLASSES: dict[str, type] = {"cap": CapModel, "pheromone": RepelModel, "cacoc2": Cacoc2Model,
                                  "bscap": BsCapModel}


def model_class(entry: Any, path: str) -> type:
    """The model class an entry names, or a ConfigError naming the problem."""
    if not isinstance(entry, Mapping) or "name" not in entry:
        raise ConfigError(f"{path}: each model needs a name ({', '.join(MODEL_CLASSES)})")
    cls = MODEL_CLASSES.get(entry["name"])
    if cls is None:
        raise ConfigError(f"{path}.name: unknown model {entry['name']!r} "
                          f"(known: {', '.join(MODEL_CLASSES)})")
    return cls


def load_model(entry: Any, path: str = "model") -> Model:
    """One model from a mapping with scalar parameters."""
    cls = model_class(entry, path)
    return load_dataclass(cls, {k: v for k, v in entry.items() if k != "name"}, path)
