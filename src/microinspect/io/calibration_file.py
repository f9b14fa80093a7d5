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
import math
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from microinspect.errors import CalibrationError, ConfigError
from microinspect.geometry.camera import Intrinsics
from microinspect.geometry.kinematics import KinematicModel
from microinspect.geometry.transforms import RigidTransform
from microinspect.interfaces.values import MAX_OFFSET_DEG, ZeroOffset
from microinspect.io.camera_info import load_camera_info

FORMAT = "microinspect-calibration/1"


class RejectedSample(BaseModel):
    model_config = ConfigDict(extra="forbid")

    sample: str
    reason: str


class SampleCounts(BaseModel):
    model_config = ConfigDict(extra="forbid")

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


class _FieldError(ValueError):
    """A validator's error about one key inside its field (``fx`` of ``nav_intrinsics``): the message names
    ``field.key``, not the whole field."""

    def __init__(self, key: str, msg: str):
        super().__init__(msg)
        self.key = key
        self.msg = msg


#: The keys of an intrinsics mapping (``Intrinsics.to_dict``): required, then optional.
_INTRINSICS_KEYS = ("fx", "fy", "cx", "cy", "width", "height")
_INTRINSICS_OPTIONAL = ("dist",)
_INTRINSICS_WHAT = {"fx": "a number > 0 (the focal length, pixels)", "fy": "a number > 0 (the focal length, pixels)",
                    "cx": "a number (the principal point's x, pixels)",
                    "cy": "a number (the principal point's y, pixels)",
                    "width": "an integer > 0 (the image width, pixels)",
                    "height": "an integer > 0 (the image height, pixels)"}


def _number(v) -> float | None:
    """``v`` as a finite number (a number, or a string holding one, as pydantic reads the other fields), else
    None; a boolean is not a number."""
    import numbers

    if isinstance(v, bool):
        return None
    if isinstance(v, numbers.Real | str):
        try:
            x = float(v)
        except ValueError:
            return None
        return x if math.isfinite(x) else None
    return None


def _check_intrinsics(v):
    """An intrinsics field: the path of a ROS camera_info YAML file, or the mapping ``Intrinsics.to_dict`` writes
    (every key type-checked here, so that a wrong value is named, not a ``float()`` traceback)."""
    if isinstance(v, str):
        if not v.strip():
            raise ValueError("expected the path of a ROS camera_info YAML file or a mapping of fx, fy, cx, cy, "
                             "width, height (and dist), got an empty string")
        return v
    if not isinstance(v, dict):
        raise ValueError(f"expected a mapping of fx, fy, cx, cy, width, height (and dist) or the path of a ROS "
                         f"camera_info YAML file, got {v!r}")
    known = (*_INTRINSICS_KEYS, *_INTRINSICS_OPTIONAL)
    for key in v:
        if key not in known:
            raise _FieldError(str(key), _unknown_field(str(key), known))
    for key in _INTRINSICS_KEYS:
        if key not in v:
            raise _FieldError(key, f"missing; expected {_INTRINSICS_WHAT[key]}")
    out = {}
    for key in _INTRINSICS_KEYS:
        x = _number(v[key])
        integer = key in ("width", "height")
        if x is None or (integer and x != int(x)) or (key in ("fx", "fy", "width", "height") and not x > 0):
            raise _FieldError(key, f"expected {_INTRINSICS_WHAT[key]}, got {v[key]!r}")
        out[key] = int(x) if integer else x
    dist = v.get("dist")
    dist = [] if dist is None else dist
    if not isinstance(dist, list | tuple) or not all(_number(d) is not None for d in dist):
        raise _FieldError("dist", f"expected a list of finite OpenCV distortion coefficients (k1, k2, p1, p2[, k3, "
                          f"...]) or [] for none, got {dist!r}")
    if len(dist) not in (0, 4, 5, 8, 12, 14):
        raise _FieldError("dist", f"expected 0, 4, 5, 8, 12 or 14 OpenCV distortion coefficients, got {len(dist)}")
    out["dist"] = [_number(d) for d in dist]
    return out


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

    @field_validator("nav_intrinsics", "ins_intrinsics", mode="before")
    @classmethod
    def _v_intrinsics(cls, v):
        return _check_intrinsics(v)

    @field_validator("created", mode="before")
    @classmethod
    def _v_created(cls, v):
        # YAML reads an unquoted ISO timestamp (as the module docstring writes it) as a datetime
        return v.isoformat() if isinstance(v, _dt.date) else v

    @field_validator("format")
    @classmethod
    def _v_format(cls, v):
        if not v.startswith("microinspect-calibration/"):
            raise ValueError(f"not a microinspect calibration file (format '{v}')")
        return v


def _intrinsics(value, base: Path, field: str, source: str) -> Intrinsics:
    if isinstance(value, str):
        p = Path(value)
        try:
            return load_camera_info(p if p.is_absolute() else base / p)
        except ConfigError as e:  # the camera_info file's own error names that file: name the field that gave it
            raise CalibrationError(f"{source}: field '{field}' ({value}): {e}") from None
    return Intrinsics.from_dict(value)  # every key checked by _check_intrinsics when the file was validated


def model_from_file(doc: CalibrationFile, base_dir=".", source=None) -> KinematicModel:
    """The kinematic model a calibration file describes (offset carried in ``C_T_Gt``, ``Gt_t_G`` zero).
    ``source`` (the file's path) names the file in an error; default: ``calibration file``."""
    base = Path(base_dir)
    where = "calibration file" if source is None else str(source)
    return KinematicModel(
        K_nav=_intrinsics(doc.nav_intrinsics, base, "nav_intrinsics", where),
        K_ins=_intrinsics(doc.ins_intrinsics, base, "ins_intrinsics", where),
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
        raise CalibrationError(f"{p}: {_validation_text(e)}") from None
    return model_from_file(doc, p.parent, p), doc


def _validation_text(e: ValidationError) -> str:
    """The first error of a calibration file's validation as ``field 'a.b': what is wrong (got ...); the fix``."""
    errs = e.errors()
    first = next((x for x in errs if x["type"] == "extra_forbidden"), errs[0])
    loc = [str(x) for x in first["loc"]]
    err = (first.get("ctx") or {}).get("error")
    msg = first["msg"].removeprefix("Value error, ")
    if isinstance(err, _FieldError):  # a key inside the field (nav_intrinsics.fx): name it
        loc.append(err.key)
        msg = err.msg
    elif first["type"] == "extra_forbidden":
        msg = _unknown_nested(first["loc"])
    elif first["type"] == "missing":
        msg = "missing; add it (write the file with 'microinspect calibrate')"
    elif "input" in first and not isinstance(first["input"], dict | list) and first["type"] != "value_error":
        shown = repr(first["input"])
        msg += f", got {shown if len(shown) <= 60 else shown[:57] + '...'}"
    where = ".".join(loc) or "(root)"
    fix = "" if "; " in msg else "; correct it in the file or write the file again with 'microinspect calibrate'"
    return f"field '{where}': {msg}{fix}"


def _unknown_nested(loc: tuple) -> str:
    """The message for an unknown key inside a field (samples.rejectd, gimbal_zero_offset_deg.pann)."""
    from typing import get_args

    node = CalibrationFile
    for part in loc[:-1]:
        if isinstance(part, int):
            continue  # an item of a list: the same model
        field = getattr(node, "model_fields", {}).get(part)
        kinds = () if field is None else (field.annotation, *get_args(field.annotation))
        kinds = (*kinds, *(a for k in kinds for a in get_args(k)))  # list[RejectedSample], X | None
        node = next((k for k in kinds if isinstance(k, type) and issubclass(k, BaseModel)), None)
        if node is None:
            return "unknown field; correct its name or remove it"
    return _unknown_field(str(loc[-1]), list(node.model_fields))


def _unknown_field(key: str, names) -> str:
    """The message for a key that is none of ``names``: the nearest one, else all of them, and the fix."""
    from microinspect.errors import closest_name

    close = closest_name(key, names)
    return ("unknown field" + (f" (did you mean '{close}'?)" if close else f" (the fields here: {', '.join(names)})")
            + "; correct its name or remove it")


#: Fields ``microinspect calibrate`` writes beside the schema's (kept, for the record; the pipeline reads none).
TOOL_FIELDS = ("target", "sources", "sample_rms_px", "uncertainty", "flagged", "model_selection", "synthetic")


def _refuse_misspelt_fields(raw: dict, p: Path) -> None:
    """The file keeps extra fields (the tool's :data:`TOOL_FIELDS`, a user's own such as ``site`` or ``note``), so
    a misspelt one would be kept too and its value never used (a ``gimbal_zero_offst_deg`` flies without the
    offset): refuse a key that is not a field but nearly one of the schema's, where that field is absent or empty
    (``gimbal_zero_offset_deg:`` left null beside the misspelt one). Beside a field with a value a near name is the
    user's own (``note`` beside ``notes``) and is kept."""
    from microinspect.errors import closest_name

    fields = list(CalibrationFile.model_fields)
    for key in raw:
        if key in fields or key in TOOL_FIELDS:
            continue
        close = closest_name(key, fields, cutoff=0.8)
        if close and raw.get(close) in (None, {}, [], ""):
            also = f"; correct its name (the file also has '{close}', empty: keep one)" if close in raw else \
                "; correct its name"
            raise CalibrationError(f"{p}: unknown field '{key}' (did you mean '{close}'?){also}")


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
