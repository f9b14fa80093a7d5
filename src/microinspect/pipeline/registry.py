"""Registries ``name -> factory`` for the pipeline's components; the configuration names the backend.

A backend module registers itself with a decorator::

    @register("tracker", "medianflow")
    class MedianFlowTracker: ...

and :func:`create` builds one by name, importing the module that provides it on first use so optional
dependencies (onnxruntime, ultralytics) are only needed when that backend is picked.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

from microinspect.errors import ConfigError

KINDS = ("segmentor", "tracker", "detector", "gimbal")

# Where each kind's built-in backends live: importing these modules registers them.
_PROVIDERS: dict[str, tuple[str, ...]] = {
    "segmentor": ("microinspect.perception.segmentors",),
    "tracker": ("microinspect.perception.trackers",),
    "detector": ("microinspect.perception.detectors",),
    "gimbal": ("microinspect.gimbal.links",),
}

_REGISTRY: dict[str, dict[str, Callable]] = {k: {} for k in KINDS}


def register(kind: str, name: str):
    """Class or factory decorator registering a backend under ``kind``/``name``."""
    if kind not in _REGISTRY:
        raise ValueError(f"unknown component kind '{kind}'; kinds are {KINDS}")

    def deco(factory):
        _REGISTRY[kind][name] = factory
        return factory

    return deco


def _load(kind: str) -> None:
    for module in _PROVIDERS.get(kind, ()):
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as e:
            if not e.name or not e.name.startswith("microinspect"):
                raise


def available(kind: str) -> list[str]:
    """The backend names registered for ``kind``."""
    _load(kind)
    return sorted(_REGISTRY[kind])


def create(kind: str, name: str, **kwargs):
    """Build the backend ``name`` of ``kind`` with keyword arguments from the configuration.

    Raises:
        ConfigError: unknown kind or name (the message lists the names there are).
    """
    if kind not in _REGISTRY:
        raise ConfigError(f"unknown component kind '{kind}'; kinds are {', '.join(KINDS)}")
    _load(kind)
    if name not in _REGISTRY[kind]:
        raise ConfigError(f"unknown {kind} '{name}'; available: {', '.join(sorted(_REGISTRY[kind])) or 'none'}")
    return _REGISTRY[kind][name](**kwargs)
