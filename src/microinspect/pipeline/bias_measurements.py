"""The zero-offset measurements: :class:`BiasMeasurement` (one registered capture as the bias estimator needs
it), its JSON record (:func:`measurement_record`) and the run folder's ``measurements.jsonl``
(:func:`load_measurements` / :func:`write_measurements`), read by ``microinspect calibrate refine``.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from microinspect.errors import InputError
from microinspect.geometry.metrics import measurement_tolerance_px, residual_beyond_tolerance

_MEASUREMENT_KEYS = ("task", "stamp_s", "reported_G_R_Gt", "depth_I_m", "measured_center_uv", "predicted_center_uv",
                     "quality", "sigma_px", "ok", "reason", "depth_sigma_m (optional)", "direction_uv (optional)",
                     "tolerance_px (optional)")
log = logging.getLogger(__name__)

#: Standard deviation given to the component of a centre that was not measured (``direction_uv``), pixels.
UNMEASURED_SIGMA_PX = 1.0e3


def _num(v, what: str, *, positive: bool = False) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise InputError(f"{what}: expected a number, got {v!r}") from None
    if not math.isfinite(x) or (positive and x <= 0):
        raise InputError(f"{what}: expected a {'positive ' if positive else ''}finite number, got {x}")
    return x


@dataclass(frozen=True, eq=False)
class BiasMeasurement:
    """One registered capture, as the bias estimator needs it.

    Attributes:
        stamp_s: capture time, robot clock.
        G_R_Gt_reported: (3, 3) body-relative gimbal orientation as the gimbal reported it (before any correction).
        depth_I_m: the window's range along the inspection optical axis, metres.
        measured_center_uv: (2,) navigation pixels, the registered footprint centre.
        sigma_px: the measurement's standard deviation per axis, navigation pixels.
        quality: the registration's quality score (NaN when unknown).
        task: the window/task index, -1 when none.
        depth_sigma_m: standard deviation of ``depth_I_m``, metres (0: exact). The inspection and navigation
            cameras are apart (0.14 m on the simulation rig), so a range error moves the predicted centre (there
            about 3 px per metre at 3 m, 7 at 2 m); the estimators add that to the measurement's covariance.
        direction_uv: (2,) unit vector when only the centre's component along it was measured (a registration on
            a straight border of the surface: across it); the estimators give the other component a variance of
            ``UNMEASURED_SIGMA_PX`` squared, so it carries no weight. None: both components measured.
        tolerance_px: half-width of the interval the measurement cannot resolve, navigation pixels (along
            ``direction_uv``, else on each axis): a border measured on silhouettes is quantised to +-0.5 px, the
            same for every capture of that edge from one pose, so the estimators take it as an interval (only
            what lies beyond it is a residual: :meth:`residual_beyond_tolerance`); so is a texture match whose
            template halves disagree (its ``spread_px``: :func:`~microinspect.geometry.metrics.measurement_tolerance_px`).
            0: a plain measurement.
    """

    stamp_s: float
    G_R_Gt_reported: np.ndarray
    depth_I_m: float
    measured_center_uv: np.ndarray
    sigma_px: float
    quality: float = float("nan")
    task: int = -1
    depth_sigma_m: float = 0.0
    direction_uv: np.ndarray | None = None
    tolerance_px: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "stamp_s", _num(self.stamp_s, "stamp_s"))
        R = np.array(self.G_R_Gt_reported, dtype=float)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)) or not np.allclose(R.T @ R, np.eye(3), atol=1e-5) \
                or np.linalg.det(R) <= 0:
            raise InputError(f"G_R_Gt_reported: expected a rotation matrix of shape (3, 3), got {self.G_R_Gt_reported!r}")
        R.setflags(write=False)
        object.__setattr__(self, "G_R_Gt_reported", R)
        object.__setattr__(self, "depth_I_m", _num(self.depth_I_m, "depth_I_m", positive=True))
        uv = np.array(self.measured_center_uv, dtype=float).reshape(-1)
        if uv.shape != (2,) or not np.all(np.isfinite(uv)):
            raise InputError(f"measured_center_uv: expected two finite pixel coordinates, got {self.measured_center_uv!r}")
        uv.setflags(write=False)
        object.__setattr__(self, "measured_center_uv", uv)
        object.__setattr__(self, "sigma_px", _num(self.sigma_px, "sigma_px", positive=True))
        q = float("nan") if self.quality is None else float(self.quality)
        object.__setattr__(self, "quality", q)
        object.__setattr__(self, "task", int(self.task))
        ds = _num(self.depth_sigma_m, "depth_sigma_m")
        if ds < 0:
            raise InputError(f"depth_sigma_m: expected >= 0 metres, got {ds}")
        object.__setattr__(self, "depth_sigma_m", ds)
        if self.direction_uv is not None:
            n = np.array(self.direction_uv, dtype=float).reshape(-1)
            if n.shape != (2,) or not np.all(np.isfinite(n)) or not np.linalg.norm(n) > 1e-9:
                raise InputError(f"direction_uv: expected a non-zero finite (2,) vector or None, got {self.direction_uv!r}")
            n = n / np.linalg.norm(n)
            n.setflags(write=False)
            object.__setattr__(self, "direction_uv", n)
        tol = _num(self.tolerance_px or 0.0, "tolerance_px")
        if tol < 0:
            raise InputError(f"tolerance_px: expected >= 0 navigation pixels, got {tol}")
        object.__setattr__(self, "tolerance_px", tol)

    def residual_beyond_tolerance(self, predicted_uv) -> np.ndarray:
        """(2,) the measured minus the ``predicted_uv`` centre, less the measurement's tolerance (zero inside it)."""
        return residual_beyond_tolerance(self.measured_center_uv - np.asarray(predicted_uv, dtype=float),
                                         self.direction_uv, self.tolerance_px)

    def unmeasured_cov(self) -> np.ndarray:
        """(2, 2) the covariance added along the component that was not measured (zeros when both were)."""
        if self.direction_uv is None:
            return np.zeros((2, 2))
        t = np.array([-self.direction_uv[1], self.direction_uv[0]])
        return UNMEASURED_SIGMA_PX ** 2 * np.outer(t, t)

    @classmethod
    def from_registration(cls, registration, *, stamp_s: float, G_R_Gt_reported, depth_I_m: float,
                          sigma_px: float, task: int = -1, depth_sigma_m: float = 0.0) -> BiasMeasurement | None:
        """The measurement of a :class:`~microinspect.perception.registration.Registration`, or None when it gave
        no measurement (``ok`` False). ``G_R_Gt_reported`` must be the gimbal's own report (for a
        :class:`~microinspect.gimbal.correction.CorrectedGimbalLink` state: ``raw["reported_G_R_Gt"]``)."""
        if not getattr(registration, "ok", False):
            return None
        return cls(stamp_s, G_R_Gt_reported, depth_I_m, registration.measured_center_uv, sigma_px,
                   registration.quality, task, depth_sigma_m, getattr(registration, "direction_uv", None),
                   measurement_tolerance_px(registration))


def measurement_record(*, task: int, stamp_s: float, reported_G_R_Gt, depth_I_m: float, sigma_px: float,
                       registration=None, ok: bool | None = None, measured_center_uv=None,
                       predicted_center_uv=None, quality=None, reason: str | None = None,
                       depth_sigma_m: float | None = None, direction_uv=None, tolerance_px: float = 0.0) -> dict:
    """One line of ``measurements.jsonl`` (plain JSON values), from a Registration or from the values themselves.

    With ``registration`` its ``ok``, ``reason``, ``measured_center_uv``, ``predicted_center_uv`` and ``quality``
    are used; NaN becomes null. ``depth_sigma_m`` (optional key) is written only when given.
    """
    if registration is not None:
        ok = bool(registration.ok)
        reason = registration.reason
        measured_center_uv = registration.measured_center_uv
        predicted_center_uv = registration.predicted_center_uv
        quality = registration.quality
        direction_uv = getattr(registration, "direction_uv", None)
        tolerance_px = measurement_tolerance_px(registration)

    def vec(v):
        if v is None:
            return None
        a = np.asarray(v, dtype=float).reshape(-1)
        return None if not np.all(np.isfinite(a)) else [float(x) for x in a]

    def num(v):
        return None if v is None or not math.isfinite(float(v)) else float(v)

    rec = {
        "task": int(task), "stamp_s": float(stamp_s),
        "reported_G_R_Gt": np.asarray(reported_G_R_Gt, dtype=float).reshape(3, 3).tolist(),
        "depth_I_m": float(depth_I_m), "measured_center_uv": vec(measured_center_uv),
        "predicted_center_uv": vec(predicted_center_uv), "quality": num(quality), "sigma_px": float(sigma_px),
        "ok": bool(ok), "reason": reason,
    }
    if depth_sigma_m is not None:
        rec["depth_sigma_m"] = float(depth_sigma_m)
    if direction_uv is not None:
        rec["direction_uv"] = vec(direction_uv)
    if tolerance_px:
        rec["tolerance_px"] = float(tolerance_px)
    return rec


def _parse_record(obj, where: str) -> BiasMeasurement | None:
    if not isinstance(obj, dict):
        raise InputError(f"{where}: expected a JSON object, got {type(obj).__name__}")
    missing = [k for k in ("stamp_s", "reported_G_R_Gt", "depth_I_m", "measured_center_uv", "sigma_px", "ok")
               if k not in obj]
    if missing:
        raise InputError(f"{where}: missing {missing} (schema: {list(_MEASUREMENT_KEYS)})")
    if not isinstance(obj["ok"], bool):
        raise InputError(f"{where}: 'ok' must be true or false, got {obj['ok']!r}")
    if not obj["ok"]:
        return None
    if obj["measured_center_uv"] is None:
        raise InputError(f"{where}: 'ok' is true but 'measured_center_uv' is null")
    try:
        return BiasMeasurement(obj["stamp_s"], obj["reported_G_R_Gt"], obj["depth_I_m"], obj["measured_center_uv"],
                               obj["sigma_px"], obj.get("quality"), obj.get("task", -1),
                               obj.get("depth_sigma_m") or 0.0, obj.get("direction_uv"),
                               obj.get("tolerance_px") or 0.0)
    except (InputError, TypeError, ValueError) as e:
        raise InputError(f"{where}: {e}") from None


def load_measurements(path, *, warnings: list[str] | None = None) -> list[BiasMeasurement]:
    """The usable measurements (``ok`` true) of a ``measurements.jsonl`` file, in file order.

    A last line cut short (no line end, not JSON: what a run killed while writing it leaves) is skipped with a
    warning, appended to ``warnings`` when given, else logged; the lines before it are used.

    Raises:
        InputError: a missing file, or a line that is not valid JSON or not a valid record (the line is named).
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"measurements file not found: {p} (a run writes it when registration is on)")
    try:
        with p.open(encoding="utf-8") as f:
            lines = f.readlines()
    except UnicodeDecodeError as e:
        raise InputError(f"{p}: not a text file of JSON lines (byte {e.start} is not UTF-8); give the run's "
                         "measurements.jsonl, or rerun the inspection to write it again") from None
    last = max((i for i, line in enumerate(lines) if line.strip()), default=-1)
    out = []
    for i, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as e:
            if i - 1 == last and not line.endswith("\n"):  # torn: the write of the last line never finished
                msg = (f"{p}, line {i}: the last line is cut short (not valid JSON: {e.msg} at column {e.colno}, "
                       f"no line end), as a run killed while writing it leaves it: skipped; the "
                       f"{sum(1 for x in lines[:i - 1] if x.strip())} line(s) before it are used")
                if warnings is not None:
                    warnings.append(msg)
                else:
                    log.warning("%s", msg)
                break
            raise InputError(f"{p}, line {i}: not valid JSON ({e.msg} at column {e.colno}); the file is damaged: "
                             "correct or delete that line, or rerun the inspection to write it again") from None
        m = _parse_record(obj, f"{p}, line {i}")
        if m is not None:
            out.append(m)
    return out


def write_measurements(path, records: Iterable[dict], *, append: bool = False) -> int:
    """Write records (dicts of the ``measurements.jsonl`` schema, e.g. from :func:`measurement_record`), one JSON
    object a line; numpy values become lists. Each record is checked as :func:`load_measurements` would.

    Returns:
        the number of records written.
    """
    p = Path(path)
    lines = []
    for k, rec in enumerate(records):
        if not isinstance(rec, dict):
            raise InputError(f"measurement record {k}: expected a dict, got {type(rec).__name__}")
        clean = {key: (v.tolist() if isinstance(v, np.ndarray) else v) for key, v in rec.items()}
        clean = {key: (float(v) if isinstance(v, np.floating) else int(v) if isinstance(v, np.integer) else v)
                 for key, v in clean.items()}
        _parse_record(clean, f"measurement record {k}")
        try:
            lines.append(json.dumps(clean, allow_nan=False))
        except ValueError:
            raise InputError(f"measurement record {k}: NaN or infinity where JSON needs a number or null") from None
    p.parent.mkdir(parents=True, exist_ok=True)
    with p.open("a" if append else "w") as f:
        for line in lines:
            f.write(line + "\n")
    return len(lines)


__all__ = [
    "BiasMeasurement",
    "load_measurements",
    "measurement_record",
    "write_measurements",
]
