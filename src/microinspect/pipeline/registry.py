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


def _accepted(factory) -> set[str] | None:
    """The keyword arguments ``factory`` takes (None: any, it has ``**kwargs`` or no readable signature). A factory
    that passes ``**kwargs`` on names the receiver in its ``forwards_to`` attribute."""
    import inspect

    try:
        params = inspect.signature(factory).parameters.values()
    except (TypeError, ValueError):
        return None
    named = {p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    if any(p.kind is p.VAR_KEYWORD for p in params):
        target = getattr(factory, "forwards_to", None)
        rest = None if target is None else _accepted(target)
        return None if rest is None else named | rest
    return named


def check_params(kind: str, name: str, params) -> None:
    """Refuse parameters the backend ``name`` of ``kind`` does not take, before anything is built.

    Raises:
        ConfigError: unknown kind or name, or a parameter the backend has no use for (a checkpoint given to a
            backend that loads none names the backends that do).
    """
    if kind not in _REGISTRY:
        raise ConfigError(f"unknown component kind '{kind}'; kinds are {', '.join(KINDS)}")
    _load(kind)
    if name not in _REGISTRY[kind]:
        raise ConfigError(f"unknown {kind} '{name}'; available: {', '.join(sorted(_REGISTRY[kind])) or 'none'}")
    takes = _accepted(_REGISTRY[kind][name])
    extra = sorted(set(params) - takes) if takes is not None else []
    if not extra:
        return
    if "checkpoint" in extra:
        loaders = [n for n, f in sorted(_REGISTRY[kind].items()) if "checkpoint" in (_accepted(f) or {"checkpoint"})]
        raise ConfigError(f"the {kind} '{name}' loads no checkpoint; pick a backend that does "
                          f"(--{kind} {' or '.join(loaders)}) or drop the checkpoint")
    raise ConfigError(f"the {kind} '{name}' has no parameter {', '.join(repr(x) for x in extra)}; "
                      f"it takes {', '.join(sorted(takes)) or 'none'}")


def create(kind: str, name: str, **kwargs):
    """Build the backend ``name`` of ``kind`` with keyword arguments from the configuration.

    Raises:
        ConfigError: unknown kind or name (the message lists the names there are), or a parameter the backend
            does not take.
    """
    check_params(kind, name, kwargs)
    return _REGISTRY[kind][name](**kwargs)


def component_params(kind: str, component, scene=None) -> dict:
    """The constructor arguments of a configured component (a ``ComponentConfig``).

    A ``yolo-onnx`` backend without a checkpoint gets the shipped one (``models/``) with the model card's
    thresholds; the ``color`` segmentor takes its colour and depth ranges from a simulated ``scene`` unless given.
    """
    params = dict(component.params)
    if component.name == "yolo-onnx" and "checkpoint" not in params and kind in ("segmentor", "detector"):
        from microinspect.perception.yolo import shipped_checkpoint

        path, recommended = shipped_checkpoint(kind)
        params = {**recommended, **params, "checkpoint": str(path)}
    if kind == "segmentor" and component.name == "color" and scene is not None:
        params.setdefault("hsv_range", scene.hsv_range)
        params.setdefault("depth_range_m", scene.depth_range_m)
    return params


def component_slots(config) -> list[tuple[str, object, bool]]:
    """``(kind, ComponentConfig, needed)`` for the segmentor, tracker and detector of a PipelineConfig: the tracker
    is needed only with feedback, the detector only with detection."""
    return [("segmentor", config.segmentor, True), ("tracker", config.tracker, config.feedback),
            ("detector", config.detector, config.detect)]


def components_summary(config, scene=None) -> dict:
    """The components a PipelineConfig builds, ``kind -> {"name", "params"}`` with the parameters they are built with
    (a yolo-onnx backend's shipped checkpoint and thresholds, a colour range taken from the scene), JSON-ready: what a
    run folder's summary records so that it says which models produced it."""
    from microinspect.evaluation.results import jsonable

    return {kind: {"name": comp.name, "params": jsonable(component_params(kind, comp, scene))}
            for kind, comp, needed in component_slots(config) if needed}


def make_component(kind: str, component, scene=None):
    """Build one configured component; the ``blob`` detector without a preset is tuned for a simulated ``scene``
    (gated on the scene's surface colour)."""
    params = component_params(kind, component, scene)
    check_params(kind, component.name, params)
    if kind == "detector" and component.name == "blob" and "preset" not in params and scene is not None:
        from microinspect.perception.detectors import BlobDetector

        return BlobDetector.from_scene(scene, **params)
    return create(kind, component.name, **params)


def make_components(config, scene=None):
    """(segmentor, tracker or None without feedback, detector or None without detection) of a PipelineConfig."""
    segmentor, tracker, detector = (make_component(kind, comp, scene) if needed else None
                                    for kind, comp, needed in component_slots(config))
    return segmentor, tracker, detector
