"""Cross-camera registration of one capture: where the inspection image really lies in the navigation image.

The kinematic model predicts the inspection footprint in the navigation image (the inverse of the paper's f at
the window depth). That prediction implies a homography ``nav_H_ins`` (inspection pixels -> navigation pixels)
for a surface fronto-parallel to N. The inspection image, low-passed to the navigation scale (f_nav / f_ins is
about 0.03 on the simulation rig, so a 12 deg footprint is only about 38 x 21 navigation pixels), is warped with
that homography into a neighbourhood of the predicted footprint (given the navigation depth, pixel by pixel
through the surface's own depth instead, so that relief off the plane is drawn where the navigation camera sees
it: :func:`_surface_maps`), and the residual translation between the warped template and the navigation image is
measured in two steps:

1. an integer search by normalised cross-correlation over the neighbourhood (one footprint size of margin), whose
   second-best local maximum tells a repetitive texture from a unique one;
2. a sub-pixel refinement, by ECC with a translation motion model (the default) or by phase correlation
   (Hanning window, damped passes that re-warp the template until the last residual is a few hundredths of a
   pixel), which must agree with a parabolic fit of the correlation peak.

On synthetic pairs (tests/test_registration.py) the measured centre is within 0.02 navigation pixels (median) of
the truth with ECC and 0.05 with phase correlation at 12 deg, for biases up to 1.3 deg.

The measured footprint centre is the predicted centre plus that residual. Low texture, an ambiguous or weak
correlation peak, a peak on the border of the search area or a failed fit give ``ok=False`` with a reason: a
capture gives no measurement rather than a wrong one.

Pixels are undistorted (undistort the images first with :mod:`microinspect.perception.distortion`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from microinspect.errors import InputError
from microinspect.geometry.camera import Intrinsics
from microinspect.geometry.kinematics import KinematicModel
from microinspect.geometry.metrics import angular_error_rad

METHODS = ("phase", "ecc")
#: The step taken on each phase-correlation pass, as a fraction of the measured residual.
PHASE_STEP = 0.6
#: The smallest template side (navigation pixels) that phase correlation is trusted with.
PHASE_MIN_SIDE_PX = 16


@dataclass(frozen=True, eq=False)
class Registration:
    """The result of registering one inspection frame against the navigation frame of the same instant.

    Attributes:
        ok: True when the measurement passed every gate; otherwise the measured values are NaN.
        reason: why there is no measurement (starts with "no measurement"), None when ok.
        predicted_center_uv: (2,) navigation pixels, the inspection principal point mapped by the model.
        measured_center_uv: (2,) navigation pixels, predicted centre + residual (NaN when not ok).
        residual_px: (2,) navigation pixels, measured minus predicted (NaN when not ok).
        quality: phase-correlation response (method "phase") or ECC correlation coefficient (method "ecc"),
            NaN where the refinement did not run.
        texture: RMS intensity gradient of the warped template, intensity units (0..1) per navigation pixel.
        distinctness: best minus second-best local maximum of the normalised cross-correlation (0..2);
            small for a repetitive texture. NaN where the search did not run.
        footprint_uv: (4, 2) navigation pixels, the predicted footprint corners (inspection corners in the order
            top-left, top-right, bottom-right, bottom-left).
        mode: what was matched: "texture" (the images as they are) or "border" (the surface's silhouette, the
            background blacked out; see ``ins_mask`` of :func:`register_capture`).
        direction_uv: (2,) unit vector, navigation pixels, when only the residual's component along it was
            measured (a straight border: across it, not along it); the residual is then along it. None: both.
        tolerance_px: half-width, navigation pixels, of the interval the measurement cannot resolve (along
            ``direction_uv``, else on each axis); 0 for a texture match. A border (mode "border": the
            background blacked out, or the silhouettes alone) is quantised: the navigation silhouette is the
            window plane's pixels in the depth, one bit per pixel, so its edge is known only to +-0.5 px, and
            every capture of the same edge from the same pose shares that error (it does not average out). Consumers take the measurement as an interval
            (:func:`~microinspect.geometry.metrics.residual_beyond_tolerance`).
        spread_px: how far apart the template's halves register (left against right, top against bottom, each
            by ECC from the whole template's answer): the RMS over both splits of half their distance, navigation
            pixels; NaN where not measured (phase correlation, a half under 6 px). A match led by a few small
            hard-edged features (the car's scratches, seams and trim, drawn into the navigation frame without
            anti-aliasing, so their edges sit on pixel boundaries) reads each feature up to half a pixel off, the
            halves disagree, and the spread follows the error: on the car's day-1 flight the 7 texture
            registrations were 0.29 nav px rms off the truth with a spread of 0.33 rms (correlation 0.71), where
            the quality (ECC 0.92-0.99) said nothing. Like ``tolerance_px``, captures of the same features from
            the same pose share that error, so it does not average out (:func:`~microinspect.geometry.metrics.measurement_tolerance_px`).
    """

    ok: bool
    reason: str | None
    predicted_center_uv: np.ndarray
    measured_center_uv: np.ndarray
    residual_px: np.ndarray
    quality: float
    texture: float
    distinctness: float = float("nan")
    footprint_uv: np.ndarray | None = None
    mode: str = "texture"
    direction_uv: np.ndarray | None = None
    tolerance_px: float = 0.0
    spread_px: float = float("nan")


#: The least side (navigation pixels) of a template half in the split check (``Registration.spread_px``).
SPLIT_MIN_SIDE_PX = 6

#: The quantisation of a border measured on silhouettes alone (see ``Registration.tolerance_px``), nav pixels.
SILHOUETTE_TOLERANCE_PX = 0.5


def predicted_homography(model: KinematicModel, G_R_Gt, depth_I_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The homography ``nav_H_ins`` (3, 3), inspection pixels -> navigation pixels, that the model predicts.

    The surface is taken as the plane z_N = d fronto-parallel to N through the point at ``depth_I_m`` along the
    inspection optical axis (the window's range), which is how a window's depth is measured in the nav image.

    Returns:
        nav_H_ins (3, 3) and the predicted footprint centre (2,) in navigation pixels; NaN-filled when the
        inspection rays do not reach that plane.
    """
    K_ins = model.K_ins
    pp_I = np.array([K_ins.cx, K_ins.cy])
    # The window point on the optical axis at range depth_I_m, in N: its z is the fronto-parallel plane's depth.
    o_N, d_N = model.ins_rays_in_N(pp_I[None], G_R_Gt)
    nav_depth_m = float((o_N + depth_I_m * d_N[0])[2])
    nan = np.full((3, 3), np.nan), np.full(2, np.nan)
    if not np.isfinite(nav_depth_m) or nav_depth_m <= 0:
        return nan
    w, h = K_ins.width, K_ins.height
    # A 3x3 grid of inspection pixels rather than the 4 corners: the same homography for a plane, but a
    # least-squares fit stays well conditioned if one corner ray grazes the plane.
    gu, gv = np.meshgrid([0.0, (w - 1) / 2, w - 1.0], [0.0, (h - 1) / 2, h - 1.0])
    uv_I = np.column_stack([gu.ravel(), gv.ravel()])
    uv_N = model.ins_to_nav_at_depth(uv_I, nav_depth_m, G_R_Gt)
    if not np.all(np.isfinite(uv_N)):
        return nan
    H, _ = cv2.findHomography(uv_I, uv_N, 0)
    if H is None:
        return nan
    center = model.ins_to_nav_at_depth(pp_I[None], nav_depth_m, G_R_Gt)[0]
    return H, center


def _gray(img: np.ndarray, name: str, min_hw: tuple[int, int]) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise InputError(f"{name}: expected an RGB image of shape (H, W, 3) and dtype uint8, "
                         f"got shape {a.shape} and dtype {a.dtype}")
    if a.shape[0] < min_hw[0] or a.shape[1] < min_hw[1]:
        raise InputError(f"{name}: expected at least {min_hw[0]} x {min_hw[1]} pixels, got {a.shape[:2]}")
    return cv2.cvtColor(np.ascontiguousarray(a), cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0


def _inner_rect(mask: np.ndarray, center: np.ndarray) -> tuple[int, int, int, int] | None:
    """The largest rectangle (x0, y0, x1, y1), exclusive ends, centred near ``center`` with every mask pixel set."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    cx, cy = round(float(center[0])), round(float(center[1]))
    hw, hh = (xs.max() - xs.min()) / 2.0, (ys.max() - ys.min()) / 2.0
    # Shrink the footprint's bounding box about its centre until it fits inside the (possibly rotated) footprint.
    for s in np.linspace(1.0, 0.2, 41):
        ax, ay = int(hw * s), int(hh * s)
        x0, x1, y0, y1 = cx - ax, cx + ax + 1, cy - ay, cy + ay + 1
        if x0 < 0 or y0 < 0 or x1 > mask.shape[1] or y1 > mask.shape[0]:
            continue
        if mask[y0:y1, x0:x1].all():
            return x0, y0, x1, y1
    return None


def _second_peak(score: np.ndarray, best_xy: tuple[int, int]) -> float:
    """The highest local maximum of a correlation surface other than the best one (and its 1-px neighbours)."""
    dil = cv2.dilate(score, np.ones((3, 3), np.uint8))
    peaks = (score >= dil) & np.isfinite(score)
    bx, by = best_xy
    peaks[max(by - 1, 0):by + 2, max(bx - 1, 0):bx + 2] = False
    return float(score[peaks].max()) if peaks.any() else -1.0



def _neighbourhood(corners_N, margin: float, shape) -> tuple[int, int, int, int] | None:
    """The footprint's bounding box (corners (4, 2) in N) grown by ``margin`` footprint sizes and clipped to an
    image of ``shape``: (x0, y0, x1, y1), or None when less than 8 px of it is left on either axis."""
    lo, hi = corners_N.min(axis=0), corners_N.max(axis=0)
    size = hi - lo
    x0, y0 = np.floor(lo - margin * size).astype(int)
    x1, y1 = np.ceil(hi + margin * size).astype(int) + 1
    x0, y0 = max(int(x0), 0), max(int(y0), 0)
    x1, y1 = min(int(x1), shape[1]), min(int(y1), shape[0])
    if x1 - x0 < 8 or y1 - y0 < 8:
        return None
    return x0, y0, x1, y1

def _no(reason: str, center, quality=np.nan, texture=np.nan, distinctness=np.nan, footprint=None) -> Registration:
    nan2 = np.full(2, np.nan)
    return Registration(False, f"no measurement: {reason}", np.asarray(center, float), nan2, nan2.copy(),
                        float(quality), float(texture), float(distinctness), footprint)


def register_capture(nav_rgb, ins_rgb, model: KinematicModel, G_R_Gt, depth_I_m: float, *,
                     method: str = "ecc", margin: float = 1.0, min_texture: float = 0.01,
                     min_ncc: float = 0.8, min_distinctness: float = 0.15, min_quality: float | None = None,
                     iterations: int = 15, max_disagreement_px: float = 0.5, nav_depth_m=None,
                     plane_tol: float = 0.15, min_on_plane: float = 0.6, ins_mask=None) -> Registration:
    """Measure the inspection footprint in the navigation image of the same instant.

    Args:
        nav_rgb: (H, W, 3) uint8 navigation image, undistorted, matching ``model.K_nav``.
        ins_rgb: (h, w, 3) uint8 inspection image, undistorted, matching ``model.K_ins``.
        model: the kinematic model used for the prediction (the one the gimbal was pointed with).
        G_R_Gt: (3, 3) the gimbal orientation the gimbal reported for this frame (base frame G).
        depth_I_m: the window's range along the inspection optical axis, metres (> 0).
        method: "ecc" (ECC, translation model; the default: median error 0.02 nav px on synthetic pairs) or
            "phase" (phase correlation, Hanning window, iterated; about 0.05-0.1 px, noisier).
        margin: search margin around the predicted footprint, in footprint sizes.
        min_texture: the least RMS gradient of the template (intensity 0..1 per nav pixel) worth measuring.
        min_ncc: the least normalised cross-correlation at the integer peak. On synthetic pairs a true match
            scored >= 0.95 (with nav noise of 8 grey levels) and a template searched in an unrelated texture
            <= 0.77: phase response alone does not tell them apart (about 0.9 for both after refinement).
        min_distinctness: the least margin of the best correlation peak over the second-best local maximum
            (true matches >= 0.24, unrelated textures <= 0.16, a fine grid about 0).
        min_quality: the least refinement quality; default 0.3 for "phase", 0.8 for "ecc".
        iterations: phase-correlation passes (each re-warps the template by the residual so far).
        max_disagreement_px: the most the refined residual may differ, per axis, from the parabolic sub-pixel
            peak of the cross-correlation (a refinement that wanders further has locked onto something else).
        nav_depth_m: (H, W) the navigation depth of the same frame (NaN/inf/<= 0 invalid), or None. With it,
            navigation pixels off the window's plane are masked out of the match: the homography holds for that
            plane only, and a footprint across a depth edge (a car's roof line against the sky, a trap's border,
            a trunk's silhouette) sees the background shifted by the parallax between the cameras. In the
            simulator, unmasked, such captures were registered 1-18 px off.
        plane_tol: a navigation pixel is on the plane when its depth is within this fraction of the plane's.
        min_on_plane: the least share of the matched template on the plane.
        ins_mask: (h, w) bool, the surface's pixels in the inspection image (e.g. its colour segmentation), or
            None. With it and ``nav_depth_m``, a capture the texture cannot register (a plain or finely gridded
            board such as a sticky trap) is registered on the surface's border: in both images everything off the
            surface (off the window's plane in the navigation depth, outside ``ins_mask`` in the inspection image)
            is set to black, which removes the background and its parallax but keeps the border's step, whose
            position is the measurement (a corner in the footprint fixes both axes).

    Returns:
        A :class:`Registration`; ``ok=False`` with a reason when the capture gives no trustworthy measurement.

    Raises:
        InputError: images of the wrong shape or dtype or size for the model's cameras, a bad rotation, depth,
            method or threshold.
    """
    if method not in METHODS:
        raise InputError(f"method: expected one of {METHODS}, got {method!r}")
    if not isinstance(model, KinematicModel):
        raise InputError(f"model: expected a KinematicModel, got {type(model).__name__}")
    nav = _gray(nav_rgb, "nav_rgb", (1, 1))
    ins = _gray(ins_rgb, "ins_rgb", (1, 1))
    if nav.shape != (model.K_nav.height, model.K_nav.width):
        raise InputError(f"nav_rgb: expected {model.K_nav.height} x {model.K_nav.width} pixels to match K_nav, "
                         f"got {nav.shape}; resize the image or scale the intrinsics (Intrinsics.scaled)")
    if ins.shape != (model.K_ins.height, model.K_ins.width):
        raise InputError(f"ins_rgb: expected {model.K_ins.height} x {model.K_ins.width} pixels to match K_ins, "
                         f"got {ins.shape}; resize the image or scale the intrinsics (Intrinsics.scaled)")
    R = np.asarray(G_R_Gt, dtype=float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) \
            or np.linalg.det(R) <= 0:
        raise InputError(f"G_R_Gt: expected a rotation matrix of shape (3, 3), got {np.asarray(G_R_Gt).tolist()}")
    try:
        depth = float(depth_I_m)
    except (TypeError, ValueError):
        raise InputError(f"depth_I_m: expected a positive number of metres, got {depth_I_m!r}") from None
    if not np.isfinite(depth) or depth <= 0:
        raise InputError(f"depth_I_m: expected a positive finite number of metres, got {depth_I_m!r}")
    if not (np.isfinite(margin) and margin > 0) or iterations < 1:
        raise InputError(f"margin: expected > 0 and iterations >= 1, got margin={margin}, iterations={iterations}")
    if min_quality is None:
        min_quality = 0.3 if method == "phase" else 0.8
    depth_N = None
    if nav_depth_m is not None:
        depth_N = np.asarray(nav_depth_m, dtype=np.float32)
        if depth_N.shape != nav.shape:
            raise InputError(f"nav_depth_m: expected shape {nav.shape} like nav_rgb, got {depth_N.shape}")
    mask_I = None
    if ins_mask is not None:
        mask_I = np.asarray(ins_mask, dtype=bool)
        if mask_I.shape != ins.shape:
            raise InputError(f"ins_mask: expected shape {ins.shape} like ins_rgb, got {mask_I.shape}")
    kw = dict(method=method, margin=margin, min_texture=min_texture, min_ncc=min_ncc,
              min_distinctness=min_distinctness, min_quality=min_quality, iterations=iterations,
              max_disagreement_px=max_disagreement_px, plane_tol=plane_tol, min_on_plane=min_on_plane)
    reg = _measure(nav, ins, model, R, depth, depth_N, **kw)
    if reg.ok or mask_I is None or depth_N is None:
        return reg
    # The texture gave nothing: try the surface's border, with the background blacked out in both images.
    on_plane = _on_plane(depth_N, _plane_depth(model, R, depth), plane_tol)
    if on_plane.all() or not mask_I.any() or mask_I.all():
        return reg  # no border in view
    # Holes in the inspection mask (insects stuck on a trap, specks) are surface too: close them.
    k = max(3, int(round(min(ins.shape) / 40)) | 1)
    mask_I = cv2.morphologyEx(mask_I.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((k, k), np.uint8)).astype(bool)
    border = _measure(np.where(on_plane, nav, 0.0).astype(np.float32), np.where(mask_I, ins, 0.0).astype(np.float32),
                      model, R, depth, None, **kw)
    if border.ok:  # the step at the border leads the match, and it is as quantised as the silhouette
        return replace(border, mode="border", tolerance_px=SILHOUETTE_TOLERANCE_PX)
    # A corner on a gridded board: the silhouettes alone (no grid to be ambiguous about) fix both axes.
    corner = _measure(on_plane.astype(np.float32), mask_I.astype(np.float32), model, R, depth, None, **kw)
    if corner.ok:
        return replace(corner, mode="border", tolerance_px=SILHOUETTE_TOLERANCE_PX)
    edge = _measure_straight_border(on_plane, mask_I, model, R, depth, margin=margin, min_ncc=min_ncc)
    if edge.ok:
        return edge
    return replace(reg, reason=f"{reg.reason}; on the surface's border: {edge.reason.split(': ', 1)[-1]}")


#: Least ratio of the smaller to the larger eigenvalue of the silhouette's structure tensor for a corner (both
#: axes measurable); below it the border is straight and only its normal is measured.
CORNER_MIN_EIGEN_RATIO = 0.15
#: Step of the line search across a straight border, navigation pixels.
EDGE_SEARCH_STEP_PX = 0.05
#: Largest offset sought across a straight border, navigation pixels (2.5 deg on the simulation rig).
EDGE_GROW_PX = 8.0


def _measure_straight_border(on_plane: np.ndarray, mask_I: np.ndarray, model: KinematicModel, R, depth: float, *,
                             margin: float, min_ncc: float) -> Registration:
    """The residual across a straight border of the surface: the inspection silhouette (``mask_I``, warped to
    navigation scale, soft at its edge) slid along the border's normal over the navigation silhouette (the
    window plane's pixels in the navigation depth) to the best normalised cross-correlation. The component along
    the border is not measured (``direction_uv`` says which one was)."""
    H, center = predicted_homography(model, R, depth)
    w, h = model.K_ins.width, model.K_ins.height
    corners_N = cv2.perspectiveTransform(np.array([[[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]]], float), H)[0]
    lo, hi = corners_N.min(axis=0), corners_N.max(axis=0)
    size = hi - lo
    box = _neighbourhood(corners_N, margin, on_plane.shape)
    if box is None:
        return _no("the predicted footprint lies outside the navigation image", center, footprint=corners_N)
    x0, y0, x1, y1 = box
    nav_s = on_plane[y0:y1, x0:x1].astype(np.float32)
    pw, ph = x1 - x0, y1 - y0
    J = _jacobian(H, np.array([(w - 1) / 2, (h - 1) / 2]))
    scale = float(np.sqrt(abs(np.linalg.det(J))))
    sw, sh = max(round(w * min(scale, 1.0)), 2), max(round(h * min(scale, 1.0)), 2)
    small = cv2.resize(mask_I.astype(np.float32), (sw, sh), interpolation=cv2.INTER_AREA)
    S = np.array([[sw / w, 0, 0.5 * sw / w - 0.5], [0, sh / h, 0.5 * sh / h - 0.5], [0, 0, 1]])
    patch_H_small = np.array([[1.0, 0, -x0], [0, 1, -y0], [0, 0, 1]]) @ H @ np.linalg.inv(S)
    # Compared over the footprint's box grown by the largest offset sought: the border may lie just outside the
    # predicted footprint. The silhouette beyond the inspection image is its border row or column replicated,
    # which continues a straight border correctly.
    grow = EDGE_GROW_PX
    rx0, ry0 = max(int(np.floor(lo[0] - grow)) - x0, 0), max(int(np.floor(lo[1] - grow)) - y0, 0)
    rx1, ry1 = min(int(np.ceil(hi[0] + grow)) - x0 + 1, pw), min(int(np.ceil(hi[1] + grow)) - y0 + 1, ph)
    if rx1 - rx0 < 6 or ry1 - ry0 < 6:
        return _no("the predicted footprint is too small or cut by the image border", center, footprint=corners_N)

    def template(t_uv) -> np.ndarray:
        T = np.array([[1.0, 0, t_uv[0]], [0, 1, t_uv[1]], [0, 0, 1]])
        return cv2.warpPerspective(small, T @ patch_H_small, (pw, ph), flags=cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_REPLICATE)

    t0 = template((0.0, 0.0))[ry0:ry1, rx0:rx1]
    gx = cv2.Sobel(t0, cv2.CV_32F, 1, 0, ksize=3)[1:-1, 1:-1]
    gy = cv2.Sobel(t0, cv2.CV_32F, 0, 1, ksize=3)[1:-1, 1:-1]
    st = np.array([[np.sum(gx * gx), np.sum(gx * gy)], [np.sum(gx * gy), np.sum(gy * gy)]], float)
    evals, evecs = np.linalg.eigh(st)
    if not evals[1] > 1e-6:
        return _no("no border in the footprint", center, footprint=corners_N)
    if evals[0] / evals[1] >= CORNER_MIN_EIGEN_RATIO:
        return _no("a corner of the border that did not register", center, footprint=corners_N)
    n = evecs[:, 1] / np.linalg.norm(evecs[:, 1])
    reach = min(float(margin * abs(size @ n)), EDGE_GROW_PX)
    ts = np.arange(-reach, reach + EDGE_SEARCH_STEP_PX / 2, EDGE_SEARCH_STEP_PX)
    best_t, best, scores = 0.0, -2.0, []
    for t in ts:
        tmpl = template(t * n)[ry0:ry1, rx0:rx1]
        a = tmpl - tmpl.mean()
        b = nav_s[ry0:ry1, rx0:rx1] - nav_s[ry0:ry1, rx0:rx1].mean()
        den = float(np.sqrt(np.sum(a * a) * np.sum(b * b)))
        c = float(np.sum(a * b) / den) if den > 1e-9 else -1.0
        scores.append(c)
        if c > best:
            best, best_t = c, float(t)
    scores = np.asarray(scores)
    i = int(np.argmax(scores))
    if best < min_ncc:
        return _no(f"weak correlation across the border ({best:.2f} < {min_ncc})", center, quality=best,
                   footprint=corners_N)
    if i in (0, len(ts) - 1):
        return _no("border match on the search limit (offset beyond the margin)", center, quality=best,
                   footprint=corners_N)
    shift = best_t * n
    return Registration(True, None, np.asarray(center, float), center + shift, shift, float(best), float("nan"),
                        float("nan"), corners_N, mode="border", direction_uv=n, tolerance_px=SILHOUETTE_TOLERANCE_PX)


def _measure(nav, ins, model: KinematicModel, R, depth: float, depth_N, *, method, margin, min_texture, min_ncc,
             min_distinctness, min_quality, iterations, max_disagreement_px, plane_tol,
             min_on_plane) -> Registration:
    """:func:`register_capture` on grey float32 images (0..1) already checked."""
    H, center = predicted_homography(model, R, depth)
    if not np.all(np.isfinite(H)):
        return _no("the inspection rays do not reach the window plane", center)
    w, h = model.K_ins.width, model.K_ins.height
    corners_I = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], float)
    corners_N = cv2.perspectiveTransform(corners_I[None], H)[0]

    # The neighbourhood: the footprint's bounding box grown by `margin` footprint sizes, clipped to the image.
    box = _neighbourhood(corners_N, margin, nav.shape)
    if box is None:
        return _no("the predicted footprint lies outside the navigation image", center, footprint=corners_N)
    x0, y0, x1, y1 = box
    patch_N = nav[y0:y1, x0:x1]
    pw, ph = x1 - x0, y1 - y0

    # Low-pass the inspection image to the navigation scale before warping (antialiasing): INTER_AREA over the
    # local scale of the homography at the image centre, then a near-unit-scale bilinear warp.
    J = _jacobian(H, np.array([(w - 1) / 2, (h - 1) / 2]))
    scale = float(np.sqrt(abs(np.linalg.det(J))))
    if not np.isfinite(scale) or scale <= 0:
        return _no("degenerate predicted homography", center, footprint=corners_N)
    if scale < 1.0:
        sw, sh = max(round(w * scale), 2), max(round(h * scale), 2)
        ins_small = cv2.resize(ins, (sw, sh), interpolation=cv2.INTER_AREA)
        # Pixel centres: x_small = (x + 0.5) * sw / w - 0.5.
        S = np.array([[sw / w, 0, 0.5 * sw / w - 0.5], [0, sh / h, 0.5 * sh / h - 0.5], [0, 0, 1]])
    else:
        ins_small, S = ins, np.eye(3)
    T_patch = np.array([[1.0, 0, -x0], [0, 1, -y0], [0, 0, 1]])
    patch_H_small = T_patch @ H @ np.linalg.inv(S)
    # Where each patch pixel's surface point lies in the (low-passed) inspection image: through the window's
    # plane, or with the navigation depth through the surface itself (see _surface_maps).
    maps = J_ns = plane_N = None
    if depth_N is not None:
        plane_m = _plane_depth(model, R, depth)
        plane_N = _on_plane(depth_N[y0:y1, x0:x1], plane_m, plane_tol)
        maps = _surface_maps(model, R, depth_N, (x0, y0, x1, y1), S, plane_m, plane_N)
        # Inspection (scaled) pixels per navigation pixel about the footprint's centre.
        J_ns = np.linalg.inv(_jacobian(patch_H_small, (S @ [(w - 1) / 2, (h - 1) / 2, 1.0])[:2]))

    def warp(shift_xy) -> np.ndarray:
        # Replicated borders: the phase passes shift the template by up to a pixel, and black entering from
        # outside the footprint would make the estimate jump between passes (they then oscillate).
        if maps is not None:
            # The content moved by shift_xy navigation pixels: every pixel samples the inspection image that
            # much (through the local scale) the other way, so that each keeps its own depth (a shift of the
            # template itself would carry a part's depth edge along with it).
            du, dv = J_ns @ np.asarray(shift_xy, float)
            return cv2.remap(ins_small, maps[0] - np.float32(du), maps[1] - np.float32(dv), cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_REPLICATE)
        T = np.array([[1.0, 0, shift_xy[0]], [0, 1, shift_xy[1]], [0, 0, 1]])
        return cv2.warpPerspective(ins_small, T @ patch_H_small, (pw, ph), flags=cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_REPLICATE)

    if maps is not None:
        sh_, sw_ = ins_small.shape
        valid = (maps[0] >= 0) & (maps[0] <= sw_ - 1) & (maps[1] >= 0) & (maps[1] <= sh_ - 1)
    else:
        ones = np.ones_like(ins_small)
        valid = cv2.warpPerspective(ones, patch_H_small, (pw, ph), flags=cv2.INTER_LINEAR) > 0.999
    valid = cv2.erode(valid.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    rect = _inner_rect(valid, center - [x0, y0])
    if rect is None or rect[2] - rect[0] < 6 or rect[3] - rect[1] < 6:
        return _no("the predicted footprint is too small or cut by the image border", center, footprint=corners_N)
    rx0, ry0, rx1, ry1 = rect
    tw, th = rx1 - rx0, ry1 - ry0
    template = warp((0.0, 0.0))[ry0:ry1, rx0:rx1]

    gx = cv2.Sobel(template, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(template, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    texture = float(np.sqrt(np.mean(gx[1:-1, 1:-1] ** 2 + gy[1:-1, 1:-1] ** 2)))
    if texture < min_texture or float(patch_N.std()) < min_texture:
        return _no("low texture", center, texture=texture, footprint=corners_N)
    if tw >= pw or th >= ph:
        return _no("the search area is cut by the image border", center, texture=texture, footprint=corners_N)

    # 1. Integer search. score[j, i] compares the template with patch_N[j:j+th, i:i+tw]; zero residual is
    #    at (rx0, ry0).
    score = cv2.matchTemplate(patch_N, template, cv2.TM_CCOEFF_NORMED)
    score[~np.isfinite(score)] = -1.0
    _, best, _, (bi, bj) = cv2.minMaxLoc(score)
    distinct = best - _second_peak(score, (bi, bj))
    if best < min_ncc:
        return _no(f"weak correlation ({best:.2f} < {min_ncc})", center, texture=texture, distinctness=distinct,
                   footprint=corners_N)
    if distinct < min_distinctness:
        return _no("repetitive texture (ambiguous correlation peak)", center, texture=texture,
                   distinctness=distinct, footprint=corners_N)
    if bi in (0, score.shape[1] - 1) or bj in (0, score.shape[0] - 1):
        return _no("correlation peak on the search border (offset beyond the margin)", center, texture=texture,
                   distinctness=distinct, footprint=corners_N)
    shift = np.array([bi - rx0, bj - ry0], float)
    ecc_mask = None
    if depth_N is not None:
        # Only the window's plane obeys the homography: navigation pixels off it (background behind a silhouette,
        # seen shifted by the parallax between the cameras) must not steer the match. Mask them at the matched
        # place and search again; the match must stay where it was (else it was led by the background).
        plane_N = cv2.erode(plane_N.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        for _ in range(2):
            tm = plane_N[bj:bj + th, bi:bi + tw]
            share = float(tm.mean())
            if share < min_on_plane:
                return _no(f"footprint across a depth edge ({share:.0%} on the window plane < {min_on_plane:.0%})",
                           center, texture=texture, distinctness=distinct, footprint=corners_N)
            if share == 1.0:
                break
            if method == "phase":
                return _no("footprint across a depth edge (phase correlation cannot mask it; use method='ecc')",
                           center, texture=texture, distinctness=distinct, footprint=corners_N)
            m8 = tm.astype(np.uint8)
            inner = cv2.erode(m8, np.ones((3, 3), np.uint8)).astype(bool)
            texture = float(np.sqrt(np.mean((gx ** 2 + gy ** 2)[inner]))) if inner.any() else 0.0
            if texture < min_texture:
                return _no("low texture on the window plane", center, texture=texture, footprint=corners_N)
            score = cv2.matchTemplate(patch_N, template, cv2.TM_CCOEFF_NORMED, mask=tm.astype(np.float32))
            score[~np.isfinite(score)] = -1.0
            _, best, _, (ni, nj) = cv2.minMaxLoc(score)
            distinct = best - _second_peak(score, (ni, nj))
            if best < min_ncc or distinct < min_distinctness:
                return _no(f"weak or ambiguous correlation on the window plane (NCC {best:.2f}, margin "
                           f"{distinct:.2f})", center, texture=texture, distinctness=distinct, footprint=corners_N)
            if ni in (0, score.shape[1] - 1) or nj in (0, score.shape[0] - 1):
                return _no("correlation peak on the search border (offset beyond the margin)", center,
                           texture=texture, distinctness=distinct, footprint=corners_N)
            moved = max(abs(ni - bi), abs(nj - bj))
            bi, bj = ni, nj
            if moved <= 1:
                break
        else:
            return _no("the match moved when the background was masked (led by content off the window plane)",
                       center, texture=texture, distinctness=distinct, footprint=corners_N)
        shift = np.array([bi - rx0, bj - ry0], float)
        ecc_mask = plane_N.astype(np.uint8)
    # A parabola through the peak and its neighbours: a coarse sub-pixel estimate (biased by up to ~0.2 px)
    # that the refinement must agree with; a refinement that wanders off it has locked onto something else.
    shift_ncc = shift + [_parabola(score[bj, bi - 1:bi + 2]), _parabola(score[bj - 1:bj + 2, bi])]

    # 2. Sub-pixel refinement on the template-sized window of the navigation image.
    spread = float("nan")
    if method == "phase":
        if min(tw, th) < PHASE_MIN_SIDE_PX:
            # A Hanning window over fewer rows leaves too little signal: on synthetic pairs the phase estimate
            # was then off by over half a pixel while ECC on the same template stayed within 0.05 px.
            return _no(f"template {tw} x {th} px too small for phase correlation (use method='ecc')", center,
                       texture=texture, distinctness=distinct, footprint=corners_N)
        win = cv2.createHanningWindow((tw, th), cv2.CV_32F)
        quality = np.nan
        # The navigation crop stays at one integer offset: re-rounding at every pass makes the estimate hop
        # between two crops when the residual sits near half a pixel, and the passes never settle.
        ix, iy = np.round(shift_ncc).astype(int)
        nx0, ny0 = rx0 + ix, ry0 + iy
        if nx0 < 0 or ny0 < 0 or nx0 + tw > pw or ny0 + th > ph:
            return _no("refinement left the search area", center, texture=texture, distinctness=distinct,
                       footprint=corners_N)
        target = patch_N[ny0:ny0 + th, nx0:nx0 + tw]
        shift = np.array([ix, iy], float)
        for _ in range(iterations):
            # The template moved by the sub-pixel part so far, so the last pass only measures what is left.
            moved = warp(shift - [ix, iy])[ry0:ry1, rx0:rx1]
            (dx, dy), quality = cv2.phaseCorrelate(moved, target, win)
            if not (np.isfinite(dx) and np.isfinite(dy)) or abs(dx) > 1.5 or abs(dy) > 1.5:
                return _no("phase correlation disagrees with the correlation peak", center, quality=quality,
                           texture=texture, distinctness=distinct, footprint=corners_N)
            # Damped: OpenCV's sub-pixel peak over- or under-shoots depending on the texture (gains of about
            # 0.7 to 1.6 on synthetic pairs); a full step can then oscillate about the answer.
            shift = shift + PHASE_STEP * np.array([dx, dy])
            if abs(dx) < 1e-3 and abs(dy) < 1e-3:
                break
        if abs(dx) > 0.05 or abs(dy) > 0.05:
            return _no("phase correlation did not converge", center, quality=quality, texture=texture,
                       distinctness=distinct, footprint=corners_N)
    else:
        warp_m = np.array([[1, 0, rx0 + shift[0]], [0, 1, ry0 + shift[1]]], np.float32)
        criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-6)
        try:
            quality, warp_m = cv2.findTransformECC(template, patch_N, warp_m, cv2.MOTION_TRANSLATION, criteria,
                                                   ecc_mask, 1)
        except cv2.error:
            return _no("ECC did not converge", center, texture=texture, distinctness=distinct,
                       footprint=corners_N)
        shift = np.array([warp_m[0, 2] - rx0, warp_m[1, 2] - ry0], float)
        last, rest = template, shift  # the template the answer came from, and its shift from it
        if maps is not None:
            # Through the depth, a template moved in one piece holds only where the surface is smooth over the
            # shift; drawn again at the shift it holds everywhere, and ECC measures what is left of it.
            for _ in range(4):
                last = warp(shift)[ry0:ry1, rx0:rx1]
                warp_m = np.array([[1, 0, rx0], [0, 1, ry0]], np.float32)
                try:
                    quality, warp_m = cv2.findTransformECC(last, patch_N, warp_m, cv2.MOTION_TRANSLATION,
                                                           criteria, ecc_mask, 1)
                except cv2.error:
                    return _no("ECC did not converge", center, texture=texture, distinctness=distinct,
                               footprint=corners_N)
                rest = np.array([warp_m[0, 2] - rx0, warp_m[1, 2] - ry0], float)
                shift = shift + rest
                if np.all(np.abs(rest) < 1e-3):
                    break
        spread = _split_spread(last, patch_N, rx0, ry0, rest, criteria, ecc_mask)
    if np.any(np.abs(shift - shift_ncc) > max_disagreement_px) or not np.all(np.isfinite(shift)):
        return _no(f"{method} refinement disagrees with the correlation peak", center, quality=quality,
                   texture=texture, distinctness=distinct, footprint=corners_N)
    if not quality >= min_quality:
        return _no(f"low quality ({quality:.2f} < {min_quality})", center, quality=quality, texture=texture,
                   distinctness=distinct, footprint=corners_N)
    return Registration(True, None, np.asarray(center, float), center + shift, shift, float(quality), texture,
                        float(distinct), corners_N, spread_px=spread)


def _surface_maps(model: KinematicModel, R, depth_N, box, S, plane_m: float, on: np.ndarray):
    """Per pixel of the navigation patch ``box`` (x0, y0, x1, y1), where its surface point appears in the
    inspection image scaled by ``S`` (3, 3): remap coordinates (mx, my), float32 (h, w) each, -1 where the point is
    not in front of the inspection camera.

    A pixel on the surface (``on`` (h, w): its depth near the window plane's ``plane_m``, :func:`_on_plane`, the
    pixels the match keeps) is placed at its own depth, every other one on the plane (as the homography places it). The window's
    plane alone is not the surface: whatever stands off it (a car's door handle 2 cm proud, its wheel rims and
    mirror; a trunk's curve) is seen from the two cameras' centres, 13 cm apart on the simulation rig, with a
    parallax of ``f_nav * baseline * (1/z - 1/z_plane)`` navigation pixels, 0.065 px for the handle at 2.8 m
    (2 inspection px). Warped through the plane, such a feature lands that far from where the navigation frame
    shows it, and when it is the strongest texture in the footprint (a handle on a plain door) the match follows
    it: on the car (scene seed 1) the two captures with a handle in view were 0.073 and 0.098 nav px low through
    the plane, 0.038 and 0.051 through the depth. Through the depth each pixel is where the cameras see it.
    """
    x0, y0, x1, y1 = box
    d = np.asarray(depth_N[y0:y1, x0:x1], np.float64)
    z = np.where(on, d, plane_m)
    vv, uu = np.mgrid[y0:y1, x0:x1].astype(np.float64)
    p_N = model.K_nav.backproject(np.column_stack([uu.ravel(), vv.ravel()]), z.ravel())
    p_I = model.I_T_N(R).apply(p_N)
    uv = np.full((len(p_I), 2), -1.0)
    front = p_I[:, 2] > 1e-6
    if front.any():
        uv[front] = model.K_ins.project(p_I[front])
    mx = S[0, 0] * uv[:, 0] + S[0, 2]
    my = S[1, 1] * uv[:, 1] + S[1, 2]
    mx[~front] = my[~front] = -1.0
    shape = d.shape
    return mx.reshape(shape).astype(np.float32), my.reshape(shape).astype(np.float32)


def _split_spread(template, patch_N, rx0: int, ry0: int, shift, criteria, ecc_mask) -> float:
    """How far apart the two halves of the template register (left against right, top against bottom), each
    by ECC from the whole template's answer: the RMS over both splits of half their distance, navigation pixels
    (NaN where a half cannot be registered). See ``Registration.spread_px``."""
    d2 = []
    for axis in (1, 0):
        n = template.shape[axis]
        if n < 2 * SPLIT_MIN_SIDE_PX:
            return float("nan")
        est = []
        for a, b in ((0, n // 2), (n // 2, n)):
            part = template[:, a:b] if axis == 1 else template[a:b, :]
            ox, oy = (a, 0) if axis == 1 else (0, a)
            m = np.array([[1, 0, rx0 + ox + shift[0]], [0, 1, ry0 + oy + shift[1]]], np.float32)
            try:
                _, m = cv2.findTransformECC(np.ascontiguousarray(part), patch_N, m, cv2.MOTION_TRANSLATION,
                                            criteria, ecc_mask, 1)
            except cv2.error:
                return float("nan")
            est.append(np.array([m[0, 2] - rx0 - ox, m[1, 2] - ry0 - oy], float))
        d2.append(float(np.sum((est[0] - est[1]) ** 2)) / 4.0)
    return float(np.sqrt(np.mean(d2)))


def _on_plane(depth_m: np.ndarray, plane_m: float, plane_tol: float) -> np.ndarray:
    """Navigation pixels (bool, the shape of ``depth_m``) whose depth is valid and within ``plane_tol`` of the
    window plane's ``plane_m``."""
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth_m) & (depth_m > 0) & (np.abs(depth_m - plane_m) <= plane_tol * plane_m)


def _plane_depth(model: KinematicModel, G_R_Gt, depth_I_m: float) -> float:
    """z_N of the window point on the inspection axis at range ``depth_I_m`` (the homography's plane)."""
    pp_I = np.array([[model.K_ins.cx, model.K_ins.cy]])
    o_N, d_N = model.ins_rays_in_N(pp_I, G_R_Gt)
    return float((o_N + depth_I_m * d_N[0])[2])


def _parabola(f3: np.ndarray) -> float:
    """Sub-pixel offset (-0.5..0.5) of the vertex of the parabola through three samples around a maximum."""
    den = float(f3[0] - 2 * f3[1] + f3[2])
    return 0.0 if den >= 0 else float(np.clip(0.5 * (f3[0] - f3[2]) / den, -0.5, 0.5))


def _jacobian(H: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """The 2x2 Jacobian of the homography H at pixel uv (2,)."""
    p = H @ np.array([uv[0], uv[1], 1.0])
    return (H[:2, :2] * p[2] - np.outer(p[:2], H[2, :2])) / p[2] ** 2


def angular_error_from_registration(reg: Registration, window_center_uv, K_nav: Intrinsics) -> float:
    """The paper's angular error (radians) between the measured footprint centre and the window centre.

    Args:
        reg: a registration; NaN is returned when it gave no measurement.
        window_center_uv: (2,) navigation pixels, the centre of the window the gimbal was pointed at.
        K_nav: the navigation intrinsics.
    """
    if not isinstance(reg, Registration):
        raise InputError(f"reg: expected a Registration, got {type(reg).__name__}")
    c = np.asarray(window_center_uv, dtype=float)
    if c.shape != (2,) or not np.all(np.isfinite(c)):
        raise InputError(f"window_center_uv: expected a finite pixel of shape (2,), got {window_center_uv!r}")
    if not reg.ok:
        return float("nan")
    return float(angular_error_rad(reg.measured_center_uv, c, K_nav))
