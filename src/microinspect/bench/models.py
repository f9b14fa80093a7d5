"""``microinspect bench models``: the shipped YOLO checkpoints against the classical components, on held-out frames.

On simulator frames the models never saw (a fresh export of :mod:`microinspect.learning.dataset` with a seed distinct
from the training data's, or ``--data``), per scene:

* surface segmentation: the ``yolo-onnx`` segmentor with ``models/`` 's surface checkpoint and the ``color``
  segmentor (the scene's HSV range, as ``sim/session.py`` builds it) against the ground-truth surface mask
  (the label polygons filled): IoU per frame, median and 10th percentile. The data sets carry no depth, so the
  colour segmentor runs **without its depth gate** here (in a simulated run it also has depth, which removes
  same-coloured things far behind the surface).
* micro-target detection: the ``yolo-onnx`` detector (full-resolution 1280x720 input, at the score threshold it
  is run with, ``--det-conf``) and the ``blob`` detector (``BlobDetector.from_scene``: the scene's preset and
  surface gate, as ``sim/session.py`` builds it) against the label boxes, class-agnostic (the pipeline counts a
  target found whatever its class): a detection matches a target when its centre lies inside the target's box
  grown by ``--match-margin`` px on each side or their IoU is at least 0.3; each target is matched at most once,
  best score first. Precision = matched detections / detections, recall = matched targets / targets.
* time: per-frame wall time of each component's call (pre-processing, ONNX Runtime, decoding), median over the
  frames after one warm-up call, on this machine's CPU, every component in the same run so a busy machine slows
  them alike.

``--data DIR`` naming a **YOLO-format set** (a data.yaml, or images/ and labels/ folders: real photos labelled
by hand; :mod:`microinspect.bench.real_sets` documents the layout) evaluates the same components on it, one row
per component named after the set, beside the simulated held-out rows (generated as without ``--data``;
``--frames 0`` leaves them out). Its surface classes' polygons are the segmentation truth where the set labels
them, every other object a target. ``--width`` resizes its images first (the inspection camera is 1280 wide).

A table and one JSON line; never a pass/fail. The goals (issue 9): surface IoU median >= 0.9, detection recall
>= 0.8 at precision >= 0.8.
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import click
import cv2
import numpy as np

from microinspect.errors import ConfigError
from microinspect.perception.yolo import SHIPPED_CHECKPOINTS

SCENES = ("tree", "car", "trap")
#: The repository's models/ folder (the shipped checkpoints and their model card).
MODELS_DIR = Path(__file__).resolve().parents[3] / "models"
SURFACE_CHECKPOINT = MODELS_DIR / "yolo11n-seg-surface.onnx"
TARGETS_CHECKPOINT = MODELS_DIR / "yolo11n-microtargets.onnx"
#: The score thresholds the shipped models are run with: the model card's recommendation, as ``microinspect run``
#: uses them (:data:`microinspect.perception.yolo.SHIPPED_CHECKPOINTS`). The detector's 0.40 maximises the smallest
#: per-scene F1 on the training data's val splits (:func:`detector_conf_sweep` per scene); the segmentor's 0.15
#: keeps the surface in val frames where the paper's 0.27 finds none.
DETECTOR_CONF = float(SHIPPED_CHECKPOINTS["detector"][1]["conf"])
SEGMENTOR_CONF = float(SHIPPED_CHECKPOINTS["segmentor"][1]["conf"])
#: The segmentor's mask probability threshold (chosen on the val split with :func:`segmentor_decode_sweep`).
SEGMENTOR_MASK_THRESHOLD = float(SHIPPED_CHECKPOINTS["segmentor"][1]["mask_threshold"])
SEGMENTOR_BOX_MARGIN = float(SHIPPED_CHECKPOINTS["segmentor"][1]["box_margin"])
#: The detector's tiling mode (:mod:`microinspect.perception.tiling`; 1280x720 frames fit its input untiled).
DETECTOR_TILING = str(SHIPPED_CHECKPOINTS["detector"][1].get("tiling", "off"))
#: The seed of the held-out frames generated when no --data is given (the shipped models trained on seed 1).
HELD_OUT_SEED = 1000


# --- reading a data set -------------------------------------------------------------------------------------------

def _images(d: Path) -> list[Path]:
    return sorted(p for p in d.glob("*") if p.suffix.lower() in (".png", ".jpg", ".jpeg"))


def _label(img: Path) -> Path:
    parts = list(img.parts)
    i = len(parts) - 1 - parts[::-1].index("images")
    parts[i] = "labels"
    return Path(*parts).with_suffix(".txt")


def _rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ConfigError(f"cannot read image '{path}'")
    return np.ascontiguousarray(bgr[..., ::-1])


def polygon_mask(label_text: str, shape_hw: tuple[int, int]) -> np.ndarray:
    """The (H, W) bool union of the YOLO polygons of a label file (normalised pixel-centre vertices)."""
    H, W = shape_hw
    m = np.zeros((H, W), np.uint8)
    for line in label_text.splitlines():
        v = line.split()
        if len(v) < 7:
            continue
        pts = np.array(v[1:], dtype=float).reshape(-1, 2) * [W, H]
        cv2.fillPoly(m, [np.round(pts).astype(np.int32)], 1)
    return m.astype(bool)


def label_boxes(label_text: str, shape_hw: tuple[int, int]) -> np.ndarray:
    """(K, 4) x0, y0, x1, y1 pixel-edge boxes of a YOLO box label file."""
    H, W = shape_hw
    rows = [r.split() for r in label_text.splitlines() if len(r.split()) >= 5]
    b = np.array([[float(x) for x in r[1:5]] for r in rows], dtype=float).reshape(-1, 4) * [W, H, W, H]
    return np.concatenate([b[:, :2] - b[:, 2:] / 2, b[:, :2] + b[:, 2:] / 2], axis=1)


def held_out_sets(data: Path | None, scenes, frames: int, seed: int, work: Path, log=None) -> dict[str, Path]:
    """``scene -> export folder`` (with nav/ and ins/) to evaluate: ``data``'s ``<scene>/`` folders (or ``data``
    itself for one scene), else a fresh export per scene with :mod:`microinspect.learning.dataset` under ``work``."""
    if data is not None:
        data = Path(data)
        out = {sc: data / sc for sc in scenes if (data / sc / "nav").is_dir() or (data / sc / "ins").is_dir()}
        if not out and ((data / "nav").is_dir() or (data / "ins").is_dir()):
            name = data.name if data.name in SCENES else None
            if name is None:
                raise ConfigError(f"--data {data}: one set without a scene name; pass its parent holding "
                                  "tree/, car/, trap/ exports")
            out = {name: data}
        if not out:
            raise ConfigError(f"--data {data}: neither a YOLO-format set (a data.yaml, or images/ and labels/) nor "
                              "an export of 'microinspect dataset' (<scene>/nav and <scene>/ins folders)")
        return out
    try:
        from microinspect.learning.dataset import DatasetSpec, export_dataset
    except ImportError:
        raise ConfigError("no --data given and the dataset module (microinspect.learning.dataset) is not available "
                          "to generate held-out frames") from None
    out = {}
    for sc in scenes:
        if log:
            log(f"generating {frames} held-out {sc} frames per set (seed {seed}) ...")
        # val_fraction 0: every frame in train/ (the split is meaningless for held-out frames)
        res = export_dataset(DatasetSpec(scene=sc, frames=frames, seed=seed, val_fraction=0.0), work / sc,
                             progress=False)
        out[sc] = res.out_dir
    return out


def _set_images(set_dir: Path, split: str | None) -> list[Path]:
    splits = [split] if split else ["val", "train"]
    for s in splits:
        imgs = _images(set_dir / "images" / s)
        if imgs:
            return imgs
    return []


# --- metrics -----------------------------------------------------------------------------------------------------

def mask_iou(a: np.ndarray | None, b: np.ndarray) -> float:
    """IoU of a predicted mask (None: nothing found) with the truth; 1.0 when both are empty."""
    b = np.asarray(b, bool)
    a = np.zeros_like(b) if a is None else np.asarray(a, bool)
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)


def match_detections(pred_xyxy: np.ndarray, scores: np.ndarray, truth_xyxy: np.ndarray,
                     margin_px: float = 4.0, iou_min: float = 0.3) -> tuple[int, int, int]:
    """Greedy one-to-one matching, best score first: (true positives, detections, targets).

    A detection matches an unmatched target when its centre lies inside the target's box grown by ``margin_px``
    or their IoU is at least ``iou_min`` (tiny targets: a few pixels of box jitter is a large IoU change).
    """
    from microinspect.perception.yolo import box_iou

    p = np.asarray(pred_xyxy, float).reshape(-1, 4)
    t = np.asarray(truth_xyxy, float).reshape(-1, 4)
    if len(p) == 0 or len(t) == 0:
        return 0, len(p), len(t)
    c = (p[:, :2] + p[:, 2:]) / 2
    inside = ((c[:, None, 0] >= t[None, :, 0] - margin_px) & (c[:, None, 0] <= t[None, :, 2] + margin_px)
              & (c[:, None, 1] >= t[None, :, 1] - margin_px) & (c[:, None, 1] <= t[None, :, 3] + margin_px))
    iou = box_iou(p, t)
    ok = inside | (iou >= iou_min)
    used = np.zeros(len(t), bool)
    tp = 0
    for i in np.argsort(-np.asarray(scores, float), kind="stable"):
        cand = np.flatnonzero(ok[i] & ~used)
        if len(cand):
            used[cand[np.argmax(iou[i, cand])]] = True
            tp += 1
    return tp, len(p), len(t)


@dataclass(frozen=True)
class SegRow:
    component: str
    scene: str
    frames: int
    iou_median: float
    iou_p10: float
    iou_mean: float
    none: int
    ms_median: float


@dataclass(frozen=True)
class DetRow:
    component: str
    scene: str
    frames: int
    targets: int
    detections: int
    precision: float
    recall: float
    ms_median: float


def _seg_row(name, scene, ious, none, times) -> SegRow:
    a = np.asarray(ious, float)
    return SegRow(name, scene, len(a), round(float(np.median(a)), 4), round(float(np.percentile(a, 10)), 4),
                  round(float(a.mean()), 4), int(none), round(float(np.median(times)) * 1e3, 2))


def _det_row(name, scene, frames, tp, n_det, n_true, times) -> DetRow:
    return DetRow(name, scene, frames, int(n_true), int(n_det), round(tp / n_det, 4) if n_det else 1.0,
                  round(tp / n_true, 4) if n_true else 1.0, round(float(np.median(times)) * 1e3, 2))


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t0


def bench_segmentation(set_dir: Path, scene, components: dict, split=None, max_frames=None,
                       collect: dict | None = None) -> list[SegRow]:
    """IoU and time of each segmentor (name -> object with ``segment(NavFrame)``) on a nav set's frames;
    ``collect`` (name -> list), when given, receives every frame's IoU (for the pooled row)."""
    from microinspect.interfaces import NavFrame

    imgs = _set_images(set_dir, split)[:max_frames]
    ious = {k: [] for k in components}
    none = dict.fromkeys(components, 0)
    times = {k: [] for k in components}
    for j, p in enumerate(imgs):
        rgb = _rgb(p)
        truth = polygon_mask(_label(p).read_text() if _label(p).is_file() else "", rgb.shape[:2])
        frame = NavFrame(rgb=rgb, depth_m=np.full(rgb.shape[:2], np.nan, np.float32), stamp_s=float(j), seq=j)
        for name, comp in components.items():
            if j == 0:
                comp.segment(frame)  # warm-up: ONNX Runtime's first run allocates and optimises
            s, dt = _timed(comp.segment, frame)
            times[name].append(dt)
            none[name] += s is None
            ious[name].append(mask_iou(None if s is None else s.mask, truth))
    if collect is not None:
        for k, v in ious.items():
            collect.setdefault(k, {"ious": [], "none": 0, "times": []})
            collect[k]["ious"] += v
            collect[k]["none"] += none[k]
            collect[k]["times"] += times[k]
    return [_seg_row(k, scene.name, ious[k], none[k], times[k]) for k in components if ious[k]]


def bench_detection(set_dir: Path, scene, components: dict, split=None, max_frames=None,
                    margin_px: float = 4.0) -> list[DetRow]:
    """Precision, recall and time of each detector (name -> object with ``detect(rgb)``) on an ins set."""
    imgs = _set_images(set_dir, split)[:max_frames]
    acc = {k: [0, 0, 0] for k in components}
    times = {k: [] for k in components}
    for j, p in enumerate(imgs):
        rgb = _rgb(p)
        truth = label_boxes(_label(p).read_text() if _label(p).is_file() else "", rgb.shape[:2])
        for name, comp in components.items():
            if j == 0:
                comp.detect(rgb)  # warm-up
            dets, dt = _timed(comp.detect, rgb)
            times[name].append(dt)
            # Detection boxes are in pixel-centre coordinates (detectors.py); labels in pixel-edge ones.
            b = np.array([d.bbox for d in dets], float).reshape(-1, 4) + 0.5
            tp, nd, nt = match_detections(b, [d.score for d in dets], truth, margin_px)
            a = acc[name]
            a[0], a[1], a[2] = a[0] + tp, a[1] + nd, a[2] + nt
    return [_det_row(k, scene.name, len(imgs), *acc[k], times[k]) for k in components if times[k]]


def detector_conf_sweep(set_dirs, checkpoint, thresholds, split=None, max_frames=None, margin_px: float = 4.0,
                        threads: int = 0) -> list[tuple[float, float, float, int]]:
    """Precision and recall of the yolo-onnx detector at each score threshold: [(conf, precision, recall, dets)].

    One pass at the lowest threshold, then the detections are filtered per threshold: with greedy NMS a box below
    the threshold never suppresses a better one, so this equals running at each threshold. For choosing the
    threshold on a data set's *val* split (not on the held-out frames that report the result).
    """
    from microinspect.perception.detectors import YoloOnnxDetector

    th = sorted(float(t) for t in thresholds)
    det = YoloOnnxDetector(checkpoint, conf=th[0], threads=threads)
    acc = np.zeros((len(th), 3))
    for set_dir in set_dirs:
        for p in _set_images(Path(set_dir), split)[:max_frames]:
            rgb = _rgb(p)
            truth = label_boxes(_label(p).read_text() if _label(p).is_file() else "", rgb.shape[:2])
            dets = det.detect(rgb)
            b = np.array([d.bbox for d in dets], float).reshape(-1, 4) + 0.5
            sc = np.array([d.score for d in dets], float)
            for i, t in enumerate(th):
                k = sc > t
                acc[i] += match_detections(b[k], sc[k], truth, margin_px)
    return [(t, float(a[0] / a[1]) if a[1] else 1.0, float(a[0] / a[2]) if a[2] else 1.0, int(a[1]))
            for t, a in zip(th, acc, strict=True)]


def segmentor_decode_sweep(set_dirs, checkpoint, mask_thresholds=(0.5,), box_margins=(0.0,),
                           conf: float = SEGMENTOR_CONF, split=None, max_frames=None,
                           threads: int = 0) -> list[tuple[tuple[float, float], dict[str, float]]]:
    """Median surface IoU of the yolo-onnx segmentor for each (mask threshold, box margin) pair:
    ``[((mask_threshold, box_margin), {set name: median IoU, "all": pooled median})]``, sorted.

    For choosing the decoding parameters ``mask_threshold`` and ``box_margin`` on a data set's *val* split (never
    on the held-out frames that report the result), as :func:`detector_conf_sweep` does for the detector's score
    threshold. The network runs once per frame; only the decoding is repeated per pair.
    """
    from microinspect.interfaces import NavFrame
    from microinspect.perception.segmentors import YoloOnnxSegmentor

    pairs = sorted({(float(t), float(m)) for t in mask_thresholds for m in box_margins})
    if not pairs or any(not 0.0 < t < 1.0 for t, _ in pairs):
        raise ConfigError(f"mask thresholds {mask_thresholds}: give probabilities strictly between 0 and 1")
    segs = [YoloOnnxSegmentor(checkpoint, conf=conf, mask_threshold=t, box_margin=m, threads=threads)
            for t, m in pairs]
    ious: dict[str, list[list[float]]] = {}
    for set_dir in set_dirs:
        set_dir = Path(set_dir)
        name = set_dir.parent.name if set_dir.name in ("nav", "ins") else set_dir.name
        per = ious.setdefault(name, [[] for _ in pairs])
        for j, p in enumerate(_set_images(set_dir, split)[:max_frames]):
            rgb = _rgb(p)
            truth = polygon_mask(_label(p).read_text() if _label(p).is_file() else "", rgb.shape[:2])
            frame = NavFrame(rgb=rgb, depth_m=np.full(rgb.shape[:2], np.nan, np.float32), stamp_s=float(j), seq=j)
            outs = segs[0].model.run(rgb)
            for i, sg in enumerate(segs):
                s = sg.segment(frame, outputs=outs)
                per[i].append(mask_iou(None if s is None else s.mask, truth))
    rows = []
    for i, pair in enumerate(pairs):
        med = {k: float(np.median(v[i])) for k, v in ious.items() if v[i]}
        pooled = [x for v in ious.values() for x in v[i]]
        med["all"] = float(np.median(pooled)) if pooled else float("nan")
        rows.append((pair, med))
    return rows


def bench_real_set(rs, seg_components: dict, det_components: dict, surface_ids: set[int], width=None,
                   max_frames=None, margin_px: float = 4.0) -> tuple[list[SegRow], list[DetRow], int]:
    """IoU (images whose surface is labelled) and precision / recall (every image) of each component on a
    YOLO-format set (:class:`~microinspect.bench.real_sets.RealSet`); also the number of images read."""
    from microinspect.bench.real_sets import load_item
    from microinspect.interfaces import NavFrame

    items = rs.items[:max_frames]
    ious = {k: [] for k in seg_components}
    none = dict.fromkeys(seg_components, 0)
    seg_t = {k: [] for k in seg_components}
    acc = {k: [0, 0, 0] for k in det_components}
    det_t = {k: [] for k in det_components}
    for j, (img, lab) in enumerate(items):
        rgb, truth = load_item(img, lab, surface_ids, width)
        if truth.surface is not None:
            frame = NavFrame(rgb=rgb, depth_m=np.full(rgb.shape[:2], np.nan, np.float32), stamp_s=float(j), seq=j)
            for name, comp in seg_components.items():
                if not seg_t[name]:
                    comp.segment(frame)  # warm-up
                s, dt = _timed(comp.segment, frame)
                seg_t[name].append(dt)
                none[name] += s is None
                ious[name].append(mask_iou(None if s is None else s.mask, truth.surface))
        for name, comp in det_components.items():
            if not det_t[name]:
                comp.detect(rgb)  # warm-up
            dets, dt = _timed(comp.detect, rgb)
            det_t[name].append(dt)
            b = np.array([d.bbox for d in dets], float).reshape(-1, 4) + 0.5  # centre -> edge coordinates
            tp, nd, nt = match_detections(b, [d.score for d in dets], truth.boxes, margin_px)
            a = acc[name]
            a[0], a[1], a[2] = a[0] + tp, a[1] + nd, a[2] + nt
    seg_rows = [_seg_row(k, rs.name, ious[k], none[k], seg_t[k]) for k in seg_components if ious[k]]
    det_rows = [_det_row(k, rs.name, len(items), *acc[k], det_t[k]) for k in det_components if det_t[k]]
    return seg_rows, det_rows, len(items)


# --- the benchmark ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ModelsBenchResult:
    segmentation: list[SegRow]
    detection: list[DetRow]
    config: dict

    def to_json(self) -> str:
        return json.dumps({"segmentation": [asdict(r) for r in self.segmentation],
                           "detection": [asdict(r) for r in self.detection], "config": self.config})


def _scene(name: str):
    from microinspect.sim.scenes import build_scene

    return build_scene(name, np.random.default_rng(0))  # for its colour ranges and preset name only


def run_models_bench(*, data=None, scenes=SCENES, frames: int = 12, seed: int = HELD_OUT_SEED,
                     seg_checkpoint=SURFACE_CHECKPOINT, det_checkpoint=TARGETS_CHECKPOINT,
                     det_conf: float = DETECTOR_CONF, seg_conf: float = SEGMENTOR_CONF,
                     seg_mask_threshold: float = SEGMENTOR_MASK_THRESHOLD, seg_box_margin: float = SEGMENTOR_BOX_MARGIN,
                     threads: int = 0, split: str | None = None,
                     max_frames: int | None = None, margin_px: float = 4.0, log=None,
                     det_tiling: str = DETECTOR_TILING, seg_fill_holes: float = 0.0, surface_classes=None,
                     like: str | None = None, width: int | None = None) -> ModelsBenchResult:
    """Run the benchmark (see the module docstring); ``split`` picks a split of ``--data`` (default: val).

    With ``data`` a YOLO-format set: ``surface_classes`` (names or indices; default by name,
    :data:`~microinspect.bench.real_sets.SURFACE_NAMES`), ``like`` (the simulated scene whose colour range and blob
    preset the classical components use on it; default guessed from the class names, None skips them),
    ``width`` (resize its images to this width first), and ``frames`` simulated held-out frames per scene beside
    it (0: none).
    """
    from microinspect.bench import real_sets
    from microinspect.perception.detectors import BlobDetector, YoloOnnxDetector
    from microinspect.perception.segmentors import ColorSegmentor, YoloOnnxSegmentor

    for p in (seg_checkpoint, det_checkpoint):
        if not Path(p).is_file():
            raise ConfigError(f"checkpoint '{p}' not found (the shipped ones live in models/)")
    yseg = YoloOnnxSegmentor(seg_checkpoint, conf=seg_conf, mask_threshold=seg_mask_threshold,
                             box_margin=seg_box_margin, threads=threads, fill_holes=seg_fill_holes)
    ydet = YoloOnnxDetector(det_checkpoint, conf=det_conf, threads=threads, tiling=det_tiling)
    seg_rows, det_rows, pooled = [], [], {}
    real, real_info = None, None
    if data is not None and real_sets.is_yolo_set(Path(data)):
        real = real_sets.read_set(Path(data), split)
        if like is None:
            like = real_sets.guess_scene(real.names)
        if like is not None and like not in SCENES:
            raise ConfigError(f"--like {like!r}: expected one of {', '.join(SCENES)}")
        if width is not None and int(width) < 32:
            raise ConfigError(f"--width {width}: expected at least 32 px (or leave it out for native size)")
        surface_ids = real_sets.surface_class_ids(real.names, surface_classes)
        segs, dets = {"yolo-onnx": yseg}, {"yolo-onnx": ydet}
        if like is not None:
            sc = _scene(like)
            segs["color"] = ColorSegmentor(hsv_range=sc.hsv_range, depth_range_m=None, fill_holes=seg_fill_holes)
            dets["blob"] = BlobDetector.from_scene(sc)
        if log:
            log(f"benchmarking {len(real.items[:max_frames])} images of {real.name} ...")
        rs_seg, rs_det, n = bench_real_set(real, segs, dets, surface_ids, width, max_frames, margin_px)
        seg_rows += rs_seg
        det_rows += rs_det
        real_info = {"set": real.name, "images": n, "names": {str(k): v for k, v in real.names.items()},
                     "surface_classes": sorted(surface_ids), "like": like, "width": width}
        real_data_dir = data
        data, split, max_frames = None, None, None  # the simulated rows: generated held-out frames
        if frames <= 0:
            scenes = ()
    with tempfile.TemporaryDirectory(prefix="microinspect-bench-models-") as tmp:
        sets = held_out_sets(data, scenes, frames, seed, Path(tmp), log=log) if scenes else {}
        for name, set_dir in sets.items():
            scene = _scene(name)
            if (set_dir / "nav").is_dir():
                color = ColorSegmentor(hsv_range=scene.hsv_range, depth_range_m=None)
                seg_rows += bench_segmentation(set_dir / "nav", scene, {"yolo-onnx": yseg, "color": color},
                                               split, max_frames, collect=pooled)
            if (set_dir / "ins").is_dir():
                blob = BlobDetector.from_scene(scene)
                det_rows += bench_detection(set_dir / "ins", scene, {"yolo-onnx": ydet, "blob": blob}, split,
                                            max_frames, margin_px)
    if len({r.scene for r in seg_rows if r.scene in SCENES}) > 1:  # the median over every frame of every scene
        seg_rows += [_seg_row(k, "all", v["ious"], v["none"], v["times"]) for k, v in pooled.items() if v["ious"]]
    config = {"data": None if data is None else str(data), "seed": None if data is not None else seed,
              "frames": frames if data is None else None, "split": split, "seg_checkpoint": str(seg_checkpoint),
              "det_checkpoint": str(det_checkpoint), "seg_input": list(yseg.model.input_hw),
              "det_input": list(ydet.model.input_hw), "det_conf": det_conf, "seg_conf": yseg.conf,
              "seg_mask_threshold": yseg.mask_threshold, "seg_box_margin": yseg.box_margin,
              "seg_uncut": yseg.uncut, "seg_fill_holes": yseg.fill_holes, "det_tiling": ydet.tiling,
              "threads": threads, "match_margin_px": margin_px, "color_depth_gate": False, "real": real_info}
    if real is not None:
        config["data"] = str(real_data_dir)
        config["frames"] = frames if scenes else 0
    return ModelsBenchResult(seg_rows, det_rows, config)


def _pooled(rows: list[DetRow]) -> dict[str, tuple[float, float]]:
    out = {}
    rows = [r for r in rows if r.scene in SCENES]  # the simulated scenes (a real set has its own row)
    for comp in dict.fromkeys(r.component for r in rows):
        rs = [r for r in rows if r.component == comp]
        tp = sum(r.recall * r.targets for r in rs)
        nd, nt = sum(r.detections for r in rs), sum(r.targets for r in rs)
        out[comp] = (tp / nd if nd else 1.0, tp / nt if nt else 1.0)
    return out


def format_table(res: ModelsBenchResult) -> str:
    c = res.config
    sw = max([7] + [len(r.scene) + 1 for r in res.segmentation + res.detection])  # the scene column
    lines = [(f"surface segmentation (IoU against the label masks; yolo-onnx input {c['seg_input'][1]}x"
             f"{c['seg_input'][0]} at conf {c['seg_conf']:g}, mask threshold {c['seg_mask_threshold']:g}, "
             f"box margin {c['seg_box_margin']:g}; colour segmentor without depth gate)"),
             (f"{'component':<11}{'scene':<{sw}}{'frames':>7}{'IoU med':>9}{'IoU p10':>9}{'IoU mean':>10}{'none':>6}"
             f"{'ms/frame':>10}")]
    lines.append("-" * len(lines[-1]))
    if not res.segmentation:
        lines.append("(no frame with a labelled surface)")
    for r in res.segmentation:
        lines.append(f"{r.component:<11}{r.scene:<{sw}}{r.frames:>7}{r.iou_median:>9.3f}{r.iou_p10:>9.3f}"
                     f"{r.iou_mean:>10.3f}{r.none:>6}{r.ms_median:>10.1f}")
    lines += ["", (f"micro-target detection (class-agnostic; yolo-onnx input {c['det_input'][1]}x{c['det_input'][0]}"
              f" at conf {c['det_conf']:g}, tiling {c.get('det_tiling', 'off')}; match: centre within box + "
              f"{c['match_margin_px']:g} px or IoU >= 0.3)"),
              (f"{'component':<11}{'scene':<{sw}}{'frames':>7}{'targets':>9}{'dets':>7}{'precision':>11}{'recall':>8}"
              f"{'ms/frame':>10}")]
    lines.append("-" * len(lines[-1]))
    for r in res.detection:
        lines.append(f"{r.component:<11}{r.scene:<{sw}}{r.frames:>7}{r.targets:>9}{r.detections:>7}"
                     f"{r.precision:>11.3f}{r.recall:>8.3f}{r.ms_median:>10.1f}")
    for comp, (p, r) in _pooled(res.detection).items():
        lines.append(f"{comp:<11}{'all':<{sw}}{'':>7}{'':>9}{'':>7}{p:>11.3f}{r:>8.3f}")
    real = c.get("real")
    if real:
        names = ", ".join(f"{k}: {v}" for k, v in real["names"].items()) or "none recorded"
        lines += ["", (f"real set {real['set']} ({c['data']}): {real['images']} images"
                       f"{'' if not real['width'] else ', resized to ' + str(real['width']) + ' px wide'}; classes "
                       f"{names}; surface classes {real['surface_classes'] or 'none'}; classical components as "
                       f"the {real['like'] or '(none)'} scene. 'all' rows pool the simulated scenes only.")]
    return "\n".join(lines)


@click.command("models")
@click.option("--data", type=click.Path(exists=True, path_type=Path), default=None,
              help="A YOLO-format set (data.yaml, or images/ + labels/; real photos) benchmarked beside fresh "
                   "simulated held-out frames, or a folder of simulator exports (<scene>/nav, <scene>/ins); "
                   "default: a fresh held-out export only.")
@click.option("--split", type=click.Choice(["train", "val", "test"]), default=None,
              help="Split of --data to read (default: val, else test, else train).")
@click.option("--frames", default=12, show_default=True, help="Frames per set and scene when generating.")
@click.option("--seed", default=HELD_OUT_SEED, show_default=True, help="Seed of the generated held-out frames.")
@click.option("--scenes", default=",".join(SCENES), show_default=True)
@click.option("--seg-checkpoint", type=click.Path(dir_okay=False, path_type=Path), default=SURFACE_CHECKPOINT,
              show_default=True)
@click.option("--det-checkpoint", type=click.Path(dir_okay=False, path_type=Path), default=TARGETS_CHECKPOINT,
              show_default=True)
@click.option("--det-conf", default=DETECTOR_CONF, show_default=True, help="yolo-onnx detector score threshold.")
@click.option("--seg-conf", default=SEGMENTOR_CONF, show_default=True, help="yolo-onnx segmentor score threshold.")
@click.option("--seg-mask-threshold", default=SEGMENTOR_MASK_THRESHOLD, show_default=True,
              help="yolo-onnx segmentor mask probability threshold.")
@click.option("--seg-box-margin", default=SEGMENTOR_BOX_MARGIN, show_default=True,
              help="yolo-onnx segmentor mask crop growth, fraction of the box size per side.")
@click.option("--det-tiling", type=click.Choice(["off", "auto", "on"]), default=DETECTOR_TILING, show_default=True,
              help="yolo-onnx detector tiling of images larger than its input.")
@click.option("--seg-fill-holes", default=0.0, show_default=True,
              help="Fill surface holes up to this fraction of its area (both segmentors).")
@click.option("--surface-classes", default=None,
              help="YOLO set: comma-separated class names or indices that are the surface (default: by name).")
@click.option("--like", type=click.Choice(list(SCENES)), default=None,
              help="YOLO set: the scene whose colour range and blob preset the classical components use "
                   "(default: guessed from the class names).")
@click.option("--width", type=int, default=None, help="YOLO set: resize images to this width first.")
@click.option("--threads", default=0, show_default=True, help="ONNX Runtime intra-op threads (0: its default).")
@click.option("--max-frames", type=click.IntRange(min=1), default=None, help="At most this many frames per set.")
def cli(data, split, frames, seed, scenes, seg_checkpoint, det_checkpoint, det_conf, seg_conf, seg_mask_threshold,
        seg_box_margin, det_tiling, seg_fill_holes, surface_classes, like, width, threads, max_frames):
    """Shipped YOLO checkpoints vs colour segmentor and blob detector on held-out frames (table + JSON line)."""
    names = tuple(s.strip() for s in scenes.split(",") if s.strip())
    bad = [s for s in names if s not in SCENES]
    if bad or not names:
        raise click.BadParameter(f"unknown scene(s) {bad}; expected some of {SCENES}", param_hint="--scenes")
    res = run_models_bench(data=data, scenes=names, frames=frames, seed=seed, seg_checkpoint=seg_checkpoint,
                           det_checkpoint=det_checkpoint, det_conf=det_conf, seg_conf=seg_conf,
                           seg_mask_threshold=seg_mask_threshold, seg_box_margin=seg_box_margin, threads=threads,
                           split=split, max_frames=max_frames, log=lambda m: click.echo(m, err=True),
                           det_tiling=det_tiling, seg_fill_holes=seg_fill_holes,
                           surface_classes=None if surface_classes is None else
                           [c for c in surface_classes.split(",") if c.strip()], like=like, width=width)
    click.echo(format_table(res))
    click.echo(res.to_json())
