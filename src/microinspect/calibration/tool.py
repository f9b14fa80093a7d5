"""The calibration tool: samples in (a folder or a rosbag2), a calibration file out; and its synthetic data.

:func:`run_calibration` is what ``microinspect calibrate`` runs: read the samples, detect the target in every
image, skip samples that only one camera saw, solve (:func:`microinspect.calibration.solve.calibrate`), write the
calibration file (never over an existing one unless ``force``) and, on request, a PNG report. Errors a user will
meet (an unreadable image, an image size that does not match the intrinsics, too few usable samples, a bag
without the named topics) are :class:`~microinspect.errors.CalibrationError` with a one-line message, raised
before anything is written.

:func:`write_synthetic_folder` is ``microinspect calibrate synth``: a sample folder rendered from a synthetic
scenario with a known truth (``truth.yaml``), so a user can run the tool on it and compare.
"""

from __future__ import annotations

import csv
import math
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from microinspect.calibration.folder import (
    SAMPLES_CSV,
    RawSample,
    assign_placements,
    observe_raw_sample,
    read_samples_csv,
)
from microinspect.calibration.residuals import CalibrationResult
from microinspect.calibration.samples import CalibrationSample
from microinspect.calibration.solve import METHODS, calibrate
from microinspect.calibration.targets import CharucoTarget, MarkerTarget, Target
from microinspect.errors import CalibrationError, InputError
from microinspect.geometry.camera import Intrinsics
from microinspect.geometry.kinematics import I_R_C, KinematicModel, mounting_angles_deg
from microinspect.geometry.transforms import RigidTransform, pan_tilt_roll_from_rotation
from microinspect.io.calibration_file import (
    CalibrationFile,
    RejectedSample,
    SampleCounts,
    file_from_model,
    save_calibration,
)
from microinspect.io.camera_info import load_camera_info, save_camera_info

MIN_USABLE = 3
# What a dual-camera rig on a drone can plausibly give: a good ArUco calibration reprojects to about a pixel, and
# the navigation camera sits within tens of centimetres of the gimbal. Beyond these, something was wrong (the
# target size, a camera_info, the gimbal angles) and the result is written only on request (--accept-poor).
PLAUSIBLE_RMS_PX = 5.0
PLAUSIBLE_TRANSLATION_M = 1.0


# --- target specifications -------------------------------------------------------------------------------------

def parse_marker_spec(spec: str) -> MarkerTarget:
    """``DICT:ID:SIDE`` (e.g. ``DICT_4X4_50:23:0.185``, side in metres) to a :class:`MarkerTarget`."""
    parts = str(spec).split(":")
    if len(parts) != 3:
        raise InputError(f"marker spec {spec!r}: expected DICT:ID:SIDE_M, e.g. DICT_4X4_50:23:0.185")
    try:
        marker_id, side = int(parts[1]), float(parts[2])
    except ValueError:
        raise InputError(f"marker spec {spec!r}: ID must be an integer and SIDE_M a number (metres)") from None
    return MarkerTarget(dictionary=parts[0].strip().upper(), marker_id=marker_id, side_m=side)


def parse_charuco_spec(spec: str) -> CharucoTarget:
    """``SX:SY:SQUARE:MARKER:DICT`` (e.g. ``5:4:0.08:0.06:DICT_4X4_50``, sizes in metres) to a CharucoTarget."""
    parts = str(spec).split(":")
    if len(parts) != 5:
        raise InputError(
            f"charuco spec {spec!r}: expected SX:SY:SQUARE_M:MARKER_M:DICT, e.g. 5:4:0.08:0.06:DICT_4X4_50")
    try:
        sx, sy, square, marker = int(parts[0]), int(parts[1]), float(parts[2]), float(parts[3])
    except ValueError:
        raise InputError(f"charuco spec {spec!r}: SX, SY must be integers and SQUARE_M, MARKER_M numbers") from None
    return CharucoTarget(squares_x=sx, squares_y=sy, square_m=square, marker_m=marker,
                         dictionary=parts[4].strip().upper())


def target_description(target: Target) -> dict:
    """The target as a plain mapping (stored in the calibration file)."""
    return {"kind": target.kind, **asdict(target)}


# --- reading samples ------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class BagOptions:
    """How samples are taken from a rosbag2 (see :mod:`microinspect.calibration.bag_samples`)."""

    slop_s: float = 0.05
    steady_s: float = 0.5
    steady_tol_deg: float = 0.1


def _intrinsics(value, what: str) -> tuple[Intrinsics, str | None]:
    if isinstance(value, Intrinsics):
        return value, None
    if value is None:
        raise InputError(f"{what}: give the camera_info YAML of the {what.split('_')[0]} camera")
    return load_camera_info(value), str(value)


def source_kind(path) -> str:
    """"folder" (has samples.csv) or "rosbag2" (a directory with metadata.yaml, or a .db3/.mcap file in one)."""
    p = Path(path)
    if not p.exists():
        raise CalibrationError(f"samples not found: {p}; give a folder with {SAMPLES_CSV} or a rosbag2 directory")
    if p.is_dir() and (p / SAMPLES_CSV).is_file():
        return "folder"
    if (p.is_dir() and (p / "metadata.yaml").is_file()) or (p.is_file() and p.suffix in (".db3", ".mcap")):
        return "rosbag2"
    if p.is_dir():
        raise CalibrationError(
            f"{p}: neither a sample folder (no {SAMPLES_CSV}, which needs the columns nav_image, ins_image, "
            "placement, pan_deg, tilt_deg) nor a rosbag2 recording (no metadata.yaml)"
        )
    raise CalibrationError(f"{p}: expected a sample folder or a rosbag2 directory, got a file")


def looks_like_bag(path) -> bool:
    """Whether ``path`` is (or is a storage file in) a rosbag2 directory; never raises."""
    p = Path(path)
    return (p.is_dir() and (p / "metadata.yaml").is_file() and not (p / SAMPLES_CSV).is_file()) or (
        p.is_file() and p.suffix in (".db3", ".mcap"))


def read_raw_samples(samples_path, *, bag_topics=None, bag_options: BagOptions | None = None):
    """The raw samples of a folder or bag, and (label, reason) for moments a bag could not turn into samples."""
    kind = source_kind(samples_path)
    if kind == "folder":
        return kind, read_samples_csv(samples_path), []
    if bag_topics is None:
        raise CalibrationError(
            f"{samples_path} is a rosbag2 recording: name its topics (--nav-topic, --ins-topic, --gimbal-topic)"
        )
    from microinspect.calibration.bag_samples import read_bag_samples

    opts = bag_options or BagOptions()
    got = read_bag_samples(samples_path, bag_topics, slop_s=opts.slop_s, steady_s=opts.steady_s,
                           steady_tol_deg=opts.steady_tol_deg)
    return kind, got.samples, list(got.dropped)


def observe_samples(raws: list[RawSample], target: Target, K_nav: Intrinsics, K_ins: Intrinsics, *,
                    progress: bool = False) -> list[CalibrationSample]:
    """Detect the target in every raw sample (with a tqdm progress bar when ``progress``)."""
    if progress:
        from tqdm import tqdm

        # disable=None: no bar when stderr is not a terminal (logs, tests), so errors stay one line
        raws = tqdm(raws, desc="detecting", unit="sample", leave=False, disable=None)
    samples = [observe_raw_sample(r, target, K_nav, K_ins) for r in raws]
    return assign_placements(samples)


def _not_seen_reason(s: CalibrationSample) -> str:
    nav, ins = s.nav is not None and len(s.nav) > 0, s.ins is not None and len(s.ins) > 0
    if nav and not ins:
        return "target seen only by the navigation camera"
    if ins and not nav:
        return "target seen only by the inspection camera"
    return "target seen by neither camera"


# --- the tool -------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class ToolResult:
    """What :func:`run_calibration` did.

    Attributes:
        result: the solver's result (model, method, RMS, used and rejected samples, notes, target poses).
        document: the calibration file's contents.
        output: where it was written (None when no output path was given).
        samples: every sample read, after detection.
        skipped: (sample, reason) for samples not seen by both cameras and bag moments without a sample.
        report_files: PNGs written by ``report_dir``.
        source: "folder" or "rosbag2".
    """

    result: CalibrationResult
    document: CalibrationFile
    output: Path | None
    samples: list[CalibrationSample]
    skipped: list[tuple[str, str]]
    report_files: list[Path] = field(default_factory=list)
    source: str = "folder"

    @property
    def model(self) -> KinematicModel:
        return self.result.model


def run_calibration(
    samples_path,
    nav_info,
    ins_info,
    target: Target | None = None,
    *,
    output=None,
    method: str = "auto",
    force: bool = False,
    report_dir=None,
    report_accepted: int = 3,
    bag_topics=None,
    bag_options: BagOptions | None = None,
    progress: bool = False,
    accept_poor: bool = False,
) -> ToolResult:
    """Calibrate from a sample folder or rosbag2 and write the calibration file.

    Args:
        samples_path: a folder with ``samples.csv`` (see :mod:`microinspect.calibration.folder`) or a rosbag2.
        nav_info, ins_info: camera_info YAML paths (or :class:`Intrinsics`) of the two cameras.
        target: the marker or board (default: the paper's DICT_4X4_50 marker, id 23, 0.185 m).
        output: calibration file to write; None to only compute.
        method: "auto" (default: the joint refinement with the mounting terms the samples can determine, chosen
            by evidence), "joint-mounting" (all of them), "joint" (none), "paper" or "opencv-handeye".
        force: overwrite an existing output file.
        report_dir: write a PNG per rejected sample and ``report_accepted`` accepted ones there.
        bag_topics: :class:`~microinspect.calibration.bag_samples.BagTopics` (needed for a rosbag2).
        bag_options: pairing and stationarity settings for a rosbag2.
        progress: show a progress bar over the samples.
        accept_poor: write a result that fails the plausibility check (reprojection RMS above
            ``PLAUSIBLE_RMS_PX`` or a navigation camera further than ``PLAUSIBLE_TRANSLATION_M`` from the gimbal),
            with a note saying why it is poor.

    Raises:
        CalibrationError: unreadable image (named), image size not matching the intrinsics, fewer than 3
            samples seen by both cameras, a bag without the named topics (its topics listed), an existing output
            without ``force``, or what the solver cannot determine. Nothing is written then.
    """
    if method not in METHODS:
        raise InputError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    target = MarkerTarget() if target is None else target
    if not isinstance(target, (MarkerTarget, CharucoTarget)):
        raise InputError(f"target: expected MarkerTarget or CharucoTarget, got {type(target).__name__}")
    K_nav, nav_path = _intrinsics(nav_info, "nav_info")
    K_ins, ins_path = _intrinsics(ins_info, "ins_info")
    out = Path(output) if output is not None else None
    if out is not None and out.exists() and not force:  # say so before minutes of detection, not after
        raise CalibrationError(f"{out} exists; pass --force to overwrite it or choose another output path")

    kind, raws, dropped = read_raw_samples(samples_path, bag_topics=bag_topics, bag_options=bag_options)
    samples = observe_samples(raws, target, K_nav, K_ins, progress=progress)
    usable = [s for s in samples if s.seen_by_both]
    skipped = [(s.name, _not_seen_reason(s)) for s in samples if not s.seen_by_both] + dropped
    if len(usable) < MIN_USABLE:
        counts: dict[str, int] = {}
        for _, why in skipped:
            counts[why] = counts.get(why, 0) + 1
        detail = "; ".join(f"{n} {why}" for why, n in counts.items())
        raise CalibrationError(
            f"only {len(usable)} usable sample(s) of {len(samples)} (need at least {MIN_USABLE} with the target in "
            f"both cameras){': ' + detail if detail else ''}. Check the target option matches the printed "
            "target, and that it is in both views"
        )
    result = calibrate(usable, K_nav, K_ins, target, method=method)
    poor = implausible(result)
    if poor and not accept_poor:
        raise CalibrationError(f"implausible calibration, not written: {'; '.join(poor)}. Check the target size "
                               "option, the camera_info files and the gimbal angles, or pass --accept-poor to "
                               "write it anyway")

    document = file_from_model(
        result.model, result.method,
        reprojection_rms_px={k: float(v) for k, v in result.rms_px.items()},
        samples=SampleCounts(
            used=len(result.used),
            rejected=[RejectedSample(sample=n, reason=r) for n, r in result.rejected],
            skipped=[RejectedSample(sample=n, reason=r) for n, r in skipped],
        ),
        notes=list(result.notes) + [f"written with --accept-poor: {p}" for p in poor],
        target=target_description(target),
        sources={"samples": str(samples_path), "kind": kind, "nav_camera_info": nav_path,
                 "ins_camera_info": ins_path},
        sample_rms_px={n: {k: round(float(v), 4) for k, v in d.items()}
                       for n, d in getattr(result, "sample_rms_px", {}).items()},
        **({"uncertainty": result.uncertainty} if result.uncertainty is not None else {}),
        **({"flagged": [{"sample": n, "reason": r} for n, r in result.flags]} if result.flags else {}),
        **({"model_selection": result.selection} if result.selection is not None else {}),
    )
    report_files = []
    if report_dir is not None:
        raw_by_name = {r.name: r for r in raws}
        report_files = write_report(report_dir, samples, raw_by_name, result, target, accepted=report_accepted)
    written = save_calibration(document, out, force=force) if out is not None else None
    return ToolResult(result=result, document=document, output=written, samples=samples, skipped=skipped,
                      report_files=report_files, source=kind)


def implausible(result) -> list[str]:
    """Why a calibration result is implausible for a drone rig (empty when it is not)."""
    out = []
    rms = {k: float(v) for k, v in result.rms_px.items()}
    bad = {k: v for k, v in rms.items() if not (np.isfinite(v) and v <= PLAUSIBLE_RMS_PX)}
    if bad:
        out.append("reprojection RMS " + ", ".join(f"{'navigation' if k == 'nav' else 'inspection' if k == 'ins' else k}"
                                                   f" {v:.1f} px" for k, v in bad.items())
                   + f" (plausible: at most {PLAUSIBLE_RMS_PX:g} px)")
    d = float(np.linalg.norm(result.model.G_T_N.t))
    if not (np.isfinite(d) and d <= PLAUSIBLE_TRANSLATION_M):
        out.append(f"the navigation camera {d:.2f} m from the gimbal centre (plausible: at most "
                   f"{PLAUSIBLE_TRANSLATION_M:g} m)")
    return out


# --- summary ------------------------------------------------------------------------------------------------

def nav_attitude_deg(G_T_N: RigidTransform) -> dict[str, float]:
    """The navigation camera's attitude in G as roll/pitch/yaw degrees of its FRD body axes.

    ``G_R_N`` itself carries the optical re-axis (x_N = y_G, ...), which makes its angles unreadable; the
    camera's FRD body axes are ``G_R_N I_R_C`` (identity for a camera looking straight ahead).
    """
    yaw, pitch, roll = Rotation.from_matrix(G_T_N.R @ I_R_C).as_euler("ZYX", degrees=True)
    return {"roll_deg": float(roll), "pitch_deg": float(pitch), "yaw_deg": float(yaw)}


def summary_lines(tool: ToolResult) -> list[str]:
    """A plain-text summary table of a calibration run (what the CLI prints)."""
    res = tool.result
    model = res.model
    att = nav_attitude_deg(model.G_T_N)
    t_mm = model.G_T_N.t * 1000.0
    rows = [
        ("method", res.method),
        ("samples", f"{len(tool.samples)} read, {len(res.used)} used, {len(res.rejected)} rejected, "
                    f"{len(tool.skipped)} skipped"),
        ("G_T_N rotation", f"roll {att['roll_deg']:+8.3f}  pitch {att['pitch_deg']:+8.3f}  yaw {att['yaw_deg']:+8.3f}"
                           "  deg (navigation camera FRD axes in G)"),
        ("G_T_N translation", f"x {t_mm[0]:+8.1f}  y {t_mm[1]:+8.1f}  z {t_mm[2]:+8.1f}  mm (navigation camera in G)"),
    ]
    sel = res.selection
    if sel is not None:
        rows.insert(1, ("model", f"{sel['chosen']}  ({sel['criterion'].split(':')[0]})"))
    if res.method == "joint-mounting" or (res.method == "auto" and not model.C_T_Gt.is_identity()):
        m = mounting_angles_deg(model.C_T_Gt)
        off = model.combined_offset_C * 1000.0
        rows.append(("mounting attitude", f"roll {m['roll_deg']:+8.3f}  pitch {m['pitch_deg']:+8.3f}  "
                                          f"yaw {m['yaw_deg']:+8.3f}  deg (camera C in G_t; pitch includes the "
                                          "tilt zero-offset)"))
        rows.append(("mounting offset", f"x {off[0]:+8.1f}  y {off[1]:+8.1f}  z {off[2]:+8.1f}  mm "
                                        "(induced translation + camera offset, in C)"))
    else:
        rows.append(("mounting", "not estimated (ideal gimbal assumed)"))
    unc = res.uncertainty
    if unc is not None:
        sg = unc["sigma"]
        rows.append(("1-sigma G_T_N", "rot x/y/z " + "/".join(f"{sg[f'G_T_N rot {a}']:.3f}" for a in "xyz")
                     + " deg   t x/y/z " + "/".join(f"{sg[f'G_T_N t {a}']:.1f}" for a in "xyz") + " mm"))
        mount = [k for k in sg if k.startswith("mount") or k.startswith("offset")]
        if mount:
            rows.append(("1-sigma mounting", "   ".join(f"{k} {sg[k]:.3f} {unc['units'][k]}" for k in mount)))
        rows.append(("pointing sigma", f"{unc['pointing_sigma_deg']:.3f} deg (RMS over the navigation view at "
                                       f"1.5-6 m; predicted mean error {unc['predicted_mean_pointing_error_deg']:.3f}"
                                       " deg)"))
    rms = res.rms_px
    rows.append(("reprojection RMS", f"navigation {rms.get('nav', float('nan')):.3f} px   "
                                     f"inspection {rms.get('ins', float('nan')):.3f} px"))
    width = max(len(k) for k, _ in rows)
    lines = [f"{k:<{width}}  {v}" for k, v in rows]
    for name, why in res.rejected:
        lines.append(f"rejected  {name}: {why}")
    for name, why in tool.skipped:
        lines.append(f"skipped   {name}: {why}")
    for name, why in res.flags:
        lines.append(f"flagged   {name}: {why}")

    for note in res.notes:
        lines.append(f"note      {note}")
    return lines


# --- report ------------------------------------------------------------------------------------------------

def _safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "sample"


def _to_bgr(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img.copy()


def _marks(canvas: np.ndarray, pts_raw, colour, cross: bool, to_canvas, r: int) -> None:
    for u, v in to_canvas(pts_raw):
        if -50 < u < canvas.shape[1] + 50 and -50 < v < canvas.shape[0] + 50:
            c = (int(round(u)), int(round(v)))
            if cross:
                cv2.drawMarker(canvas, c, colour, cv2.MARKER_CROSS, 2 * r + 2, 1, cv2.LINE_AA)
            else:
                cv2.circle(canvas, c, r, colour, 1, cv2.LINE_AA)


def _draw(img: np.ndarray, K: Intrinsics, detected, reprojected, scale: float) -> np.ndarray:
    """Detected corners (green circles) and reprojected ones (red crosses), given in undistorted pixels.

    A target under a tenth of the image across (the navigation view at a few metres) also gets a magnified
    inset in the top-left corner, where the corners can be told apart.
    """
    from microinspect.perception.distortion import distort_points

    def raw(pts):
        if pts is None or len(pts) == 0:
            return np.zeros((0, 2))
        pts = np.asarray(pts, dtype=float)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        return distort_points(pts, K) if K.has_distortion and len(pts) else pts

    det, rep = raw(detected), raw(reprojected)
    base = _to_bgr(img)
    out = cv2.resize(base, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    r = max(3, int(round(4 * max(scale, 0.5))))

    def to_out(p):
        return (p + 0.5) * scale - 0.5

    _marks(out, det, (0, 200, 0), False, to_out, r)
    _marks(out, rep, (0, 0, 255), True, to_out, r)
    if len(det):
        lo, hi = det.min(axis=0), det.max(axis=0)
        span = float(max(hi[0] - lo[0], hi[1] - lo[1], 1.0))
        if span < 0.1 * img.shape[1]:
            pad = 0.4 * span + 4
            x0, y0 = np.floor(lo - pad).astype(int)
            x1, y1 = np.ceil(hi + pad).astype(int)
            x0, y0 = max(x0, 0), max(y0, 0)
            x1, y1 = min(x1, img.shape[1]), min(y1, img.shape[0])
            side = int(0.45 * out.shape[0])
            zoom = side / max(x1 - x0, y1 - y0, 1)
            inset = cv2.resize(base[y0:y1, x0:x1], None, fx=zoom, fy=zoom, interpolation=cv2.INTER_NEAREST)

            def to_inset(p):
                return (p - np.array([x0, y0]) + 0.5) * zoom - 0.5

            _marks(inset, det, (0, 200, 0), False, to_inset, 6)
            _marks(inset, rep, (0, 0, 255), True, to_inset, 6)
            h, w = inset.shape[:2]
            out[2:2 + h, 2:2 + w] = inset[: out.shape[0] - 2, : out.shape[1] - 2]
            cv2.rectangle(out, (1, 1), (2 + w, 2 + h), (255, 255, 255), 1)
    return out


def _reprojections(sample: CalibrationSample, result, target: Target):
    """Reprojected target corners (all of them) in both images under the result, or (None, None)."""
    N_T_M = getattr(result, "N_T_M", {}).get(sample.placement)
    if N_T_M is None:
        return None, None
    X = target.corner_points()
    model = result.model
    return model.K_nav.project(N_T_M @ X), model.K_ins.project(model.I_T_N(sample.G_R_Gt) @ (N_T_M @ X))


def write_report(report_dir, samples, raw_by_name: dict[str, RawSample], result, target: Target, *,
                 accepted: int = 3, height: int = 480) -> list[Path]:
    """A PNG per rejected sample and ``accepted`` accepted ones (spread over placements): both images side by
    side, detected corners as green circles, corners reprojected with the calibration as red crosses."""
    out_dir = Path(report_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    by_name = {s.name: s for s in samples}
    rejected = {n: why for n, why in result.rejected}
    used = [n for n in result.used if n in by_name]
    picks = [used[i] for i in np.unique(np.linspace(0, len(used) - 1, min(accepted, len(used))).round().astype(int))] \
        if used and accepted > 0 else []
    rms = getattr(result, "sample_rms_px", {})
    files = []
    for name in list(rejected) + picks:
        s, raw = by_name.get(name), raw_by_name.get(name)
        if s is None or raw is None:
            continue
        nav_img, ins_img = raw.load_nav(), raw.load_ins()
        rep_nav, rep_ins = _reprojections(s, result, target)
        K_nav, K_ins = result.model.K_nav, result.model.K_ins
        left = _draw(nav_img, K_nav, None if s.nav is None else s.nav.image_points, rep_nav,
                     height / nav_img.shape[0])
        right = _draw(ins_img, K_ins, None if s.ins is None else s.ins.image_points, rep_ins,
                      height / ins_img.shape[0])
        canvas = np.hstack([left, np.full((height, 6, 3), 255, np.uint8), right])
        status = f"REJECTED: {rejected[name]}" if name in rejected else "accepted"
        r = rms.get(name)
        lines = [f"{name}  placement {s.placement}  {status}"]
        if r:
            lines.append(f"RMS nav {r.get('nav', float('nan')):.2f} px, ins {r.get('ins', float('nan')):.2f} px"
                         "   green o detected, red + reprojected")
        else:
            lines.append("green o detected, red + reprojected")
        banner = _banner(lines, canvas.shape[1])
        path = out_dir / f"{'rejected' if name in rejected else 'accepted'}_{_safe_name(name)}.png"
        cv2.imwrite(str(path), np.vstack([banner, canvas]))
        files.append(path)
    return files


def _banner(lines: list[str], width: int) -> np.ndarray:
    wrapped = []
    per_line = max(20, width // 9)
    for line in lines:
        while len(line) > per_line:
            cut = line.rfind(" ", 0, per_line)
            cut = cut if cut > 0 else per_line
            wrapped.append(line[:cut])
            line = line[cut:].lstrip()
        wrapped.append(line)
    banner = np.full((10 + 20 * len(wrapped), width, 3), 255, np.uint8)
    for i, line in enumerate(wrapped):
        cv2.putText(banner, line, (6, 22 + 20 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return banner


# --- synthetic sample folders -------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class SynthResult:
    """What :func:`write_synthetic_folder` wrote.

    Attributes:
        folder: the sample folder.
        samples: number of samples (image pairs) written.
        detected_both: how many of them the detector finds in both images.
        truth: the identifiable truth (what a calibration can recover), also in ``truth.yaml``.
        warnings: advice when the target is too small to be detected with these cameras.
    """

    folder: Path
    samples: int
    detected_both: int
    truth: KinematicModel
    warnings: list[str] = field(default_factory=list)


def write_synthetic_folder(
    out_dir,
    rng: np.random.Generator,
    target: Target | None = None,
    K_nav: Intrinsics | None = None,
    K_ins: Intrinsics | None = None,
    *,
    placements: int = 5,
    orientations: int = 4,
    distance_m=(2.0, 3.0),
    corner_noise_px: float = 0.0,
    image_noise_sigma: float = 2.0,
    blur_sigma_px: float = 0.5,
    pan_offset_deg: float = 0.0,
    tilt_offset_deg: float = 0.0,
    mounting_roll_deg: float = 0.0,
    vehicle_roll_deg: float = 0.0,
    vehicle_pitch_deg: float = 0.0,
    force: bool = False,
    check_detection: bool = True,
    progress: bool = False,
    prepare=None,
) -> SynthResult:
    """Render a synthetic calibration sample folder with a known truth.

    Target poses and gimbal orientations come from
    :func:`microinspect.calibration.synthetic.make_scenario`; each navigation and inspection image is rendered
    with :func:`microinspect.calibration.render.render_target` through the true model (the inspection camera at
    the gimbal's *actual* orientation), while ``samples.csv`` records the *reported* angles, as a real gimbal with
    zero-offsets would. ``mounting_roll_deg`` is the inspection camera's roll in G_t as the summary reports it
    (:func:`~microinspect.geometry.kinematics.mounting_angles_deg`), i.e. ``C_R_Gt = Rx(-roll)``. With a vehicle
    roll or pitch, the angles are written horizon-relative with the vehicle
    columns (as a MAVLink gimbal on uneven ground reports them).

    Writes ``nav_pK_oJ.png``, ``ins_pK_oJ.png``, ``samples.csv``, ``nav.yaml``, ``ins.yaml`` (ROS camera_info) and
    ``truth.yaml`` (the identifiable truth as a calibration file). Defaults: the simulation rig's cameras and the
    paper's marker.
    ``prepare`` (no arguments) is called once the scenario is drawn, before anything is written: a CLI makes or
    empties its folder there, so that arguments the scenario refuses leave it as it was.

    Raises:
        CalibrationError: ``out_dir`` already holds a samples.csv and ``force`` is not set.
        InputError: the target cannot be fitted into both views at these distances (from make_scenario).
    """
    from microinspect.calibration.markers import detect
    from microinspect.calibration.render import render_target
    from microinspect.calibration.synthetic import make_scenario
    from microinspect.geometry.frames import horizon_from_body

    if not isinstance(rng, np.random.Generator):
        raise InputError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
    target = MarkerTarget() if target is None else target
    K_nav = Intrinsics.from_hfov(640, 480, 120.0) if K_nav is None else K_nav
    K_ins = Intrinsics.from_hfov(1280, 720, 12.0) if K_ins is None else K_ins
    folder = Path(out_dir)
    if (folder / SAMPLES_CSV).exists() and not force:
        raise CalibrationError(f"{folder} already holds a {SAMPLES_CSV}; pass --force to overwrite it or pick "
                               "another --out folder")
    scenario = make_scenario(rng, target, K_nav, K_ins, placements=placements, orientations=orientations,
                             distance_m=distance_m, pan_offset_deg=pan_offset_deg, tilt_offset_deg=tilt_offset_deg,
                             mounting_rotvec_deg=(-mounting_roll_deg, 0.0, 0.0))
    if prepare is not None:
        prepare()
    folder.mkdir(parents=True, exist_ok=True)
    horizon = vehicle_roll_deg != 0.0 or vehicle_pitch_deg != 0.0
    v_roll, v_pitch = math.radians(vehicle_roll_deg), math.radians(vehicle_pitch_deg)
    render_kw = dict(rng=rng, background="texture", corner_noise_px=corner_noise_px,
                     image_noise_sigma=image_noise_sigma, blur_sigma_px=blur_sigma_px)
    jobs = [(k, j) for k in range(scenario.placements) for j in range(len(scenario.reported[k]))]
    if progress:
        from tqdm import tqdm

        jobs = tqdm(jobs, desc="rendering", unit="sample", leave=False, disable=None)
    rows, detected_both = [], 0
    for k, j in jobs:
        N_T_M = scenario.N_T_M[k]
        nav = render_target(target, K_nav, N_T_M, **render_kw)
        ins = render_target(target, K_ins, scenario.truth.I_T_N(scenario.actual[k][j]) @ N_T_M, **render_kw)
        nav_name, ins_name = f"nav_p{k}_o{j}.png", f"ins_p{k}_o{j}.png"
        cv2.imwrite(str(folder / nav_name), nav)
        cv2.imwrite(str(folder / ins_name), ins)
        if check_detection and detect(nav, target, K_nav) is not None and detect(ins, target, K_ins) is not None:
            detected_both += 1
        R = scenario.reported[k][j]
        if horizon:
            R = horizon_from_body(R, v_roll, v_pitch)
        pan, tilt, roll = (math.degrees(float(a)) for a in pan_tilt_roll_from_rotation(R))
        row = {"nav_image": nav_name, "ins_image": ins_name, "placement": k, "pan_deg": f"{pan:.6f}",
               "tilt_deg": f"{tilt:.6f}", "roll_deg": f"{roll:.6f}", "stamp": f"{10.0 * k + j:.1f}"}
        if horizon:
            row.update(vehicle_roll_deg=f"{vehicle_roll_deg:.6f}", vehicle_pitch_deg=f"{vehicle_pitch_deg:.6f}")
        rows.append(row)
    with (folder / SAMPLES_CSV).open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    save_camera_info(K_nav, folder / "nav.yaml", "nav")
    save_camera_info(K_ins, folder / "ins.yaml", "ins")
    truth = scenario.identifiable_truth()
    doc = file_from_model(
        truth, "synthetic-truth",
        notes=["the identifiable truth: pan zero-offset folded into G_T_N, tilt zero-offset into C_T_Gt's rotation, "
               "induced translation and mounting offset combined in C_T_Gt's translation"],
        target=target_description(target),
        synthetic={"placements": placements, "orientations": orientations, "distance_m": list(distance_m),
                   "corner_noise_px": corner_noise_px, "image_noise_sigma": image_noise_sigma,
                   "blur_sigma_px": blur_sigma_px, "pan_offset_deg": pan_offset_deg,
                   "tilt_offset_deg": tilt_offset_deg, "mounting_roll_deg": mounting_roll_deg,
                   "vehicle_roll_deg": vehicle_roll_deg, "vehicle_pitch_deg": vehicle_pitch_deg},
    )
    save_calibration(doc, folder / "truth.yaml", force=True)
    warnings = []
    if check_detection and detected_both < max(MIN_USABLE, len(rows) // 2):
        warnings.append(_too_small_advice(target, K_nav, scenario, detected_both, len(rows)))
    return SynthResult(folder=folder, samples=len(rows), detected_both=detected_both, truth=truth, warnings=warnings)


def _too_small_advice(target: Target, K_nav: Intrinsics, scenario, found: int, total: int) -> str:
    depth = float(np.mean([T.t[2] for T in scenario.N_T_M]))
    marker_m = target.side_m if isinstance(target, MarkerTarget) else target.marker_m
    px = K_nav.fx * marker_m / depth
    return (
        f"the {target.kind} was found in both images in only {found} of {total} samples: the navigation camera "
        f"sees its markers at about {px:.0f} px at {depth:.1f} m (a 4x4 marker needs 10 px or more). Use a larger "
        "target, a nearer distance (--distance-m), or cameras with a narrower navigation view"
    )
