"""Simulator days, flying an earlier run's windows again (--plan-from), and compare scored against the truth."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from microinspect.errors import ConfigError, InputError
from microinspect.sim.days import (
    MOVE_MM,
    START_OFFSET_M,
    START_YAW_DEG,
    scene_on_day,
    start_offset,
    truth_doc,
)
from microinspect.sim.scenes import build_scene


@pytest.fixture(scope="module")
def scenes():
    return {name: build_scene(name, np.random.default_rng(0)) for name in ("tree", "car", "trap")}


def test_day_zero_is_the_scene_as_built(scenes):
    s = scenes["car"]
    same, changes = scene_on_day(s, 0, 0)
    assert same is s and changes == []
    assert np.all(start_offset(0, 0)[0] == 0) and start_offset(0, 0)[1] == 0.0


@pytest.mark.parametrize("name", ["tree", "car", "trap"])
def test_a_day_removes_adds_and_moves_a_fifth_half_of_the_rest_seeded(scenes, name):
    import mujoco

    from microinspect.sim.scenes.base import standalone_xml

    s0 = scenes[name]
    n = len(s0.micro_targets)
    s1, (ch,) = scene_on_day(s0, 0, 1)
    assert len(ch.gone) == round(0.2 * n) and len(ch.new) == round(0.2 * n)
    assert len(s1.micro_targets) == n - len(ch.gone) + len(ch.new)
    assert len(ch.moved_mm) == int(0.5 * (n - len(ch.gone)))
    assert all(MOVE_MM[0] <= v <= MOVE_MM[1] for v in ch.moved_mm.values())
    by0 = {t.name: t for t in s0.micro_targets}
    by1 = {t.name: t for t in s1.micro_targets}
    assert not set(ch.gone) & set(by1) and set(ch.new) <= set(by1) and not set(ch.new) & set(by0)
    for name_, mm in ch.moved_mm.items():  # along the surface, by what the change says
        d = by1[name_].position_W - by0[name_].position_W
        assert 1000 * np.linalg.norm(d) == pytest.approx(mm, abs=1e-6)
        assert abs(d @ by0[name_].normal_W) < 1e-9
    stayed = set(by0) - set(ch.gone) - set(ch.moved_mm)
    assert all(np.array_equal(by0[k].position_W, by1[k].position_W) for k in stayed)
    # Gone targets' geoms leave the world; new ones are there, under their names; the world compiles.
    for g in ch.gone:
        assert f'name="{g}"' not in s1.worldbody_xml
    for g in ch.new:
        assert f'name="{g}"' in s1.worldbody_xml and g.startswith(f"{name}_d1_")
    model = mujoco.MjModel.from_xml_string(standalone_xml(s1), s1.assets)
    assert model.ngeom > 0
    # The drone's start: within the ball and the heading band.
    off = np.asarray(s1.start_position_W) - s0.start_position_W
    assert 0 < np.linalg.norm(off) <= START_OFFSET_M
    assert 0 < abs(math.degrees(s1.start_yaw_rad - s0.start_yaw_rad)) <= START_YAW_DEG
    # Seeded: the same day again is the same scene; another scene seed or day is another.
    again, _ = scene_on_day(s0, 0, 1)
    assert again.worldbody_xml == s1.worldbody_xml
    assert scene_on_day(s0, 1, 1)[1][0].gone != ch.gone or scene_on_day(s0, 1, 1)[1][0].moved_mm != ch.moved_mm


def test_day_two_changes_day_one_and_bad_days_are_refused(scenes):
    s0 = scenes["car"]
    _, changes = scene_on_day(s0, 0, 2)
    assert [c.day for c in changes] == [1, 2]
    s1, _ = scene_on_day(s0, 0, 1)
    assert set(changes[1].gone) <= {t.name for t in s1.micro_targets}
    with pytest.raises(InputError, match="--day"):
        scene_on_day(s0, 0, -1)
    from microinspect.sim.env import SimConfig

    with pytest.raises(ConfigError, match="day"):
        SimConfig.build(scene="car", day=-1)


def test_truth_doc_lists_the_days_targets(scenes):
    from microinspect.geometry.transforms import RigidTransform

    s1, changes = scene_on_day(scenes["car"], 0, 1)
    doc = truth_doc(s1, scene_seed=0, day=1, changes=changes, present={0, 1},
                    partitions=[{"W_T_N": RigidTransform.identity()}])
    assert [t["name"] for t in doc["micro_targets"]] == [t.name for t in s1.micro_targets]
    assert [t["on_swept_surface"] for t in doc["micro_targets"][:3]] == [True, True, False]
    assert doc["changes"][0]["gone"] == list(changes[0].gone) and np.allclose(doc["partitions_W_T_N"][0], np.eye(4))


# --- plan-from --------------------------------------------------------------------------------------------------

def _textured_frame(rng, shift=(0.0, 0.0), scale=1.0):
    """A 640 x 480 navigation frame: a textured rectangle (the surface) on a flat background, moved."""
    tex = cv2.GaussianBlur((rng.random((480, 640)) * 255).astype(np.uint8), (0, 0), 2.0)
    tex = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX)
    mask = np.zeros((480, 640), np.uint8)
    mask[120:360, 200:440] = 255
    M = np.array([[scale, 0, shift[0] + (1 - scale) * 320], [0, scale, shift[1] + (1 - scale) * 240]])
    img = cv2.warpAffine(np.where(mask > 0, tex, 90).astype(np.uint8), M, (640, 480), borderValue=90)
    m = cv2.warpAffine(mask, M, (640, 480), flags=cv2.INTER_NEAREST) > 0
    return np.dstack([img] * 3), m


def _plan(tmp_path, rgb, mask):
    from microinspect.pipeline.plan_from import load_plan, write_plan
    from microinspect.planning.partition import Window

    ex = type("Executor", (), {})()
    ex.first_plan = {"rgb": rgb, "mask": mask, "planned": False,
                     "windows": [Window(220, 140, 258, 161, 1.0, 0, 0), Window(300, 300, 338, 321, 1.0, 1, 0)]}
    write_plan(tmp_path, ex)
    return load_plan(tmp_path)


def test_plan_from_refinds_the_windows_in_a_moved_view(tmp_path):
    from microinspect.pipeline.plan_from import make_planner
    from microinspect.planning.partition import WindowSize

    rng = np.random.default_rng(1)
    rgb0, m0 = _textured_frame(rng)
    rgb1, m1 = _textured_frame(np.random.default_rng(1), shift=(14.0, -9.0), scale=0.9)
    plan = _plan(tmp_path, rgb0, m0)
    windows, kind, message = make_planner(plan)(type("F", (), {"rgb": rgb1})(), m1, WindowSize(38, 21))
    assert kind == "plan_from", message
    # The first window's centre (238.5, 150): moved by the frame's similarity about the image centre.
    expect = 0.9 * (np.array([238.5, 150.0]) - [320, 240]) + [320, 240] + [14.0, -9.0]
    assert np.allclose(windows[0].center_uv, expect, atol=1.0)
    assert (windows[0].width, windows[0].height) == (38, 21) and [w.row for w in windows] == [0, 1]


def test_plan_from_without_a_usable_registration_partitions_afresh_and_says_why(tmp_path):
    from microinspect.pipeline.plan_from import make_planner
    from microinspect.planning.partition import WindowSize

    rgb0, m0 = _textured_frame(np.random.default_rng(1))
    plan = _plan(tmp_path, rgb0, m0)
    other = np.zeros((480, 640), bool)
    other[10:60, 500:630] = True  # another surface, elsewhere, with another texture
    rgb1, _ = _textured_frame(np.random.default_rng(7))
    windows, kind, message = make_planner(plan)(type("F", (), {"rgb": rgb1})(), other, WindowSize(38, 21))
    assert windows is None and kind == "plan_from_failed"
    assert "no usable registration" in message and "partitioning afresh" in message and "overlap" in message


def _smooth_body(rng):
    """A frame with a car-like outline (no similarity of a moved view of it) over a fine texture."""
    tex = cv2.normalize(cv2.GaussianBlur((rng.random((480, 640)) * 255).astype(np.uint8), (0, 0), 3.0), None,
                        60, 200, cv2.NORM_MINMAX)
    mask = np.zeros((480, 640), np.uint8)
    cv2.fillPoly(mask, [np.array([[180, 200], [300, 150], [420, 160], [470, 230], [470, 320], [180, 320]])], 255)
    return np.dstack([np.where(mask > 0, tex, 90).astype(np.uint8)] * 3), mask > 0


def test_plan_from_registers_a_view_the_outlines_similarity_leaves_short_from_their_shape(monkeypatch):
    """A view 10 deg rolled, in perspective and moved, whose features do not match (a car's smooth paint): from
    the outlines' similarity ECC settles at correlation 0.2, from their shape registration it registers; a
    surface of the same outline but another texture is still refused."""
    from microinspect.pipeline import plan_from

    monkeypatch.setattr(plan_from, "_feature_start", lambda *a: (None, 0))
    rgb0, m0 = _smooth_body(np.random.default_rng(1))
    c, s = math.cos(math.radians(10)), math.sin(math.radians(10))
    T = np.array([[1.0, 0, -320], [0, 1, -240], [0, 0, 1]])
    H = np.array([[1.0, 0, 25], [0, 1, -15], [0, 0, 1]]) @ np.linalg.inv(T) @ np.array(
        [[1.0, 0, 0], [0, 1, 0], [1.5e-3, 0, 1]]) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ T
    rgb1 = cv2.warpPerspective(rgb0, H, (640, 480), borderValue=(90, 90, 90))
    m1 = cv2.warpPerspective(m0.astype(np.uint8), H, (640, 480), flags=cv2.INTER_NEAREST) > 0
    assert not plan_from._register(rgb0, m0, rgb1, m1).ok  # the outlines' similarity alone
    reg = plan_from.register_frames(rgb0, m0, rgb1, m1)
    assert reg.ok and reg.start == "outline shape" and reg.correlation > 0.9, reg
    pts = np.array([[[250.0, 200.0], [440.0, 300.0], [320.0, 240.0]]])
    assert np.abs(cv2.perspectiveTransform(pts, reg.H) - cv2.perspectiveTransform(pts, H)).max() < 1.0
    other, _ = _smooth_body(np.random.default_rng(7))
    refused = plan_from.register_frames(other, m0, rgb1, m1)
    assert not refused.ok and "from the outlines' shape: correlation" in refused.reason


def test_plan_from_a_folder_without_a_plan_names_its_version(tmp_path):
    from microinspect.pipeline.plan_from import load_plan

    (tmp_path / "summary.json").write_text(json.dumps({"microinspect_version": "0.0.7"}))
    with pytest.raises(InputError, match=r"no plan/.*0\.0\.7"):
        load_plan(tmp_path)
    with pytest.raises(InputError, match="no such run folder"):
        load_plan(tmp_path / "missing")


def test_run_cli_refuses_plan_from_its_own_out_folder_and_a_folder_without_a_plan(tmp_path, capsys):
    from microinspect.cli.main import main

    assert main(["run", "--scene", "car", "--plan-from", str(tmp_path), "--out", str(tmp_path)]) == 1
    assert "is the --out folder" in capsys.readouterr().err
    assert main(["run", "--scene", "car", "--plan-from", str(tmp_path), "--out", str(tmp_path / "new")]) == 1
    err = capsys.readouterr().err.strip()
    assert "no plan/" in err and len(err.splitlines()) == 1 and not (tmp_path / "new").exists()


# --- compare against the truth ----------------------------------------------------------------------------------

def _truth(path, targets_N, names, day):
    doc = {"scene": "synthetic", "scene_seed": 5, "day": day, "partitions_W_T_N": [np.eye(4).tolist()],
           "micro_targets": [{"name": n, "kind": "target", "size_mm": 12.0, "position_W": list(map(float, p)),
                              "normal_W": [0, 0, -1], "on_swept_surface": True} for n, p in zip(names, targets_N)]}
    (path / "truth.json").write_text(json.dumps(doc))


def test_compare_scores_precision_and_recall_against_the_truth(tmp_path):
    from microinspect.report.compare import compare_runs
    from microinspect.report.compare_truth import score_changes
    from microinspect.report.synthetic import write_synthetic_run

    a = write_synthetic_run(tmp_path / "day0", np.random.default_rng(5), rows=2, cols=4)
    T = a.targets_N_m
    names = [f"t{k}" for k in range(len(T))]
    # Day 1: target 0 moved 2 mm (persists), target 1 gone, one new 5 cm off.
    day1 = np.vstack([T[0] + [0.002, 0.0, 0.0], T[2:], T[1] + [0.0, 0.05, 0.0]])
    b = write_synthetic_run(tmp_path / "day1", np.random.default_rng(5), rows=2, cols=4, offset_uv=(6.0, 3.0),
                            targets_N_m=day1)
    _truth(a.path, T, names, 0)
    _truth(b.path, day1, [names[0], *names[2:], "new0"], 1)
    c = compare_runs(a.path, b.path, tmp_path / "cmp")
    assert (len(c.gone), len(c.new)) == (1, 1)
    assert c.truth["precision"] == 1.0 and c.truth["recall"] == 1.0 and c.truth["true_changes"] == 2
    assert c.truth["persisting_right"] == len(T) - 1
    doc = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    assert doc["precision"] == 1.0 and doc["recall"] == 1.0
    assert doc["resolution"]["note"] is None  # the same rig at the same range: nothing to say
    assert doc["resolution"]["a"]["gsd_median_mm"] == pytest.approx(doc["resolution"]["b"]["gsd_median_mm"], rel=0.2)
    # A wrong claim counts: calling a persisting finding gone halves the precision, misses nothing.
    da = json.loads((a.path / "report" / "report.json").read_text())
    db = json.loads((b.path / "report" / "report.json").read_text())
    ta, tb = (json.loads((p / "truth.json").read_text()) for p in (a.path, b.path))
    pairs = [(i, j, d) for i, j, d in c.persisting]
    s = score_changes(da, db, ta, tb, pairs[1:], [*c.gone, pairs[0][0]], c.new)
    assert s["precision"] == pytest.approx(2 / 3, abs=1e-4) and s["recall"] == 1.0
    tb["scene"] = "other"
    with pytest.raises(InputError, match="different surfaces"):
        score_changes(da, db, ta, tb, pairs, c.gone, c.new)


def test_compare_says_when_one_run_resolves_less_and_at_what_range_it_would_not():
    from microinspect.report.compare import RESOLUTION_RATIO_MAX, resolution_note

    def doc(gsd, rng):
        return {"captures": [{"gsd_normal_mm": g} for g in (gsd * 0.98, gsd, gsd * 1.02)],
                "resolution": {"range_m": rng, "budget_mm": 0.2257, "px_across": 6.0, "coverage_at_resolution": 0.0}}

    a, b = doc(0.236, [1.40, 1.47]), doc(0.3075, [1.84, 1.94])  # a revisit flown 0.4 m farther
    r = resolution_note(a, b)
    assert (r["a"]["gsd_median_mm"], r["b"]["range_m"]) == (0.236, [1.84, 1.94])
    k = 0.236 / 0.3075
    assert r["note"].startswith("run B resolves 0.307 mm/px against A's 0.236 (x1.30)")
    assert f"flown at {1.84 * k:.2f}-{1.94 * k:.2f} m it would match A" in r["note"]
    assert f"under {6 * 0.3075:.2f} mm (6 px) that B did not find" in r["note"]
    assert resolution_note(b, a)["note"].startswith("run A resolves 0.307")  # whichever is coarser
    assert resolution_note(a, doc(0.236 * RESOLUTION_RATIO_MAX * 0.99, [1.7, 1.8]))["note"] is None
    assert resolution_note(a, {"captures": [], "resolution": {}})["note"] is None  # an old report: no GSD
    stopped = {"captures": [], "resolution": {}, "mosaic": {"placed": 0}}  # a run stopped before its first capture
    assert resolution_note(stopped, {**a, "mosaic": {"placed": 3}})["note"].startswith(
        "run A placed no capture in its mosaic: the other's findings can be neither paired nor told gone or new")
    assert resolution_note(a, stopped)["note"].startswith("run B placed no capture")


def test_compare_refuses_a_run_folder_of_an_older_version(tmp_path):
    from microinspect.report.compare import compare_runs
    from microinspect.report.synthetic import write_synthetic_run

    a = write_synthetic_run(tmp_path / "a", np.random.default_rng(5), rows=1, cols=3)
    b = write_synthetic_run(tmp_path / "b", np.random.default_rng(5), rows=1, cols=3)
    compare_runs(a.path, b.path, tmp_path / "cmp")  # builds both reports
    doc = json.loads((b.path / "report" / "report.json").read_text())
    doc["summary"]["microinspect_version"] = "0.0.3"
    (b.path / "report" / "report.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"0\.0\.3"):
        compare_runs(a.path, b.path, tmp_path / "cmp2")
    assert not (tmp_path / "cmp2").exists()


@pytest.mark.slow
def test_run_day_one_flies_day_zeros_windows(tmp_path, capsys):
    """The README's ``run --day 1 --plan-from``: day 0 short, then day 1 from its plan (truth and events)."""
    from microinspect.cli.main import main

    base = ["--scene", "car", "--max-time", "2", "--quiet"]
    assert main(["run", *base, "--out", str(tmp_path / "d0")]) == 0
    assert (tmp_path / "d0" / "plan" / "plan.json").is_file()
    assert main(["run", *base, "--day", "1", "--plan-from", str(tmp_path / "d0"), "--out", str(tmp_path / "d1")]) == 0
    events = [json.loads(line) for line in (tmp_path / "d1" / "events.jsonl").read_text().splitlines()]
    plan = [e for e in events if e["kind"] in ("plan_from", "plan_from_failed")]
    assert len(plan) == 1 and plan[0]["kind"] == "plan_from", plan
    t0, t1 = (json.loads((tmp_path / d / "truth.json").read_text()) for d in ("d0", "d1"))
    assert (t0["day"], t1["day"]) == (0, 1) and t1["changes"][0]["gone"]
    s = json.loads((tmp_path / "d1" / "summary.json").read_text())
    assert s["day"] == 1 and s["plan_from"] == str(tmp_path / "d0") and "day" not in json.loads(
        (tmp_path / "d0" / "summary.json").read_text())
