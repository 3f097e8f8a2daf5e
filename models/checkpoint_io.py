"""Saved networks and training states: one file format for the tracker, depth network
and segmentation head.

A weights file is ``{"config": asdict(model.config), "model": state_dict, **extra}``; a
training checkpoint has the same two keys plus the optimizer's and the generators' state,
so either loads as a network.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any, TypeVar

import torch

__all__ = ["dataclass_from_dict", "save_weights", "network_from_state", "load_weights",
           "start_from", "save_state_atomic"]

C = TypeVar("C")


def dataclass_from_dict(cls: type[C], data: Mapping[str, Any],
                        nested: Mapping[str, Callable[[Any], Any]] | None = None) -> C:
    """A `cls` from a dict read back from JSON or a checkpoint: unknown keys ignored, lists
    made tuples (JSON has no tuples), `nested[key]` applied to the fields that are
    dataclasses themselves."""
    nested = nested or {}
    names = {f.name for f in fields(cls)}
    kwargs = {}
    for key, value in data.items():
        if key not in names:
            continue
        if key in nested:
            value = nested[key](value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    return cls(**kwargs)


def save_weights(model: torch.nn.Module, path: str | Path, **extra: Any) -> None:
    """Write a network's config and weights (no optimizer) to path, with `extra` fields."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(dict(config=asdict(model.config), model=model.state_dict(), **extra), path)


def network_from_state(state: Mapping[str, Any], model_cls: Callable[[Any], torch.nn.Module],
                       config_cls: type) -> torch.nn.Module:
    """The network of a loaded weights file or training checkpoint, in eval mode."""
    model = model_cls(dataclass_from_dict(config_cls, state["config"]))
    model.load_state_dict(state["model"])
    return model.eval()


def load_weights(path: str | Path, model_cls: Callable[[Any], torch.nn.Module],
                 config_cls: type) -> torch.nn.Module:
    """The network saved at path (a weights file or a training checkpoint), in eval mode."""
    return network_from_state(torch.load(path, map_location="cpu", weights_only=False),
                              model_cls, config_cls)


def start_from(model: torch.nn.Module, init: torch.nn.Module, source: str | Path) -> None:
    """Copy init's weights into model, the start of a fine-tune; a network config that
    differs (the weights would not fit, or would mean something else) is a ValueError."""
    if asdict(init.config) != asdict(model.config):
        raise ValueError(f"{source}: its network config differs from this run's")
    model.load_state_dict(init.state_dict())


def save_state_atomic(path: str | Path, state: dict[str, Any]) -> None:
    """torch.save to a temporary file renamed over path, so a kill never leaves half a
    checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)
