"""microinspect bench models: ground truth from label files, detection matching, and the command on stored frames."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from microinspect.bench import models as bm

DATA = Path(__file__).parent / "data" / "models"  # held-out frames (see test_models_shipped.py)
needs_checkpoints = pytest.mark.skipif(
    not (bm.SURFACE_CHECKPOINT.is_file() and bm.TARGETS_CHECKPOINT.is_file()),
    reason="the shipped checkpoints are not in models/")


def test_polygon_mask_and_label_boxes_read_yolo_labels():
    m = bm.polygon_mask("0 0.25 0.25 0.75 0.25 0.75 0.75 0.25 0.75\n", (40, 80))
    assert m.shape == (40, 80)
    ys, xs = np.nonzero(m)
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (20, 60, 10, 30)
    assert not bm.polygon_mask("", (4, 4)).any()
    b = bm.label_boxes("3 0.5 0.5 0.25 0.5\n1 0.1 0.1 0.1 0.1\n", (100, 200))
    np.testing.assert_allclose(b, [[75, 25, 125, 75], [10, 5, 30, 15]])
    assert bm.label_boxes("", (10, 10)).shape == (0, 4)


def test_mask_iou():
    a = np.zeros((10, 10), bool)
    a[:5] = True
    b = np.zeros((10, 10), bool)
    b[:, :5] = True
    assert bm.mask_iou(a, b) == pytest.approx(25 / 75)
    assert bm.mask_iou(None, b) == 0.0
    assert bm.mask_iou(None, np.zeros((3, 3), bool)) == 1.0


def test_match_detections_one_to_one_best_score_first():
    truth = np.array([[100, 100, 106, 106], [200, 200, 260, 240]], float)
    # a tiny target found by a box 3 px off (IoU small, centre inside the grown box), a duplicate of it, a miss
    pred = np.array([[101, 99, 109, 107], [100, 100, 106, 106], [400, 400, 420, 420]], float)
    tp, nd, nt = bm.match_detections(pred, [0.5, 0.9, 0.8], truth)
    assert (tp, nd, nt) == (1, 3, 2)  # the duplicate does not count twice; the far box is a false detection
    # a box covering most of the large target matches by IoU
    tp, _, _ = bm.match_detections(np.array([[205, 205, 255, 238]], float), [0.5], truth)
    assert tp == 1
    # nothing detected / nothing there
    assert bm.match_detections(np.zeros((0, 4)), [], truth) == (0, 0, 2)
    assert bm.match_detections(pred, [1, 1, 1], np.zeros((0, 4))) == (0, 3, 0)


def test_held_out_sets_reads_a_folder_of_exports(tmp_path):
    (tmp_path / "tree" / "nav").mkdir(parents=True)
    (tmp_path / "car" / "ins").mkdir(parents=True)
    sets = bm.held_out_sets(tmp_path, bm.SCENES, 1, 0, tmp_path / "w")
    assert sets == {"tree": tmp_path / "tree", "car": tmp_path / "car"}
    with pytest.raises(Exception, match=r"neither a YOLO-format set \(a data.yaml, or images/ and labels/\) nor an export"):
        bm.held_out_sets(tmp_path / "car" / "ins", bm.SCENES, 1, 0, tmp_path / "w")


@needs_checkpoints
def test_bench_models_on_the_stored_frames():
    res = CliRunner().invoke(bm.cli, ["--data", str(DATA), "--max-frames", "1", "--scenes", "tree,trap"])
    assert res.exit_code == 0, res.output
    lines = res.output.strip().splitlines()
    doc = json.loads(lines[-1])
    comps = {(r["component"], r["scene"]) for r in doc["segmentation"]}
    assert comps == {(c, s) for c in ("yolo-onnx", "color") for s in ("tree", "trap", "all")}
    for comp in ("yolo-onnx", "color"):  # the pooled row: the median over both scenes' frames (one each here)
        by = {r["scene"]: r for r in doc["segmentation"] if r["component"] == comp}
        assert by["all"]["frames"] == 2
        assert by["all"]["iou_median"] == pytest.approx((by["tree"]["iou_median"] + by["trap"]["iou_median"]) / 2,
                                                        abs=1e-4)
    assert doc["config"]["seg_mask_threshold"] == bm.SEGMENTOR_MASK_THRESHOLD
    assert {r["component"] for r in doc["detection"]} == {"yolo-onnx", "blob"}
    for r in doc["segmentation"]:
        assert 0.0 <= r["iou_median"] <= 1.0 and r["ms_median"] > 0
    for r in doc["detection"]:
        assert r["targets"] > 0 and 0.0 <= r["precision"] <= 1.0 and 0.0 <= r["recall"] <= 1.0
    assert doc["config"]["det_input"] == [736, 1280] and doc["config"]["color_depth_gate"] is False
    assert any(line.startswith("yolo-onnx  all") for line in lines)


@needs_checkpoints
def test_detector_conf_sweep_is_monotone_in_detections():
    rows = bm.detector_conf_sweep([DATA / "trap" / "ins"], bm.TARGETS_CHECKPOINT, [0.5, 0.1, 0.3], split="val")
    assert [r[0] for r in rows] == [0.1, 0.3, 0.5]
    dets = [r[3] for r in rows]
    recalls = [r[2] for r in rows]
    assert dets == sorted(dets, reverse=True) and recalls == sorted(recalls, reverse=True)


@needs_checkpoints
def test_segmentor_decode_sweep_matches_single_runs():
    """One network run per frame decoded several ways equals running each decoding on its own."""
    from microinspect.interfaces import NavFrame
    from microinspect.perception.segmentors import YoloOnnxSegmentor

    set_dir = DATA / "tree" / "nav"
    rows = bm.segmentor_decode_sweep([set_dir], bm.SURFACE_CHECKPOINT, [0.7, 0.3], [0.0, 0.5], split="val")
    assert [r[0] for r in rows] == [(0.3, 0.0), (0.3, 0.5), (0.7, 0.0), (0.7, 0.5)]
    for (t, m), med in rows:
        seg = YoloOnnxSegmentor(bm.SURFACE_CHECKPOINT, conf=bm.SEGMENTOR_CONF, mask_threshold=t, box_margin=m)
        ious = []
        for j, p in enumerate(bm._set_images(set_dir, "val")):
            rgb = bm._rgb(p)
            truth = bm.polygon_mask(bm._label(p).read_text(), rgb.shape[:2])
            s = seg.segment(NavFrame(rgb=rgb, depth_m=np.full(rgb.shape[:2], np.nan, np.float32), stamp_s=0.0, seq=j))
            ious.append(bm.mask_iou(None if s is None else s.mask, truth))
        assert med["tree"] == pytest.approx(float(np.median(ious))) and med["all"] == med["tree"]
    with pytest.raises(bm.ConfigError, match="strictly between"):
        bm.segmentor_decode_sweep([set_dir], bm.SURFACE_CHECKPOINT, [1.0])


# --- a YOLO-format set (real photos in use; made ones here) -----------------------------------------------------

def test_real_set_layouts_and_labels(tmp_path):
    from microinspect.bench import real_sets
    from microinspect.errors import ConfigError

    # a folder pair without data.yaml, split folders
    (tmp_path / "pair" / "images" / "test").mkdir(parents=True)
    (tmp_path / "pair" / "labels" / "test").mkdir(parents=True)
    import cv2
    cv2.imwrite(str(tmp_path / "pair" / "images" / "test" / "a.png"), np.zeros((40, 80, 3), np.uint8))
    (tmp_path / "pair" / "labels" / "test" / "a.txt").write_text(
        "0 0.5 0.5 0.25 0.5\n1 0.25 0.25 0.75 0.25 0.75 0.75 0.25 0.75\n2 0.1 0.1 0.2 0.1 0.2 0.2\n")
    rs = real_sets.read_set(tmp_path / "pair")
    assert rs.name == "pair:test" and len(rs.items) == 1 and rs.items[0][1].name == "a.txt"
    with pytest.raises(ConfigError, match="no images/val"):
        real_sets.read_set(tmp_path / "pair", "val")
    rgb, truth = real_sets.load_item(*rs.items[0], surface_ids={1})
    np.testing.assert_allclose(truth.boxes, [[30, 10, 50, 30], [8, 4, 16, 8]])  # the box, the triangle's bbox
    ys, xs = np.nonzero(truth.surface)
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (20, 60, 10, 30)
    _, half = real_sets.load_item(*rs.items[0], surface_ids={1}, width=40)
    np.testing.assert_allclose(half.boxes[0], [15, 5, 25, 15])
    assert real_sets.load_item(*rs.items[0], surface_ids=set())[1].surface is None
    with pytest.raises(ConfigError, match="a.txt:1"):
        real_sets.parse_labels("0 0.5 0.5\n", (10, 10), set(), "a.txt")
    # data.yaml with names: the surface class found by name; a missing split is named
    (tmp_path / "pair" / "data.yaml").write_text("path: .\ntest: images/test\nnames: [whitefly, trap]\n")
    rs = real_sets.read_set(tmp_path / "pair")
    assert rs.names == {0: "whitefly", 1: "trap"} and real_sets.surface_class_ids(rs.names) == {1}
    assert real_sets.surface_class_ids(rs.names, ["whitefly"]) == {0}
    assert real_sets.guess_scene(rs.names) == "trap"
    with pytest.raises(ConfigError, match="has no 'val' set"):
        real_sets.read_set(tmp_path / "pair", "val")
    with pytest.raises(ConfigError, match="not in the set's classes"):
        real_sets.surface_class_ids(rs.names, ["board"])
    with pytest.raises(ConfigError, match="expected a YOLO set"):
        real_sets.read_set(tmp_path)


@needs_checkpoints
def test_bench_models_reports_on_a_yolo_set(tmp_path):
    """Two made whole-trap photos as a YOLO set (trap polygon, insect boxes): rows named after the set, the
    surface IoU and the detection counts from its labels, and no simulated rows with --frames 0."""
    from made_images import made_trap_photo, write_yolo_set

    photos = [made_trap_photo(480, 720, seed=s, insects=30, insect_px=(6, 12)) for s in (1, 2)]
    root = write_yolo_set(tmp_path / "traps", photos, split="test")
    res = CliRunner().invoke(bm.cli, ["--data", str(root), "--frames", "0", "--det-tiling", "auto"])
    assert res.exit_code == 0, res.output
    lines = res.output.strip().splitlines()
    doc = json.loads(lines[-1])
    seg = {r["component"]: r for r in doc["segmentation"]}
    det = {r["component"]: r for r in doc["detection"]}
    assert set(seg) == {"yolo-onnx", "color"} and set(det) == {"yolo-onnx", "blob"}  # like the trap scene
    assert all(r["scene"] == "traps:test" and r["frames"] == 2 for r in doc["segmentation"] + doc["detection"])
    assert seg["yolo-onnx"]["iou_median"] >= 0.9 and seg["color"]["iou_median"] >= 0.9
    assert det["yolo-onnx"]["targets"] == sum(len(b) for _, _, b in photos) == 60
    assert det["yolo-onnx"]["recall"] > 0.3 and det["yolo-onnx"]["precision"] > 0.5
    assert doc["config"]["real"]["surface_classes"] == [1] and doc["config"]["frames"] == 0
    assert any(line.startswith("real set traps:test") for line in lines)
