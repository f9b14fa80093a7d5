"""Calibration samples from a folder of images and a ``samples.csv``, and the raw-sample type every reader yields.

The folder::

    calib/
      samples.csv
      nav_000.png  ins_000.png  nav_001.png  ins_001.png ...

``samples.csv`` has a header row and one row per sample (lines starting with ``#`` are comments):

==================== ======== =====================================================================================
column               required meaning
==================== ======== =====================================================================================
nav_image            yes      navigation image file, relative to the folder
ins_image            yes      inspection image file, relative to the folder
placement            yes      integer id of the target placement (samples of one placement share the target pose)
pan_deg              yes      gimbal pan (yaw), degrees, positive right
tilt_deg             yes      gimbal tilt (pitch), degrees, positive up
roll_deg             no       gimbal roll, degrees (0 when absent)
vehicle_roll_deg     no       vehicle roll, degrees; with vehicle_pitch_deg, makes pan/tilt/roll horizon-relative
vehicle_pitch_deg    no       vehicle pitch, degrees (nose up positive)
stamp                no       time in seconds (reports only)
==================== ======== =====================================================================================

Without the vehicle columns the angles are body-relative: ``G_R_Gt = Rz(pan) Ry(tilt) Rx(roll)``. With them the
angles are what a MAVLink gimbal reports (roll and pitch relative to the horizon, yaw relative to the vehicle's
heading) and are converted with :func:`microinspect.geometry.frames.body_from_horizon`, so that a drone standing on
uneven ground does not tilt ``G_T_N``.

:class:`RawSample` is a sample before detection: both image loaders, the body-relative gimbal orientation and
provenance. The folder and rosbag2 readers both produce it; :func:`observe_raw_sample` loads the images, checks
their size against the intrinsics and detects the target in each.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from microinspect.calibration.markers import as_grey, detect
from microinspect.calibration.samples import CalibrationSample
from microinspect.calibration.targets import Target
from microinspect.errors import CalibrationError
from microinspect.geometry.camera import Intrinsics
from microinspect.geometry.frames import body_from_horizon
from microinspect.geometry.transforms import gimbal_rotation

SAMPLES_CSV = "samples.csv"
REQUIRED_COLUMNS = ("nav_image", "ins_image", "placement", "pan_deg", "tilt_deg")
OPTIONAL_COLUMNS = ("roll_deg", "vehicle_roll_deg", "vehicle_pitch_deg", "stamp")


@dataclass(frozen=True, eq=False)
class RawSample:
    """One sample before detection: where its images come from and the gimbal orientation at that moment.

    Attributes:
        name: label for reports and rejections.
        placement: target placement id, or None when the reader cannot tell (rosbag2 without a placement topic:
            assigned after detection from the navigation view, see :func:`assign_placements`).
        G_R_Gt: (3, 3) body-relative gimbal orientation (already converted from horizon-relative readings).
        nav_source, ins_source: what the images are (a file path, "topic @ stamp"), for error messages.
        load_nav, load_ins: return the raw images (uint8, grey or BGR); raise CalibrationError when unreadable.
        stamp: seconds, when known.
        meta: provenance for reports (raw angles, file names, time offsets).
    """

    name: str
    placement: int | None
    G_R_Gt: np.ndarray
    nav_source: str
    ins_source: str
    load_nav: Callable[[], np.ndarray]
    load_ins: Callable[[], np.ndarray]
    stamp: float | None = None
    meta: dict = field(default_factory=dict)


def read_image(path) -> np.ndarray:
    """Load an image file as uint8 (grey or BGR as stored); CalibrationError naming the file when unreadable."""
    p = Path(path)
    if not p.is_file():
        raise CalibrationError(f"image not found: {p}; put it back, or remove its row from the folder's samples.csv")
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CalibrationError(f"cannot read image {p}: not an image file OpenCV can decode, or damaged")
    if img.dtype != np.uint8:
        # 16-bit PNGs (some camera drivers) are scaled to 8 bits; detection needs contrast, not depth.
        img = cv2.convertScaleAbs(img, alpha=255.0 / max(float(img.max()), 1.0))
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    return img


def check_image_size(image: np.ndarray, K: Intrinsics, source: str, camera: str) -> None:
    """CalibrationError naming both sizes when ``image`` is not the size the intrinsics describe."""
    h, w = image.shape[:2]
    if (w, h) != (K.width, K.height):
        raise CalibrationError(
            f"{camera} image {source} is {w}x{h} but the {camera} camera_info says {K.width}x{K.height}; "
            f"pass the camera_info of the camera and resolution that took the images"
        )


def observe_raw_sample(raw: RawSample, target: Target, K_nav: Intrinsics, K_ins: Intrinsics) -> CalibrationSample:
    """Load both images of ``raw``, check their sizes and detect the target in each.

    A target missing from one image is normal (the sample's ``nav`` or ``ins`` is None); an unreadable image
    or a size that does not match the intrinsics is an error (CalibrationError naming the file).
    """
    observations = []
    for camera, load, source, K in (("navigation", raw.load_nav, raw.nav_source, K_nav),
                                    ("inspection", raw.load_ins, raw.ins_source, K_ins)):
        image = load()
        check_image_size(image, K, source, camera)
        observations.append(detect(as_grey(image, source), target, K))
    meta = dict(raw.meta)
    meta.setdefault("nav_source", raw.nav_source)
    meta.setdefault("ins_source", raw.ins_source)
    return CalibrationSample(
        name=raw.name, placement=-1 if raw.placement is None else int(raw.placement), G_R_Gt=raw.G_R_Gt,
        nav=observations[0], ins=observations[1], stamp=raw.stamp, meta=meta,
    )


# --- samples.csv ------------------------------------------------------------------------------------------------

def _number(row: dict, column: str, line: int, path: Path) -> float:
    text = (row.get(column) or "").strip()
    try:
        value = float(text)
    except ValueError:
        raise CalibrationError(f"{path}, line {line}: column '{column}' must be a number, got {text!r}") from None
    if not math.isfinite(value):
        raise CalibrationError(f"{path}, line {line}: column '{column}' must be finite, got {text!r}")
    return value


def _optional_number(row: dict, column: str, line: int, path: Path) -> float | None:
    if not (row.get(column) or "").strip():
        return None
    return _number(row, column, line, path)


def read_samples_csv(folder) -> list[RawSample]:
    """The samples a folder describes (images not loaded yet).

    Raises:
        CalibrationError: no ``samples.csv`` (the message lists the columns it needs), a missing column, a value
            that is not a number, only one of the two vehicle attitude columns, or no rows.
    """
    root = Path(folder)
    path = root / SAMPLES_CSV
    if not path.is_file():
        raise CalibrationError(
            f"{root}: no {SAMPLES_CSV}; a sample folder needs {SAMPLES_CSV} with the columns "
            f"{', '.join(REQUIRED_COLUMNS)} (optional: {', '.join(OPTIONAL_COLUMNS)})"
        )
    from microinspect.io.text import read_text

    text_all = read_text(path, "samples file", CalibrationError)
    lines = [(i + 1, text) for i, text in enumerate(text_all.splitlines(keepends=True))
             if text.strip() and not text.lstrip().startswith("#")]
    if not lines:
        raise CalibrationError(f"{path} is empty; it needs a header row ({', '.join(REQUIRED_COLUMNS)}) and samples")
    reader = csv.DictReader([text for _, text in lines], skipinitialspace=True)
    header = [h.strip() for h in (reader.fieldnames or [])]
    reader.fieldnames = header
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise CalibrationError(
            f"{path}: missing column(s) {', '.join(missing)}; the header has {', '.join(header) or 'nothing'} "
            f"and needs {', '.join(REQUIRED_COLUMNS)}"
        )
    has_roll, has_pitch = "vehicle_roll_deg" in header, "vehicle_pitch_deg" in header
    if has_roll != has_pitch:
        raise CalibrationError(
            f"{path}: horizon-relative angles need both vehicle_roll_deg and vehicle_pitch_deg; only "
            f"{'vehicle_roll_deg' if has_roll else 'vehicle_pitch_deg'} is there"
        )
    horizon = has_roll and has_pitch

    samples: list[RawSample] = []
    seen: dict[str, int] = {}
    for (line, _), row in zip(lines[1:], reader):
        nav_name, ins_name = (row.get("nav_image") or "").strip(), (row.get("ins_image") or "").strip()
        if not nav_name or not ins_name:
            raise CalibrationError(f"{path}, line {line}: nav_image and ins_image must name image files")
        placement_f = _number(row, "placement", line, path)
        if placement_f != int(placement_f):
            raise CalibrationError(f"{path}, line {line}: placement must be an integer id, got {row['placement']!r}")
        pan_deg, tilt_deg = _number(row, "pan_deg", line, path), _number(row, "tilt_deg", line, path)
        roll_deg = _optional_number(row, "roll_deg", line, path) or 0.0
        R = gimbal_rotation(math.radians(pan_deg), math.radians(tilt_deg), math.radians(roll_deg))
        meta = {"nav_image": nav_name, "ins_image": ins_name, "pan_deg": pan_deg, "tilt_deg": tilt_deg,
                "roll_deg": roll_deg, "angles": "body"}
        if horizon:
            v_roll = _optional_number(row, "vehicle_roll_deg", line, path)
            v_pitch = _optional_number(row, "vehicle_pitch_deg", line, path)
            if v_roll is None or v_pitch is None:
                raise CalibrationError(
                    f"{path}, line {line}: vehicle_roll_deg and vehicle_pitch_deg must both have a value "
                    "(the columns make the gimbal angles horizon-relative)"
                )
            R = body_from_horizon(R, math.radians(v_roll), math.radians(v_pitch))
            meta.update(angles="horizon", vehicle_roll_deg=v_roll, vehicle_pitch_deg=v_pitch)
        stamp = _optional_number(row, "stamp", line, path)
        name = Path(nav_name).stem
        if name in seen:  # two rows with the same image name: keep both, tell them apart by line
            name = f"{name}@line{line}"
        seen[name] = line
        nav_path, ins_path = root / nav_name, root / ins_name
        samples.append(RawSample(
            name=name, placement=int(placement_f), G_R_Gt=R, nav_source=str(nav_path), ins_source=str(ins_path),
            load_nav=_loader(nav_path), load_ins=_loader(ins_path), stamp=stamp, meta=meta,
        ))
    if not samples:
        raise CalibrationError(f"{path} has a header but no sample rows")
    return samples


def _loader(path: Path) -> Callable[[], np.ndarray]:
    return lambda: read_image(path)


def load_folder_samples(folder, target: Target, K_nav: Intrinsics, K_ins: Intrinsics) -> list[CalibrationSample]:
    """Read ``folder`` (see the module docstring) and detect the target in every image pair."""
    return [observe_raw_sample(r, target, K_nav, K_ins) for r in read_samples_csv(folder)]


# --- placements from the navigation view -----------------------------------------------------------------------

def assign_placements(samples: list[CalibrationSample], *, jump_px: float = 3.0,
                      jump_fraction: float = 0.05) -> list[CalibrationSample]:
    """Give samples without a placement (placement < 0) one from where the target sits in the navigation image.

    The navigation camera is fixed to the body, so between gimbal orientations of one placement the target does
    not move in its image; a new placement starts when the target's corners (matched by id) move by more than
    ``max(jump_px, jump_fraction * target size)`` from the previous sample that saw them, in time order.
    Samples the navigation camera did not see keep the current placement (they are skipped anyway).
    Samples that already have a placement are returned unchanged.
    """
    if all(s.placement >= 0 for s in samples):
        return list(samples)
    order = sorted(range(len(samples)), key=lambda i: (samples[i].stamp is None, samples[i].stamp or 0.0, i))
    out = list(samples)
    placement, last = -1, None
    for i in order:
        s = samples[i]
        if s.placement >= 0:
            continue
        if s.nav is not None and len(s.nav):
            if last is None or _moved(last, s.nav, jump_px, jump_fraction):
                placement += 1
            last = s.nav
        out[i] = replace(s, placement=max(placement, 0))
    return out


def _moved(a, b, jump_px: float, jump_fraction: float) -> bool:
    common, ia, ib = np.intersect1d(a.corner_ids, b.corner_ids, return_indices=True)
    if len(common) == 0:
        return True
    shift = np.linalg.norm(a.image_points[ia] - b.image_points[ib], axis=1)
    size = float(np.ptp(b.image_points, axis=0).max()) if len(b) > 1 else 0.0
    return bool(np.median(shift) > max(jump_px, jump_fraction * size))


def check_placements(samples: list[CalibrationSample], *, jump_px: float = 3.0, jump_fraction: float = 0.05
                     ) -> tuple[list[CalibrationSample], list[tuple[str, str]]]:
    """Flag samples whose placement id does not fit where the target sits in the navigation image, and split them.

    Within one placement the target must not move in the navigation image (the camera is fixed to the body). The
    samples of a placement are grouped by where the target sits (the same test as :func:`assign_placements`);
    the largest group keeps the id, every other group gets a new id, and each of its samples is flagged with the
    reason. Samples the navigation camera did not see are left as they are.

    Returns:
        the samples (with new ids where split) and (sample name, reason) for every flagged sample.
    """
    by_pl: dict[int, list[int]] = {}
    for i, s in enumerate(samples):
        if s.nav is not None and len(s.nav):
            by_pl.setdefault(s.placement, []).append(i)
    out, flags = list(samples), []
    next_id = max((s.placement for s in samples), default=-1) + 1
    for pl, idx in sorted(by_pl.items()):
        idx = sorted(idx, key=lambda i: (samples[i].stamp is None, samples[i].stamp or 0.0, i))
        groups: list[list[int]] = []
        for i in idx:
            for g in groups:
                if not _moved(samples[g[0]].nav, samples[i].nav, jump_px, jump_fraction):
                    g.append(i)
                    break
            else:
                groups.append([i])
        if len(groups) < 2:
            continue
        groups.sort(key=len, reverse=True)
        ref = samples[groups[0][0]].nav
        for g in groups[1:]:
            for i in g:
                s = samples[i]
                common, ia, ib = np.intersect1d(ref.corner_ids, s.nav.corner_ids, return_indices=True)
                shift = (float(np.median(np.linalg.norm(ref.image_points[ia] - s.nav.image_points[ib], axis=1)))
                         if len(common) else float("nan"))
                flags.append((s.name, (
                    f"inconsistent placement id {pl}: the target sits {shift:.1f} px away in the navigation image "
                    f"from the other samples of placement {pl} (the navigation camera is fixed to the body, so the "
                    f"target or the drone moved); treated as placement {next_id}. Give every placement its own id")))
                out[i] = replace(s, placement=next_id)
            next_id += 1
    return out, flags
