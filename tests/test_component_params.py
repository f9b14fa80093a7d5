"""A component's parameters are checked where the CLI builds it (the registry), each mistake refused in one line
that names the component, the parameter and the fix: an unknown name, a wrong type, a value out of range, a
required parameter left out."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from cli_checks import one_line_error
from microinspect.errors import ConfigError
from microinspect.interfaces import registry
from microinspect.interfaces.config import ComponentConfig
from microinspect.interfaces.registry import check_params, create, make_component

TRACKERS = ("flow", "medianflow", "kcf", "csrt")
H, W = 240, 320
BOX = (80.0, 60.0, 160.0, 120.0)


def _refused(kind: str, name: str, **params) -> str:
    """The one-line ConfigError that building ``name`` with ``params`` through the registry raises."""
    with pytest.raises(ConfigError) as e:
        make_component(kind, ComponentConfig(name=name, params=params))
    msg = str(e.value)
    assert "\n" not in msg, msg
    return msg


# --- unknown parameters -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind, name, valid, extra", [
    *[("tracker", n, "max_jump_frac", {}) for n in TRACKERS],
    ("segmentor", "color", "hsv_range", {}),
    ("segmentor", "yolo-onnx", "conf", {}),
    ("segmentor", "ultralytics", "conf", {"checkpoint": "best.pt"}),
    ("detector", "blob", "min_contrast", {}),
    ("detector", "yolo-onnx", "tiling", {}),
])
def test_an_unknown_parameter_is_refused_naming_the_valid_ones(kind, name, valid, extra):
    msg = _refused(kind, name, bogus=3, **extra)
    assert f"the {kind} '{name}' has no parameter 'bogus'" in msg and valid in msg, msg
    with pytest.raises(ConfigError, match="bogus"):
        check_params(kind, name, {"bogus": 3, **extra})  # what `run --segmentor/--detector` checks up front


def test_flow_names_its_own_parameters_and_the_shared_checks():
    """flow passes **checks on to the shared lost-track checks: both are what it takes, and a typo is matched."""
    msg = _refused("tracker", "flow", max_corer=30)
    assert "did you mean 'max_corners'" in msg
    assert "win_px" in msg and "min_visible_frac" in msg and "downscale" in msg


# --- wrong types --------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind, name, params, says", [
    ("tracker", "flow", {"max_corners": "many"}, "max_corners='many': expected an integer"),
    ("tracker", "flow", {"max_corners": True}, "max_corners=True: expected an integer"),
    ("tracker", "flow", {"max_corners": 2.5}, "max_corners=2.5: expected an integer"),
    ("tracker", "flow", {"fb_max_px": "1px"}, "fb_max_px='1px': expected a number"),
    ("tracker", "medianflow", {"min_ncc": "high"}, "min_ncc='high': expected a number or null"),
    ("tracker", "kcf", {"min_visible_frac": [0.5]}, "min_visible_frac=[0.5]: expected a number"),
    ("segmentor", "color", {"min_area_px": "big"}, "min_area_px='big': expected an integer"),
    ("detector", "blob", {"polarity": 3}, "polarity=3: expected a string"),
    ("detector", "yolo-onnx", {"tiling": False}, "quote the word"),  # YAML's `tiling: off`
])
def test_a_wrong_type_is_refused_naming_the_parameter_and_the_type(kind, name, params, says):
    assert says in _refused(kind, name, **params)


def test_numbers_of_any_fitting_type_are_taken():
    tr = create("tracker", "flow", max_corners=40.0, quality_level=np.float32(0.05), win_px=np.int64(9),
                fb_max_px=2, min_ncc=None)
    assert (tr.max_corners, tr.win, tr.min_ncc) == (40, (9, 9), None)
    assert isinstance(tr.max_corners, int)


# --- ranges -------------------------------------------------------------------------------------------------------

FLOW_BAD = [
    ("max_corners", -5), ("max_corners", 0), ("max_corners", 4),  # fewer than min_inliers (6)
    ("quality_level", -1), ("quality_level", 0), ("quality_level", 1.0),
    ("min_distance_px", -1), ("win_px", 0), ("win_px", 2), ("max_level", -3),
    ("fb_max_px", 0), ("fb_max_px", float("nan")), ("ransac_px", -1.5), ("ransac_px", float("inf")),
    ("min_inliers", 2), ("reseed_below", -1), ("seed_margin_px", -8), ("mask_margin_px", 21),
]
SHARED_BAD = [
    ("max_jump_frac", 0), ("max_scale_step", -0.1), ("min_scale", 1.5), ("min_scale", 0), ("max_scale", 0.9),
    ("min_visible_frac", 1.5), ("min_ncc", 2), ("min_texture", -1), ("downscale", 0), ("downscale", 2.0),
]


@pytest.mark.parametrize("key, value", FLOW_BAD, ids=[f"{k}={v}" for k, v in FLOW_BAD])
def test_flow_refuses_a_value_that_breaks_opencv_or_the_algorithm(key, value):
    """These crashed mid-run (max_corners -5, quality_level -1: AttributeError '_angle') or made every frame fail
    inside OpenCV (win_px 0, max_level -3: a run of 3.5 % coverage that exited 0)."""
    msg = _refused("tracker", "flow", **{key: value})
    assert msg.startswith(f"flow tracker {key}: expected ") and f"got {value!r}" in msg, msg


@pytest.mark.parametrize("name", TRACKERS)
@pytest.mark.parametrize("key, value", SHARED_BAD, ids=[f"{k}={v}" for k, v in SHARED_BAD])
def test_every_tracker_refuses_a_bad_lost_track_check(name, key, value):
    msg = _refused("tracker", name, **{key: value})
    assert msg.startswith(f"{name} tracker {key}: expected "), msg


def test_flow_takes_the_edges_of_its_ranges():
    tr = create("tracker", "flow", win_px=3, max_level=0, quality_level=0.5, min_distance_px=0, reseed_below=0,
                seed_margin_px=0, mask_margin_px=20, max_corners=6, min_inliers=6, min_ncc=-1.0, min_visible_frac=0)
    assert tr.win == (3, 3) and tr.max_level == 0


def test_a_flow_init_that_fails_in_opencv_is_a_lost_track(monkeypatch):
    """The similarity exists from construction on: an OpenCV error at init is a lost track, not an
    AttributeError at the next update."""
    img = np.dstack([(np.random.default_rng(0).random((H, W)) * 255).astype(np.uint8)] * 3)

    def broken(*args, **kwargs):
        raise cv2.error("goodFeaturesToTrack failed")

    tr = create("tracker", "flow")
    monkeypatch.setattr(cv2, "goodFeaturesToTrack", broken)
    tr.init(img, BOX)
    r = tr.update(img)
    assert not r.ok and "init failed in OpenCV" in r.reason and r.rotation_rad == 0.0


# --- required parameters ------------------------------------------------------------------------------------------

def test_a_missing_checkpoint_says_how_to_give_it():
    msg = _refused("segmentor", "ultralytics")
    assert "needs the parameter 'checkpoint'" in msg
    assert "params: {checkpoint: ...}" in msg and "--segmentor-checkpoint" in msg
    with pytest.raises(ConfigError, match="needs the parameter 'checkpoint'"):
        check_params("segmentor", "ultralytics", {})  # `run --segmentor ultralytics`, before the simulator starts
    with pytest.raises(ConfigError, match="needs the parameter 'checkpoint'"):
        create("detector", "yolo-onnx")  # create fills no defaults: make_component does


@pytest.mark.skipif(not (Path(__file__).resolve().parents[1] / "models" / "yolo11n-seg-surface.onnx").is_file(),
                    reason="the shipped models are not in this checkout")
def test_a_shipped_default_counts_as_given():
    check_params("segmentor", "yolo-onnx", {})
    check_params("detector", "yolo-onnx", {"conf": 0.2})


def test_the_checks_are_the_registry_s_for_any_backend(monkeypatch):
    """A backend registered later gets the same checks: its required parameters, its annotated types, and the
    parameters its **kwargs pass on to a base class."""

    class Base:
        def __init__(self, *, gain: float = 1.0):
            self.gain = gain

    class Thing(Base):
        def __init__(self, path: str, count: int = 1, **kwargs):
            super().__init__(**kwargs)
            self.path, self.count = path, count

    monkeypatch.setitem(registry._REGISTRY["detector"], "thing", registry.Backend(Thing))
    assert create("detector", "thing", path="x", count=2, gain=3).gain == 3
    with pytest.raises(ConfigError, match="needs the parameter 'path'"):
        create("detector", "thing", count=2)
    with pytest.raises(ConfigError, match=r"has no parameter 'gian' \(did you mean 'gain'\?\); it takes count, "
                                          r"gain, path"):
        create("detector", "thing", path="x", gian=3)
    with pytest.raises(ConfigError, match="gain='loud': expected a number"):
        create("detector", "thing", path="x", gain="loud")


# --- the command line ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("params, says", [
    ("{bogus: 3}", "the tracker 'flow' has no parameter 'bogus'; it takes "),
    ("{win_px: 0}", "flow tracker win_px: expected an integer >= 3"),
], ids=["unknown", "out-of-range"])
def test_run_refuses_a_bad_tracker_param_in_one_line(tmp_path, capsys, params, says):
    pytest.importorskip("mujoco")
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"tracker: {{name: flow, params: {params}}}\n")
    out = tmp_path / "o"
    err = one_line_error(capsys, ["run", "--scene", "tree", "--config", cfg, "--max-time", "1", "--quiet",
                                  "--out", out])
    assert says in err, err
    assert not out.exists()
