"""The model registry: every architecture is registered by name and built by one factory.

A timm-style registry. A builder is a function ``fn(**config) -> nn.Module`` decorated with
:func:`register_model`; :func:`create_model` looks it up by name. Every model built here obeys one
contract, which checkpoints, the trainer and the predictor rely on:

- ``forward(x)`` maps ``(B, 1, S, S)`` float32 in [0, 1] to ``(B, T)`` normalised targets;
- ``features(x)`` returns ``(B, D)``, the embedding the regression head reads (distribution-shift scoring);
- ``model.num_targets`` is ``T``; ``model.config`` is the full constructor kwargs dict (JSON-serialisable),
  so ``create_model(arch, **model.config)`` rebuilds the same architecture;
- ``model.param_group(name)`` lists the parameter names of an unfreezing group (``head``, ``all``, ...).

Builders import heavy libraries (transformers, peft) lazily, so ``import tactile.models`` and
:func:`list_models` stay fast (the CLI's ``--help``, the service's start-up).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

__all__ = ["register_model", "create_model", "list_models", "model_info", "merge_lora"]


@dataclass(frozen=True)
class _Entry:
    name: str
    builder: Callable[..., Any]
    description: str
    default_size: int
    defaults: dict = field(default_factory=dict)


_REGISTRY: dict[str, _Entry] = {}


def register_model(name: str, *, description: str = "", default_size: int = 128, defaults: dict | None = None):
    """Decorator registering ``fn(**config) -> nn.Module`` under ``name``.

    ``defaults`` is the preset's config shown by :func:`model_info`; without it, the builder's keyword
    defaults are used.
    """

    def deco(fn):
        if name in _REGISTRY and _REGISTRY[name].builder is not fn:
            raise ValueError(f"model {name!r} is already registered")
        d = defaults
        if d is None:
            d = {
                k: p.default
                for k, p in inspect.signature(fn).parameters.items()
                if p.default is not inspect.Parameter.empty
            }
        _REGISTRY[name] = _Entry(name, fn, description, int(default_size), dict(d))
        return fn

    return deco


def list_models() -> list[str]:
    return sorted(_REGISTRY)


def _entry(name: str) -> _Entry:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown architecture {name!r}; registered: {', '.join(list_models())}") from None


def model_info(name: str) -> dict:
    e = _entry(name)
    return {"name": e.name, "description": e.description, "default_size": e.default_size, "config": dict(e.defaults)}


def create_model(name: str, **config):
    """Build the architecture ``name`` with ``config`` overriding its preset."""
    return _entry(name).builder(**config)


def merge_lora(model):
    """Fold LoRA adapters into the base weights (peft ``merge_and_unload``) for the served artefact.

    Returns the same model, now with a plain encoder and ``config["lora_merged"] = True``; models without
    adapters are returned unchanged.
    """
    merge = getattr(model, "merge_lora", None)
    if merge is None:
        return model
    merge()
    return model


# Registration happens on import of the architecture modules (they import torch, not transformers).
from tactile.models import cnn as _cnn  # noqa: E402,F401
from tactile.models import tacvit as _tacvit  # noqa: E402,F401
