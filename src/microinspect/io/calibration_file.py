"""The dual-camera calibration file: what ``microinspect calibrate`` writes and the pipeline loads.

A YAML file::

    format: microinspect-calibration/1
    created: 2026-12-14T10:00:00+00:00
    method: joint-mounting          # paper | joint | joint-mounting | opencv-handeye | simulator-truth | ...
    G_T_N: [[...4x4...]]            # navigation optical frame N -> gimbal base G (FRD)
    C_T_Gt: [[...4x4...]]           # inspection camera mounting; translation = the one observable offset (metres)
    nav_intrinsics: {fx, fy, cx, cy, width, height, dist}    # or a path to a ROS camera_info YAML
    ins_intrinsics: {...}                                     # or a path
    reprojection_rms_px: {nav: 0.4, ins: 0.6}
    samples: {used: 20, rejected: [{sample: "p2_j1", reason: "..."}]}
    notes: ["pan zero-offset folded into G_T_N", ...]
    gimbal_zero_offset_deg: {pan: 1.3, tilt: -1.0}   # optional: this boot's zero-offset relative to the model

Pan zero-offset is folded into ``G_T_N``, tilt zero-offset into ``C_T_Gt``'s rotation, and the induced translation
and mounting offset are one vector (``C_T_Gt``'s translation): see :mod:`microinspect.geometry.kinematics`.
The optional ``gimbal_zero_offset_deg`` is the gimbal's zero-offset *relative to the model* (true joint angle =
reported + offset, :class:`microinspect.gimbal.correction.ZeroOffset`), as ``microinspect calibrate refine``
measures it from a flight; absent means none. The file is never overwritten unless asked.
"""

from __future__ import annotations

import datetime as _dt
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from microinspect.errors import CalibrationError, InputError
from microinspect.geometry.camera import Intrinsics
from microinspect.geometry.kinematics import KinematicModel
from microinspect.geometry.transforms import RigidTransform
from microinspect.interfaces.values import MAX_OFFSET_DEG, ZeroOffset
from microinspect.io.camera_info import load_camera_info

FORMAT = "microinspect-calibration/1"


class RejectedSample(BaseModel):
    sample: str
    reason: str


class SampleCounts(BaseModel):
    used: int = 0
    rejected: list[RejectedSample] = Field(default_factory=list)
    skipped: list[RejectedSample] = Field(default_factory=list)


class GimbalZeroOffsetDeg(BaseModel):
    """The gimbal's pan/tilt zero-offset in degrees (true = reported + offset), relative to the model."""

    model_config = ConfigDict(extra="forbid")

    pan: float = 0.0
    tilt: float = 0.0

    @field_validator("pan", "tilt")
    @classmethod
    def _v_angle(cls, v):
        if not np.isfinite(v) or abs(v) > MAX_OFFSET_DEG:
            raise ValueError(f"expected a finite zero-offset of at most {MAX_OFFSET_DEG:g} deg, got {v}")
        return float(v)


def _check_matrix4(v):
    a = np.asarray(v, dtype=float)
    if a.shape != (4, 4):
        raise ValueError(f"expected a 4x4 matrix, got shape {a.shape}")
    RigidTransform.from_matrix(a)  # raises on a non-rigid matrix
    return a.tolist()


class CalibrationFile(BaseModel):
    """The schema of the calibration file (validated; an error names the field)."""

    model_config = ConfigDict(extra="allow")

    format: str = FORMAT
    created: str = Field(default_factory=lambda: _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"))
    method: str
    G_T_N: list[list[float]]
    C_T_Gt: list[list[float]] = Field(default_factory=lambda: np.eye(4).tolist())
    nav_intrinsics: dict[str, Any] | str
    ins_intrinsics: dict[str, Any] | str
    reprojection_rms_px: dict[str, float] = Field(default_factory=dict)
    samples: SampleCounts = Field(default_factory=SampleCounts)
    notes: list[str] = Field(default_factory=list)
    gimbal_zero_offset_deg: GimbalZeroOffsetDeg | None = None

    @field_validator("G_T_N", "C_T_Gt")
    @classmethod
    def _v_transform(cls, v):
        return _check_matrix4(v)

    @field_validator("format")
    @classmethod
    def _v_format(cls, v):
        if not v.startswith("microinspect-calibration/"):
            raise ValueError(f"not a microinspect calibration file (format '{v}')")
        return v


def _intrinsics(value, base: Path, field: str) -> Intrinsics:
    if isinstance(value, str):
        p = Path(value)
        return load_camera_info(p if p.is_absolute() else base / p)
    try:
        return Intrinsics.from_dict(value)
    except InputError as e:
        raise CalibrationError(f"calibration file: {field}: {e}") from None


def model_from_file(doc: CalibrationFile, base_dir=".") -> KinematicModel:
    """The kinematic model a calibration file describes (offset carried in ``C_T_Gt``, ``Gt_t_G`` zero)."""
    base = Path(base_dir)
    return KinematicModel(
        K_nav=_intrinsics(doc.nav_intrinsics, base, "nav_intrinsics"),
        K_ins=_intrinsics(doc.ins_intrinsics, base, "ins_intrinsics"),
        G_T_N=RigidTransform.from_matrix(doc.G_T_N),
        C_T_Gt=RigidTransform.from_matrix(doc.C_T_Gt),
    )


def file_from_model(model: KinematicModel, method: str, **extra) -> CalibrationFile:
    """A calibration file for ``model``; ``Gt_t_G`` and the mounting offset are stored as their observable sum."""
    C_T_Gt = RigidTransform(model.C_T_Gt.R, model.combined_offset_C)
    return CalibrationFile(
        method=method,
        G_T_N=model.G_T_N.matrix.tolist(),
        C_T_Gt=C_T_Gt.matrix.tolist(),
        nav_intrinsics=model.K_nav.to_dict(),
        ins_intrinsics=model.K_ins.to_dict(),
        **extra,
    )


def zero_offset_from_file(doc: CalibrationFile) -> ZeroOffset:
    """The gimbal zero-offset a calibration file carries (none when the field is absent)."""
    z = doc.gimbal_zero_offset_deg
    return ZeroOffset() if z is None else ZeroOffset.from_deg(z.pan, z.tilt)


def with_zero_offset(doc: CalibrationFile, offset: ZeroOffset, *, C_T_Gt: RigidTransform | None = None,
                     note: str | None = None, base_dir=None) -> CalibrationFile:
    """A new calibration file: ``doc`` with ``gimbal_zero_offset_deg`` set to ``offset`` (and ``C_T_Gt`` replaced,
    ``note`` appended to the notes, a fresh ``created``; the method stays). Intrinsics given as relative paths
    are made absolute against ``base_dir`` (the folder of ``doc``), so the new file can be written anywhere."""
    data = doc.model_dump()
    data.pop("created", None)
    for key in ("nav_intrinsics", "ins_intrinsics"):
        v = data[key]
        if isinstance(v, str) and base_dir is not None and not Path(v).is_absolute():
            data[key] = str((Path(base_dir) / v).resolve())
    data["gimbal_zero_offset_deg"] = {"pan": offset.pan_deg, "tilt": offset.tilt_deg}
    if C_T_Gt is not None:
        data["C_T_Gt"] = C_T_Gt.matrix.tolist()
    if note:
        data["notes"] = [*data.get("notes", []), note]
    return CalibrationFile.model_validate(data)


def load_calibration(path) -> tuple[KinematicModel, CalibrationFile]:
    """Load a calibration file: the kinematic model and the file's full contents.

    Raises:
        CalibrationError: missing file, invalid YAML or a field that fails validation (named in the message).
    """
    from microinspect.io.config import read_yaml_mapping

    p = Path(path)
    raw = read_yaml_mapping(p, "calibration file", error=CalibrationError,
                            missing_hint="; create one with 'microinspect calibrate'",
                            empty_hint="write it with 'microinspect calibrate' or give another file")
    _refuse_misspelt_fields(raw, p)
    try:
        doc = CalibrationFile.model_validate(raw)
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(x) for x in first["loc"])
        raise CalibrationError(f"{p}: field '{where}': {first['msg']}") from None
    return model_from_file(doc, p.parent), doc


def _refuse_misspelt_fields(raw: dict, p: Path) -> None:
    """The file keeps extra fields (the tool's target, sources, uncertainty ...), so a misspelt one would be kept
    too and its value never used (a ``gimbal_zero_offst_deg`` flies without the offset): refuse a key that is not
    a field but nearly one that the file lacks."""
    from microinspect.errors import closest_name

    fields = list(CalibrationFile.model_fields)
    for key in raw:
        if key in fields:
            continue
        close = closest_name(key, fields, cutoff=0.8)
        if close and close not in raw:
            raise CalibrationError(f"{p}: unknown field '{key}' (did you mean '{close}'?); correct its name")


def save_calibration(doc: CalibrationFile, path, *, force: bool = False) -> Path:
    """Write the calibration file; refuses to overwrite an existing file unless ``force``."""
    p = Path(path)
    if p.is_dir():
        raise CalibrationError(f"{p} is a folder; the calibration is one YAML file: give a file path such as "
                               f"{p / 'calib.yaml'}")
    if p.exists() and not force:
        raise CalibrationError(f"{p} exists; pass --force to overwrite it or choose another output path")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CalibrationError(f"{p}: cannot create its folder ({e.strerror or e}); choose a writable path") from None
    tmp = p.with_suffix(p.suffix + ".tmp")
    data = doc.model_dump(mode="json")
    if data.get("gimbal_zero_offset_deg", 0) is None:  # optional: absent rather than null
        del data["gimbal_zero_offset_deg"]
    tmp.write_text(yaml.safe_dump(data, sort_keys=False))
    tmp.replace(p)
    return p
