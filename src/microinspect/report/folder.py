"""Reading a finished run folder: what the report is built from.

A run folder (``microinspect run``, ``run --replay``, ``fly``) holds ``captures/NNNN_wTTT.png`` + ``.json``,
``calibration.yaml`` (the kinematic model flown), ``summary.json``, ``events.jsonl``, ``overview.png`` and, from
the simulator, ``traces.json`` (ground truth). The simulator's capture JSON carries the gimbal's reported
attitude and the zero-offset it was corrected with; a replay's carries the corrected attitude ``G_R_Gt``
itself. Both are read here into one :class:`CaptureDoc`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from microinspect.errors import InputError
from microinspect.geometry.kinematics import KinematicModel
from microinspect.geometry.metrics import measurement_tolerance_px
from microinspect.io.run_folder import refuse_unread_version


@dataclass(frozen=True, eq=False)
class CaptureDoc:
    """One capture as the run folder recorded it.

    Attributes:
        index: position in the run (the NNNN of the file name).
        task: window index.
        sweep: sweep number.
        stamp_s: capture time, seconds.
        window_uv: (4,) window box x0, y0, x1, y1 (half-open) in the partition's navigation pixels.
        center_uv: (2,) where the tracked window centre was in the capture's navigation frame.
        depth_m: window depth along the navigation axis, metres.
        depth_I_m: window range along the inspection axis, metres (NaN: unknown).
        G_R_Gt: (3, 3) the gimbal attitude the pipeline used (corrected for the zero-offset).
        registration_ok: True/False when the capture was registered, None when registration was off.
        registration_reason: why registration gave no measurement (None when it did).
        residual_px: (2,) measured minus predicted footprint centre, navigation pixels (NaN: none).
        sharp: the simulator's sharpness verdict (None outside the simulator: taken as sharp).
        detections: list of dicts with ``bbox`` (x0, y0, x1, y1 inspection pixels), ``score``, ``label``.
        image_path: the capture's PNG (None when the run kept no images).
        nav_path: the navigation frame it was taken in, grey (``nav/NNNN_wTTT.png``; None: not kept).
        true_center_uv: (2,) simulator truth: where the true inspection axis met the scene in the capture's nav
            frame (None outside the simulator).
        micro_targets_found: simulator truth: indices of the scene's micro-targets in the frame.
        predicted_center_uv: (2,) the registration's predicted footprint centre, capture nav frame (or None).
        measured_center_uv: (2,) the registration's measured footprint centre, capture nav frame (None: none).
        direction_uv: (2,) the one direction the registration measured (a straight border), None: both.
        tolerance_px: the registration's quantisation, navigation pixels (0: none; a border measured on
            silhouettes: 0.5, see :class:`~microinspect.perception.registration.Registration`).
        spread_px: how far apart the halves of the registration's template registered, navigation pixels (0: not
            measured; ``Registration.spread_px``).
        reported_G_R_Gt: (3, 3) the gimbal's own attitude report, before the zero-offset correction (None: not
            recorded); ``G_R_Gt`` is the corrected one the capture was pointed with.
        zero_offset_rad: (2,) pan, tilt: the zero-offset correction the capture was pointed with (None: not
            recorded).
    """

    index: int
    task: int
    sweep: int
    stamp_s: float
    window_uv: np.ndarray
    center_uv: np.ndarray
    depth_m: float
    depth_I_m: float
    G_R_Gt: np.ndarray
    registration_ok: bool | None
    registration_reason: str | None
    residual_px: np.ndarray
    sharp: bool | None
    detections: list
    image_path: Path | None
    true_center_uv: np.ndarray | None = None
    micro_targets_found: list = field(default_factory=list)
    predicted_center_uv: np.ndarray | None = None
    measured_center_uv: np.ndarray | None = None
    direction_uv: np.ndarray | None = None
    tolerance_px: float = 0.0
    spread_px: float = 0.0
    nav_path: Path | None = None
    reported_G_R_Gt: np.ndarray | None = None
    zero_offset_rad: np.ndarray | None = None

    @property
    def window_center_uv(self) -> np.ndarray:
        """(2,) the window centre in partition navigation pixels (OpenCV's pixel-centre convention)."""
        x0, y0, x1, y1 = self.window_uv
        return np.array([(x0 + x1 - 1) / 2.0, (y0 + y1 - 1) / 2.0])

    @property
    def interval_px(self) -> float:
        """The half-width, navigation pixels, within which the registration cannot tell its centre from another:
        its quantisation or its halves' spread, the larger (0: a point measurement): the registration's own rule,
        :func:`~microinspect.geometry.metrics.measurement_tolerance_px`."""
        return measurement_tolerance_px(self)


@dataclass(frozen=True, eq=False)
class RunFolder:
    """A finished run folder, read.

    Attributes:
        path: the folder.
        model: the kinematic model from ``calibration.yaml``.
        captures: every capture, in run order.
        summary: ``summary.json`` as a dict.
        events: ``events.jsonl`` as a list of dicts.
        traces: ``traces.json`` (simulator ground truth) or None.
        partition_stamps_s: start time of each partition (from the ``partition`` events); captures after the k-th
            belong to partition k.
        unreadable: (index, why) of each capture whose JSON could not be read (cut short, not a capture's
            fields): left out of the report, which says so, as a capture whose image was not kept.
    """

    path: Path
    model: KinematicModel
    captures: list[CaptureDoc]
    summary: dict
    events: list[dict]
    traces: dict | None
    partition_stamps_s: list[float]
    unreadable: list[tuple[int, str]] = field(default_factory=list)

    def partition_of(self, c: CaptureDoc) -> int:
        """Which partition (0-based) a capture's window belongs to."""
        k = 0
        for i, t in enumerate(self.partition_stamps_s):
            if c.stamp_s + 1e-9 >= t:
                k = i
        return k


def _vec(v, n: int) -> np.ndarray:
    if v is None:
        return np.full(n, np.nan)
    a = np.asarray([np.nan if x is None else x for x in np.ravel(v)], dtype=float)
    return a if a.size == n else np.full(n, np.nan)


def _float(v) -> float:
    return math.nan if v is None else float(v)


def _matrix(v) -> np.ndarray | None:
    try:
        a = np.asarray(v, dtype=float).reshape(3, 3)
    except (TypeError, ValueError):
        return None
    return a if np.all(np.isfinite(a)) else None


def _offset(doc: dict) -> np.ndarray | None:
    z, zd = doc.get("zero_offset"), doc.get("zero_offset_deg")
    try:
        if isinstance(z, dict):
            a = np.array([float(z["pan_rad"]), float(z["tilt_rad"])])
        elif isinstance(zd, dict):
            a = np.radians([float(zd["pan_deg"]), float(zd["tilt_deg"])])
        else:
            return None
    except (KeyError, TypeError, ValueError):
        return None
    return a if np.all(np.isfinite(a)) else None


def _attitude(doc: dict, where: str) -> np.ndarray:
    from microinspect.gimbal.correction import corrected_rotation
    from microinspect.interfaces.values import ZeroOffset

    if doc.get("G_R_Gt") is not None:
        return np.asarray(doc["G_R_Gt"], dtype=float).reshape(3, 3)
    rep = doc.get("reported_G_R_Gt")
    if rep is None:
        raise InputError(f"{where}: no gimbal attitude (G_R_Gt or reported_G_R_Gt); the report needs it to place "
                         "the capture; rerun the inspection with this microinspect version")
    R = np.asarray(rep, dtype=float).reshape(3, 3)
    off = doc.get("zero_offset_deg")
    if off:
        R = corrected_rotation(R, ZeroOffset.from_deg(off["pan_deg"], off["tilt_deg"]))
    return R


def _window(w, where: str) -> np.ndarray:
    if isinstance(w, dict) and all(k in w for k in ("x0", "y0", "x1", "y1")):
        return np.array([w["x0"], w["y0"], w["x1"], w["y1"]], dtype=float)
    raise InputError(f"{where}: 'window' must hold x0, y0, x1, y1; is this a microinspect run folder?")


_PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"  # a PNG's last chunk: without it the file was cut short


def _whole_png(path: Path) -> bool:
    """``path`` is a PNG that ends as one does: one cut short (a copy interrupted, a full disk) is left out like a
    capture whose image was not kept, not the end of the whole report."""
    try:
        with path.open("rb") as f:
            if f.read(8) != b"\x89PNG\r\n\x1a\n":
                return path.is_file()  # another format: left to the decoder
            f.seek(-len(_PNG_END), 2)
            return f.read() == _PNG_END
    except OSError:
        return False


def read_capture(json_path: Path, index: int) -> CaptureDoc:
    """One ``captures/NNNN_wTTT.json`` (and its PNG beside it) as a :class:`CaptureDoc`."""
    where = str(json_path)
    try:
        doc = json.loads(json_path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(f"{where}: not readable JSON ({e}); the run folder is damaged, rerun the inspection") from None
    reg = doc.get("registration")
    if isinstance(reg, dict):
        ok = bool(reg.get("ok"))
        residual = _vec(reg.get("residual_px"), 2) if ok else np.full(2, np.nan)
        reason = reg.get("reason")
    else:
        ok, residual, reason = None, np.full(2, np.nan), None
    pred = _vec(reg.get("predicted_center_uv"), 2) if isinstance(reg, dict) else None
    meas = _vec(reg.get("measured_center_uv"), 2) if isinstance(reg, dict) and ok else None
    direction = _vec(reg.get("direction_uv"), 2) if isinstance(reg, dict) and reg.get("direction_uv") else None
    tolerance = _float(reg.get("tolerance_px") or 0.0) if isinstance(reg, dict) else 0.0
    spread = _float(reg.get("spread_px")) if isinstance(reg, dict) and reg.get("spread_px") is not None else math.nan
    dets = []
    for d in doc.get("detections") or []:
        bbox = _vec(d.get("bbox"), 4)
        if np.all(np.isfinite(bbox)):
            dets.append({"bbox": bbox, "score": _float(d.get("score")), "label": str(d.get("label", "target"))})
    png = json_path.with_suffix(".png")
    nav = json_path.parent.parent / "nav" / png.name
    true_c = doc.get("true_center_uv")
    return CaptureDoc(
        index=index, task=int(doc.get("task", -1)), sweep=int(doc.get("sweep", 0)), stamp_s=_float(doc.get("stamp_s")),
        window_uv=_window(doc.get("window"), where), center_uv=_vec(doc.get("center_uv"), 2),
        depth_m=_float(doc.get("depth_m")), depth_I_m=_float(doc.get("depth_I_m")), G_R_Gt=_attitude(doc, where),
        registration_ok=ok, registration_reason=reason, residual_px=residual,
        sharp=None if doc.get("sharp") is None else bool(doc["sharp"]), detections=dets,
        image_path=png if _whole_png(png) else None,
        true_center_uv=None if true_c is None else _vec(true_c, 2),
        micro_targets_found=list(doc.get("micro_targets_found") or []),
        predicted_center_uv=pred if pred is not None and np.all(np.isfinite(pred)) else None,
        measured_center_uv=meas if meas is not None and np.all(np.isfinite(meas)) else None,
        direction_uv=direction if direction is not None and np.all(np.isfinite(direction)) else None,
        tolerance_px=tolerance if math.isfinite(tolerance) and tolerance > 0 else 0.0,
        spread_px=spread if math.isfinite(spread) and spread > 0 else 0.0,
        nav_path=nav if _whole_png(nav) else None,
        reported_G_R_Gt=_matrix(doc.get("reported_G_R_Gt")),
        zero_offset_rad=_offset(doc),
    )


def check_version(summary: dict, where: Path) -> None:
    """Refuse a run folder from a microinspect version whose capture files the report cannot read (and a
    ``summary.json`` that is not a JSON object, which no version writes)."""
    if not isinstance(summary, dict):
        raise InputError(f"{Path(where) / 'summary.json'}: not a JSON object (it holds a {_json_kind(summary)}); the "
                         "run folder is damaged: rerun the inspection, or delete summary.json to report without it")
    # A replay's or flight's summary need not carry a version; the fields are checked as they are read.
    refuse_unread_version(summary.get("microinspect_version"), where, "this report", "rerun the inspection")


def _json_kind(v) -> str:
    return {list: "list", str: "string", int: "number", float: "number", bool: "boolean",
            type(None): "null"}.get(type(v), type(v).__name__)


def _checked_summary(summary: dict, p: Path) -> dict:
    """``summary`` with what the report reads from it checked: the smallest target (the GSD budget, and so the
    coverage at resolution, is set from it). Missing or unreadable, the report falls back to its default: say so,
    on one warning line that names what was wrong, what is assumed and how to give it, rather than report another
    budget without a word. A damaged value is dropped (the fallback applies), not left to fail later."""
    import logging

    from microinspect.report.gsd import DEFAULT_TARGET_MM

    log = logging.getLogger("microinspect.report")
    assumed = (f"the resolution budget assumes a {DEFAULT_TARGET_MM:g} mm smallest target unless --target-mm is "
               "given: pass --target-mm MM, the scene's smallest target")
    f = p / "summary.json"
    if not f.is_file():
        log.warning("%s: no summary.json (the run's scene and smallest target): %s", p, assumed)
        return summary
    if "smallest_target" not in summary or summary["smallest_target"] is None:
        return summary  # a flight's or replay's summary without a scene: the default is documented (--target-mm)
    t = summary["smallest_target"]
    mm = t.get("mm") if isinstance(t, dict) else None
    try:
        mm = math.nan if isinstance(mm, bool) else float(mm)
    except (TypeError, ValueError):
        mm = math.nan
    if math.isfinite(mm) and mm > 0:
        summary = {**summary, "smallest_target": {**t, "mm": mm}}
    else:
        shown = json.dumps(t)
        shown = shown if len(shown) <= 60 else shown[:57] + "..."
        log.warning("%s: \"smallest_target\" is unreadable (%s; expected {\"mm\": size > 0, \"kind\": ...}): %s",
                    f, shown, assumed)
        summary = {k: v for k, v in summary.items() if k != "smallest_target"}
    return summary


def load_run_folder(path) -> RunFolder:
    """Read a finished run folder (see the module docstring).

    Raises:
        InputError: not a run folder, a damaged summary, every capture damaged, or a folder from an
            unsupported version. A damaged capture among readable ones is left out (``RunFolder.unreadable``).
    """
    from microinspect.io.calibration_file import load_calibration

    p = Path(path)
    if not p.is_dir():
        raise InputError(f"run folder not found: {p}; pass the --out folder of 'microinspect run' or 'fly'")
    summary = {}
    if (p / "summary.json").is_file():
        try:
            summary = json.loads((p / "summary.json").read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise InputError(f"{p / 'summary.json'}: not valid JSON ({e}); rerun the inspection") from None
    check_version(summary, p)
    from microinspect.io.run_folder import refuse_fly_session

    refuse_fly_session(p, needs="calibration.yaml")  # each of its inspections is a run folder
    if not (p / "calibration.yaml").is_file() and (p / "compare.json").is_file():
        raise InputError(f"{p}: a comparison folder of 'microinspect compare' (open its compare.html); pass a run "
                         "folder, the --out of 'microinspect run' or 'fly'")
    if not (p / "calibration.yaml").is_file() and summary.get("running") is True:
        raise InputError(f"{p}: the run has not ended (summary.json \"running\": true): it is still running, or it "
                         "was killed before it wrote calibration.yaml; wait for its end or rerun the inspection")
    if not (p / "calibration.yaml").is_file():
        raise InputError(f"{p}: no calibration.yaml; the report needs the kinematic model flown (run folders "
                         "written by 'microinspect run' or 'fly' keep it)")
    model, _ = load_calibration(p / "calibration.yaml")
    summary = _checked_summary(summary, p)  # a fallback said once the folder is known to be one
    files = sorted((p / "captures").glob("*.json")) if (p / "captures").is_dir() else []
    captures, unreadable, first_error = [], [], None
    for i, f in enumerate(files):
        try:
            captures.append(read_capture(f, i))
        except InputError as e:  # one damaged capture (a copy cut short) is no reason to lose the others
            first_error = first_error or e
            unreadable.append((i, f"{f.name}: {str(e).removeprefix(str(f) + ': ').split(';')[0]}"))
    if unreadable and not captures:
        raise first_error
    events = []
    if (p / "events.jsonl").is_file():
        for line in (p / "events.jsonl").read_text().splitlines():
            if line.strip():
                try:
                    events.append(json.loads(line))
                except json.JSONDecodeError:
                    continue  # a line cut short by a crash: the rest of the report still holds
    traces = None
    if (p / "traces.json").is_file():
        try:
            traces = json.loads((p / "traces.json").read_text())
        except json.JSONDecodeError:
            traces = None
    stamps = [float(e.get("t", 0.0)) for e in events if e.get("kind") == "partition"] or [0.0]
    return RunFolder(path=p, model=model, captures=captures, summary=summary, events=events, traces=traces,
                     partition_stamps_s=stamps, unreadable=unreadable)
