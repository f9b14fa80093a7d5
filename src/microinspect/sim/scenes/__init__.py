"""The simulator's scenes, generated in code, picked by name.

>>> from microinspect.sim.scenes import SCENES
>>> SCENES
('tree', 'car', 'trap')

``build_scene(name, rng)`` returns a :class:`~microinspect.sim.scenes.base.Scene`: MJCF fragments (assets and
worldbody), the PNG textures they refer to (``Scene.assets``, pass it as MuJoCo's ``assets`` dict) and the ground
truth (target geoms, micro-targets, stand-off start pose). z = 0 is ground level in every scene; the world builder
adds the ground plane and the lights.
"""

from __future__ import annotations

import importlib

import numpy as np

from microinspect.errors import InputError, SimError
from microinspect.sim.scenes.base import MicroTarget, Scene, standalone_xml  # noqa: F401

SCENES: tuple[str, ...] = ("tree", "car", "trap")
_MODULES = {"tree": "microinspect.sim.scenes.tree", "car": "microinspect.sim.scenes.car",
            "trap": "microinspect.sim.scenes.trap"}


def build_scene(name: str, rng: np.random.Generator) -> Scene:
    """Build the scene ``name`` with placement variety drawn from ``rng`` (same seed, same XML and textures).

    Raises:
        SimError: unknown name (the message lists the known ones).
        InputError: ``rng`` is not a ``numpy.random.Generator``.
    """
    if name not in _MODULES:
        raise SimError(f"unknown scene {name!r}; expected one of: {', '.join(SCENES)}")
    if not isinstance(rng, np.random.Generator):
        raise InputError(
            f"rng: expected a numpy.random.Generator (np.random.default_rng(seed)), got {type(rng).__name__}"
        )
    try:
        module = importlib.import_module(_MODULES[name])
    except ModuleNotFoundError as e:  # a scene still being written
        raise SimError(f"scene {name!r} is not available yet ({e})") from None
    return module.build(rng)
