"""The backend tables ``kind -> name -> factory`` of the pipeline's components; the configuration names the backend.

A backend module registers itself with a decorator::

    @register("tracker", "medianflow")
    class MedianFlowTracker: ...

and :func:`create` builds one by name, importing the module that provides it on first use so optional
dependencies (onnxruntime, ultralytics) are only needed when that backend is picked. A backend's own special
cases travel with its entry: ``defaults`` fills parameters the configuration left out (the shipped checkpoint of
``yolo-onnx``), ``forwards_to`` names the class a factory passes ``**kwargs`` on to (so parameters are checked
against it; a class's ``**kwargs`` are followed to its base class's ``__init__`` without it). Before anything is
built, :func:`check_params` refuses, each in one line naming the parameter, an unknown parameter (with the ones
there are), a required one left out (and how to give it) and a value of the wrong plain type (``int``, ``float``,
``bool``, ``str``, as the constructor annotates it); ranges are each backend's own checks. Tuning for a simulated scene is the simulator's business
(:func:`microinspect.perception.presets.tuned_for_scene`), not the table's.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass

from microinspect.errors import ConfigError
from microinspect.interfaces.values import jsonable

KINDS = ("segmentor", "tracker", "detector", "gimbal")

# Where each kind's built-in backends live: importing these modules registers them.
_PROVIDERS: dict[str, tuple[str, ...]] = {
    "segmentor": ("microinspect.perception.segmentors",),
    "tracker": ("microinspect.perception.trackers",),
    "detector": ("microinspect.perception.detectors",),
    "gimbal": ("microinspect.gimbal.links",),
}

@dataclass(frozen=True)
class Backend:
    """One entry of a table: how to build the backend, and what its configuration needs.

    Attributes:
        factory: class or function called with the configured parameters.
        forwards_to: the class a ``**kwargs`` factory passes its parameters on to (for the parameter check).
        defaults: ``params -> params`` filling what the configuration left out (e.g. a shipped checkpoint).
    """

    factory: Callable
    forwards_to: Callable | None = None
    defaults: Callable[[dict], dict] | None = None


_REGISTRY: dict[str, dict[str, Backend]] = {k: {} for k in KINDS}


def register(kind: str, name: str, *, forwards_to: Callable | None = None,
             defaults: Callable[[dict], dict] | None = None):
    """Class or factory decorator registering a backend under ``kind``/``name`` (see :class:`Backend`)."""
    if kind not in _REGISTRY:
        raise ValueError(f"unknown component kind '{kind}'; kinds are {KINDS}")

    def deco(factory):
        _REGISTRY[kind][name] = Backend(factory, forwards_to, defaults)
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


def _chain(factory, forwards_to=None) -> tuple[dict, bool, list[str]]:
    """Every keyword parameter ``factory`` takes (``name -> inspect.Parameter``, the nearest definition first),
    following its ``**kwargs`` on to ``forwards_to`` when the entry names it or, for a class, to the base class
    ``__init__`` that its ``super().__init__(**kwargs)`` reaches (the trackers' shared checks); whether the
    chain ends open (``**kwargs`` going nowhere known, or no readable signature: any name may be right); and the
    parameters ``factory`` itself needs (no default; those of a class it forwards to are its business)."""
    import inspect

    keyword = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    out: dict = {}
    required: list[str] = []
    func, drop_self = factory, False  # drop_self: func is a base class's __init__, its first parameter self
    for step in range(16):  # no real chain is this deep; stop rather than loop
        if not drop_self:  # a factory (the entry's or the one it forwards to): a class starts at its own __init__
            cls = func if isinstance(func, type) else None
            owner = None if cls is None else next((c for c in cls.__mro__ if "__init__" in vars(c)), object)
        try:
            params = list(inspect.signature(func).parameters.values())[1 if drop_self else 0:]
        except (TypeError, ValueError):
            return out, True, required
        if step == 0:
            required = [p.name for p in params if p.kind in keyword and p.default is inspect.Parameter.empty]
        for p in params:
            if p.kind in keyword:
                out.setdefault(p.name, p)
        if not any(p.kind is p.VAR_KEYWORD for p in params):
            return out, False, required
        if forwards_to is not None:
            func, forwards_to, drop_self = forwards_to, None, False
            continue
        if cls is None or owner is object:
            return out, True, required
        mro = cls.__mro__
        base = next((c for c in mro[mro.index(owner) + 1:] if "__init__" in vars(c)), object)
        if base is object:
            return out, True, required
        func, owner, drop_self = base.__init__, base, True
    return out, True, required


def _takes(entry: Backend) -> set[str] | None:
    """The keyword arguments the entry's factory takes (None: any, it has ``**kwargs`` going nowhere known or no
    readable signature); with ``**kwargs``, those of ``forwards_to`` too when the entry names it, and for a class
    those of the base class ``__init__`` its ``super().__init__(**kwargs)`` reaches."""
    declared, open_, _ = _chain(entry.factory, entry.forwards_to)
    return None if open_ else set(declared)


#: The plain types a parameter's annotation may name for :func:`_check_types` (anything else is not checked here:
#: the backend validates it).
_PLAIN = {"int": "an integer", "float": "a number", "bool": "true or false", "str": "a string", "None": "null"}


def _plain_types(annotation) -> list[str] | None:
    """The names of the plain types of an annotation such as ``int``, ``float | None`` (a string under
    ``from __future__ import annotations``), or None when it names anything else (or nothing)."""
    import inspect

    if annotation is inspect.Parameter.empty:
        return None
    if isinstance(annotation, str):
        parts = [a.strip() for a in annotation.split("|")]
    else:
        args = getattr(annotation, "__args__", None)
        items = args if args is not None and type(annotation).__name__ == "UnionType" else (annotation,)
        parts = ["None" if a is None or a is type(None) else getattr(a, "__name__", "?") for a in items]
    return parts if parts and all(a in _PLAIN for a in parts) else None


def _is(value, plain: str) -> bool:
    import numbers

    import numpy as np

    is_bool = isinstance(value, bool | np.bool_)  # numpy's too, as the trackers' own checks have it
    if plain == "None":
        return value is None
    if plain == "bool":
        return is_bool
    if plain == "str":
        return isinstance(value, str)
    if is_bool:
        return False
    if plain == "int":
        return isinstance(value, numbers.Integral) or (isinstance(value, float) and value.is_integer())
    return isinstance(value, numbers.Real)  # float: an integer is a number too


def _check_types(kind: str, name: str, params, declared: dict) -> None:
    for key, value in params.items():
        p = declared.get(key)
        plain = None if p is None else _plain_types(p.annotation)
        if plain is None or any(_is(value, t) for t in plain):
            continue
        want = " or ".join(_PLAIN[t] for t in plain)
        hint = ""
        if "str" in plain and isinstance(value, bool):
            hint = " (YAML reads on, off, yes, no as true or false: quote the word, e.g. 'off')"
        raise ConfigError(f"the {kind} '{name}' parameter {key}={value!r}: expected {want}{hint}; fix it in the "
                          f"{kind}'s params")


def _entry(kind: str, name: str) -> Backend:
    if kind not in _REGISTRY:
        raise ConfigError(f"unknown component kind '{kind}'; kinds are {', '.join(KINDS)}")
    _load(kind)
    if name not in _REGISTRY[kind]:
        raise ConfigError(f"unknown {kind} '{name}'; available: {', '.join(sorted(_REGISTRY[kind])) or 'none'}")
    return _REGISTRY[kind][name]


def _check(kind: str, name: str, params, *, fill_defaults: bool) -> None:
    entry = _entry(kind, name)
    declared, open_, required = _chain(entry.factory, entry.forwards_to)
    takes = None if open_ else set(declared)
    extra = sorted(set(params) - takes) if takes is not None else []
    if "checkpoint" in extra:
        loaders = [n for n, e in sorted(_REGISTRY[kind].items()) if "checkpoint" in (_takes(e) or {"checkpoint"})]
        raise ConfigError(f"the {kind} '{name}' loads no checkpoint; pick a backend that does "
                          f"(--{kind} {' or '.join(loaders)}) or drop the checkpoint")
    if extra:
        from microinspect.errors import closest_name

        close = [c for c in (closest_name(x, takes) for x in extra) if c]
        meant = f" (did you mean {', '.join(repr(c) for c in close)}?)" if close else ""
        raise ConfigError(f"the {kind} '{name}' has no parameter {', '.join(repr(x) for x in extra)}{meant}; "
                          f"it takes {', '.join(sorted(takes)) or 'none'}")
    given = set(entry.defaults(dict(params)) if fill_defaults and entry.defaults is not None else params)
    missing = [p for p in required if p not in given]
    if missing:
        how = f"{kind}: {{name: {name}, params: {{{', '.join(f'{m}: ...' for m in missing)}}}}}"
        cli = (f", or on the run command line --{kind}-checkpoint FILE"
               if missing == ["checkpoint"] and kind in ("segmentor", "detector") else "")
        raise ConfigError(f"the {kind} '{name}' needs the parameter{'s' if len(missing) > 1 else ''} "
                          f"{', '.join(repr(m) for m in missing)}: give {'them' if len(missing) > 1 else 'it'} in "
                          f"the configuration ({how}){cli}")
    _check_types(kind, name, params, declared)


def check_params(kind: str, name: str, params) -> None:
    """Refuse parameters the backend ``name`` of ``kind`` does not take, lacks or has of the wrong type, before
    anything is built. The backend's ``defaults`` count as given (a ``yolo-onnx`` backend without a checkpoint
    gets the shipped one).

    Raises:
        ConfigError: unknown kind or name, a parameter the backend has no use for (a checkpoint given to a
            backend that loads none names the backends that do), a required one missing, or a value whose type
            is not the one its annotation names (``int``, ``float``, ``bool``, ``str``, optionally ``| None``).
    """
    _check(kind, name, params, fill_defaults=True)


def create(kind: str, name: str, **kwargs):
    """Build the backend ``name`` of ``kind`` with keyword arguments from the configuration.

    Raises:
        ConfigError: unknown kind or name (the message lists the names there are), a parameter the backend
            does not take or needs and was not given, or one of the wrong type (:func:`check_params`; the
            ``defaults`` are not applied here: :func:`make_component` does that).
    """
    _check(kind, name, kwargs, fill_defaults=False)
    return _REGISTRY[kind][name].factory(**kwargs)


def component_params(kind: str, component) -> dict:
    """The constructor arguments of a configured component (a ``ComponentConfig``): its params, completed by the
    backend's ``defaults`` (a ``yolo-onnx`` backend without a checkpoint gets the shipped one with the model card's
    thresholds).

    Raises:
        ConfigError: unknown kind or backend name.
    """
    if kind not in _REGISTRY:
        raise ConfigError(f"unknown component kind '{kind}'; kinds are {', '.join(KINDS)}")
    _load(kind)
    params = dict(component.params)
    entry = _REGISTRY[kind].get(component.name)
    if entry is not None and entry.defaults is not None:
        params = entry.defaults(params)
    return params


def component_slots(config) -> list[tuple[str, object, bool]]:
    """``(kind, ComponentConfig, needed)`` for the segmentor, tracker and detector of a PipelineConfig: the tracker
    is needed only with feedback, the detector only with detection."""
    return [("segmentor", config.segmentor, True), ("tracker", config.tracker, config.feedback),
            ("detector", config.detector, config.detect)]


def components_summary(config) -> dict:
    """The components a PipelineConfig builds, ``kind -> {"name", "params"}`` with the parameters they are built with
    (a yolo-onnx backend's shipped checkpoint and thresholds), JSON-ready: what a run folder's summary records so that
    it says which models produced it."""
    return {kind: {"name": comp.name, "params": jsonable(component_params(kind, comp))}
            for kind, comp, needed in component_slots(config) if needed}


def make_component(kind: str, component):
    """Build one configured component."""
    return create(kind, component.name, **component_params(kind, component))


def make_components(config):
    """(segmentor, tracker or None without feedback, detector or None without detection) of a PipelineConfig."""
    segmentor, tracker, detector = (make_component(kind, comp) if needed else None
                                    for kind, comp, needed in component_slots(config))
    return segmentor, tracker, detector
