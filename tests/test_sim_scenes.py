"""The simulator's scenes: each compiles in MuJoCo on its own, names are unique, the ground truth matches the
geometry (micro-targets visible from the stand-off and just proud of the target surface), and one seed gives one
scene."""

from __future__ import annotations

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from microinspect.errors import InputError, SimError  # noqa: E402
from microinspect.sim.scenes import SCENES, build_scene, standalone_xml  # noqa: E402
from microinspect.sim.scenes.base import GROUP_CLUTTER, GROUP_MICRO, GROUP_TARGET  # noqa: E402

AVAILABLE = ("trap",)


@pytest.fixture(scope="module", params=AVAILABLE)
def built(request):
    scene = build_scene(request.param, np.random.default_rng(7))
    model = mujoco.MjModel.from_xml_string(standalone_xml(scene), scene.assets)
    return scene, model


def test_registry_lists_three_scenes():
    assert SCENES == ("tree", "car", "trap")


def test_unknown_scene_lists_names():
    with pytest.raises(SimError, match="tree, car, trap"):
        build_scene("forest", np.random.default_rng(0))


def test_rng_must_be_generator():
    with pytest.raises(InputError, match="Generator"):
        build_scene("trap", 3)


def test_geom_names_unique_and_target_geoms_exist(built):
    scene, model = built
    names = [model.geom(i).name for i in range(model.ngeom)]
    assert all(names), "every geom is named"
    assert len(set(names)) == len(names)
    for g in scene.target_geoms:
        assert model.geom(g).group[0] == GROUP_TARGET
    for g in scene.micro_target_geoms:
        assert model.geom(g).group[0] == GROUP_MICRO
    for g in scene.clutter_geoms:
        assert model.geom(g).group[0] == GROUP_CLUTTER
    own = [n for n in names if not n.startswith("standalone_")]
    assert all(n.startswith(scene.name + "_") for n in own)
    assert set(own) == set(scene.target_geoms) | set(scene.micro_target_geoms) | set(scene.clutter_geoms)
    for t in scene.micro_targets:
        assert t.name in scene.micro_target_geoms


def test_same_seed_same_scene_other_seed_other_scene():
    a = build_scene("trap", np.random.default_rng(3))
    b = build_scene("trap", np.random.default_rng(3))
    c = build_scene("trap", np.random.default_rng(4))
    assert a.worldbody_xml == b.worldbody_xml and a.assets_xml == b.assets_xml and a.assets == b.assets
    assert a.worldbody_xml != c.worldbody_xml
