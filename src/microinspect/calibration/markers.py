"""Find the calibration target in an image: an ArUco marker or a ChArUco board, as a :class:`MarkerObservation`.

Detection runs on the raw image; the corners found are then undistorted
(:func:`microinspect.perception.distortion.undistort_points`) so that every observation is in undistorted pixels
of the camera matrix, the space the kinematic model and the PnP solvers work in.

* :class:`MarkerTarget`: ``cv2.aruco.ArucoDetector`` with subpixel corner refinement; only the configured id is
  kept. Corner ids 0..3 are OpenCV's corner order (top-left, top-right, bottom-right, bottom-left of the printed
  marker), which is the order ``SOLVEPNP_IPPE_SQUARE`` expects for the object points of
  :meth:`MarkerTarget.corner_points`. A small marker (under :data:`SMALL_MARKER_PX` across: the navigation
  camera sees the 0.185 m marker at 2-3 m as 11-17 px) is looked for at twice the resolution too, and its corners
  are refined by fitting the printed pattern to the grey levels (:func:`refine_marker_corners`): OpenCV's corner
  refinement is off by up to 1.5 px at that size, the fit by a few hundredths on rendered images.
* :class:`CharucoTarget`: ``cv2.aruco.CharucoDetector``; the chessboard corners with their ids (at least
  :data:`MIN_CHARUCO_CORNERS`), which may be any subset of the board: the inspection camera often sees only part
  of it. Each corner is refined again with a window that fits between it and the nearest marker.

Not finding the target is a normal outcome (``None``), never an error.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.ndimage import map_coordinates
from scipy.optimize import least_squares

from microinspect.calibration.samples import MarkerObservation
from microinspect.calibration.targets import CharucoTarget, MarkerTarget, Target, aruco_dictionary
from microinspect.errors import InputError
from microinspect.geometry.camera import Intrinsics
from microinspect.perception.distortion import undistort_points

#: Fewest ChArUco corners accepted: four points fix a plane's pose (PnP needs at least four).
MIN_CHARUCO_CORNERS = 4

#: Markers with a side below this many pixels get the photometric corner refinement (see :func:`refine_marker_corners`);
#: above it OpenCV's subpixel refinement is already within about 0.2 px.
SMALL_MARKER_PX = 64.0

#: The photometric fit is trusted only when its RMS residual is at most this share of the black/white contrast
#: (see docs/calibration.md for when that holds: renders and crisp prints, not every real photograph).
MAX_FIT_RESIDUAL = 0.12


def _detector_parameters() -> cv2.aruco.DetectorParameters:
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    p.cornerRefinementMaxIterations = 50
    p.cornerRefinementMinAccuracy = 0.01
    # The navigation camera sees a 0.185 m marker at 3 m as about 11 pixels: let small candidates through
    # (the default perimeter floor, 3% of the image's larger side, is about 19 px on 640 px).
    p.minMarkerPerimeterRate = 0.01
    # With the default (3 px) a marker whose white quiet zone runs off the image is often lost: the sheet's own
    # outline is the candidate that touches the border, and the marker nested in it goes down with it. Markers
    # with a corner at the border are dropped afterwards instead (_BORDER_PX).
    p.minDistanceToBorder = 0
    return p


def as_grey(image: np.ndarray, name: str = "image") -> np.ndarray:
    """A uint8 grey image from grey (H, W) or colour (H, W, 3|4) uint8 input (BGR/BGRA as OpenCV loads)."""
    a = np.asarray(image)
    if a.dtype != np.uint8:
        raise InputError(f"{name}: expected a uint8 image, got dtype {a.dtype}; convert 16-bit images to 8 bits")
    if a.ndim == 2:
        return a
    if a.ndim == 3 and a.shape[2] == 1:
        return a[:, :, 0]
    if a.ndim == 3 and a.shape[2] == 3:
        return cv2.cvtColor(a, cv2.COLOR_BGR2GRAY)
    if a.ndim == 3 and a.shape[2] == 4:
        return cv2.cvtColor(a, cv2.COLOR_BGRA2GRAY)
    raise InputError(f"{name}: expected an image of shape (H, W) or (H, W, 3), got {a.shape}")


#: A single marker with a corner closer than this to the image border is not trusted (the corner may be cut).
_BORDER_PX = 2.0


def _find_marker(grey: np.ndarray, target: MarkerTarget, upscale: int):
    """The marker's corners (4, 2) in ``grey``'s pixels, detected at ``upscale`` times its resolution, or None."""
    img = grey if upscale == 1 else cv2.resize(grey, None, fx=upscale, fy=upscale, interpolation=cv2.INTER_CUBIC)
    detector = cv2.aruco.ArucoDetector(aruco_dictionary(target.dictionary), _detector_parameters())
    corners, ids, _ = detector.detectMarkers(img)
    if ids is None or len(corners) == 0:
        return None
    hits = [(c.reshape(4, 2).astype(float) + 0.5) / upscale - 0.5
            for c, i in zip(corners, ids.ravel()) if int(i) == target.marker_id]
    h, w = grey.shape
    hits = [c for c in hits if np.all((c >= _BORDER_PX) & (c <= np.array([w, h]) - 1 - _BORDER_PX))]
    if not hits:
        return None
    # The same id twice (a reflection, a second print) is ambiguous; the largest is the one held up to the rig.
    return max(hits, key=lambda c: abs(cv2.contourArea(c.astype(np.float32))))


def _detect_marker(grey: np.ndarray, target: MarkerTarget, K: Intrinsics):
    """The marker's corners in undistorted pixels (4, 2), ids (4,) and object points (4, 3), or None."""
    uv = _find_marker(grey, target, 1)
    small = uv is None or _side_px(uv) < SMALL_MARKER_PX
    if small and max(grey.shape) <= 2048:
        # A marker of about ten pixels (the navigation camera at 3 m) is often missed at its own scale, and its
        # corners come out up to 1.5 px off; at twice the resolution the contour finder does better on both.
        uv2 = _find_marker(grey, target, 2)
        uv = uv2 if uv2 is not None else uv
    if uv is None:
        return None
    side_px = _side_px(uv)
    refined = refine_marker_corners(grey, uv, target, K) if side_px < SMALL_MARKER_PX else None
    uv_und = refined if refined is not None else _undistort(uv, K)
    ids = np.arange(4)
    return uv_und, ids, target.object_points(ids)


def _side_px(uv: np.ndarray) -> float:
    return float(np.mean(np.linalg.norm(uv - np.roll(uv, -1, axis=0), axis=1)))


def _undistort(uv_raw: np.ndarray, K: Intrinsics) -> np.ndarray:
    return undistort_points(uv_raw, K) if K.has_distortion else np.asarray(uv_raw, dtype=float)


def _homography_4pt(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The homography (3, 3) taking four points ``src`` (4, 2) to ``dst`` (4, 2), in double precision."""
    A = np.zeros((8, 8))
    b = np.zeros(8)
    for k, ((x, y), (u, v)) in enumerate(zip(src, dst)):
        A[2 * k] = [x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y]
        A[2 * k + 1] = [0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y]
        b[2 * k], b[2 * k + 1] = u, v
    return np.append(np.linalg.solve(A, b), 1.0).reshape(3, 3)


def refine_marker_corners(grey: np.ndarray, uv0_raw: np.ndarray, target: MarkerTarget, K: Intrinsics | None = None,
                          *, supersample: int | None = None, max_shift_px: float = 2.0,
                          max_residual: float = MAX_FIT_RESIDUAL, stats: dict | None = None) -> np.ndarray | None:
    """Refine a small marker's four corners by fitting its known printed pattern to the image.

    OpenCV's corner refinement looks at a window around each corner; on a marker of about ten pixels that window
    spans the marker's bits and the corners come out biased by up to a pixel. Here the whole marker is modelled
    instead: the printed pattern (border, bits and a ring of the white quiet zone) warped by the homography of
    the four corners, area-sampled and blurred by a Gaussian, with black and white levels (each allowed a linear
    gradient across the marker, for uneven light) solved linearly. The eight corner coordinates and the blur are
    fitted by least squares to the grey levels; a fit that explains them poorly is not used. With a lens
    distortion the model lives in undistorted pixels (the raw samples are undistorted first), where a plane
    maps by a homography exactly.

    Args:
        grey: (H, W) uint8 raw image.
        uv0_raw: (4, 2) initial corners (OpenCV's order), raw pixels of ``grey``.
        target: the marker (its dictionary and id give the pattern).
        K: the camera, for its distortion; None for an undistorted image.
        supersample: samples per pixel per axis in the model (default: 4 for cells under 2 px, fewer for
            larger cells, whose edges cover more pixels).
        max_shift_px: a refinement that moves a corner further than this is not trusted.
        max_residual: a fit whose RMS residual exceeds this share of the black/white contrast is not trusted.
        stats: when given, filled with ``residual_ratio`` (RMS residual / contrast), ``contrast`` (grey levels) and
            ``shift_px`` (the largest corner move) of the fit, whether or not it was trusted.

    Returns:
        (4, 2) refined corners in undistorted pixels, or None when the fit fails or wanders (keep the detector's
        corners then).
    """
    d = aruco_dictionary(target.dictionary)
    cells = d.markerSize + 2
    uv_raw = np.asarray(uv0_raw, dtype=float).reshape(4, 2)
    lens = K is not None and K.has_distortion
    uv0 = undistort_points(uv_raw, K) if lens else uv_raw
    cell = float(np.mean(np.linalg.norm(uv0 - np.roll(uv0, -1, axis=0), axis=1))) / cells
    S = int(supersample) if supersample is not None else int(np.clip(np.ceil(7.0 / max(cell, 1e-3)), 2, 4))
    # Printed pattern with a two-cell white quiet zone, k pixels per cell so that a printed pixel is no larger
    # than a model sample (bilinear lookups then move smoothly with the corners).
    k = max(2, int(np.ceil(S * cell)))
    quiet = 2
    bits = cv2.aruco.generateImageMarker(d, target.marker_id, cells, 1).astype(float) / 255.0
    pattern = np.kron(np.pad(bits, quiet, constant_values=1.0), np.ones((k, k)))
    lo, hi = quiet * k - 0.5, (quiet + cells) * k - 0.5
    outline = np.array([[lo, lo], [hi, lo], [hi, hi], [lo, hi]])
    # Fit over the marker and the first 0.75 cell of its quiet zone: a real print has at least that much white,
    # and the background beyond it is unknown.
    ring = 0.75
    pad = int(np.ceil((ring + 0.5) * cell + 3))
    x0 = max(int(np.floor(uv_raw[:, 0].min())) - pad, 0)
    x1 = min(int(np.ceil(uv_raw[:, 0].max())) + pad + 1, grey.shape[1])
    y0 = max(int(np.floor(uv_raw[:, 1].min())) - pad, 0)
    y1 = min(int(np.ceil(uv_raw[:, 1].max())) + pad + 1, grey.shape[0])
    crop = grey[y0:y1, x0:x1].astype(float)
    h, w = crop.shape
    if h < 4 or w < 4:
        return None
    fu = x0 + (np.arange(w * S) + 0.5) / S - 0.5
    fv = y0 + (np.arange(h * S) + 0.5) / S - 0.5
    FU, FV = np.meshgrid(fu, fv)
    fine = np.column_stack([FU.ravel(), FV.ravel()])
    if lens:
        fine = undistort_points(fine, K)
    samples = np.vstack([fine.T, np.ones(len(fine))])
    try:
        H0_inv = np.linalg.inv(_homography_4pt(outline, uv0))
    except np.linalg.LinAlgError:
        return None
    cu, cv_ = np.meshgrid(np.arange(x0, x1, dtype=float), np.arange(y0, y1, dtype=float))
    centres = np.column_stack([cu.ravel(), cv_.ravel()])
    if lens:
        centres = undistort_points(centres, K)
    q = H0_inv @ np.vstack([centres.T, np.ones(len(centres))])
    q = q[:2] / q[2]
    lo_m, hi_m = lo - ring * k, hi + ring * k
    mask = ((q[0] >= lo_m) & (q[0] <= hi_m) & (q[1] >= lo_m) & (q[1] <= hi_m)).reshape(h, w)
    # The mask is fixed from the initial corners (least squares needs a residual of constant length); the
    # modelled white zone (two cells) is wider than the mask, so sub-pixel corner moves stay inside the model.
    observed = crop[mask]
    if observed.size < 16 or np.ptp(observed) < 10:
        return None
    # Black and white levels may each vary linearly across the marker (uneven light): six linear unknowns,
    # solved in closed form inside every residual evaluation.
    du = ((cu - cu.mean()) / max(w, 1))[mask]
    dv = ((cv_ - cv_.mean()) / max(h, 1))[mask]

    def levels_fit(x):
        uv = uv0 + x[:8].reshape(4, 2)
        H_inv = np.linalg.inv(_homography_4pt(outline, uv))
        p = H_inv @ samples
        p = p[:2] / p[2]
        vals = map_coordinates(pattern, [p[1], p[0]], order=1, mode="nearest")
        cover = vals.reshape(h, S, w, S).mean(axis=(1, 3))
        cover = cv2.GaussianBlur(cover, (0, 0), float(np.clip(np.exp(x[8]), 0.1, 4.0)))
        P = cover[mask]
        A = np.column_stack([1.0 - P, P, (1.0 - P) * du, (1.0 - P) * dv, P * du, P * dv])
        coef, *_ = np.linalg.lstsq(A, observed, rcond=None)
        return A @ coef - observed, coef

    def residuals(x):
        try:
            return levels_fit(x)[0]
        except np.linalg.LinAlgError:
            return np.full(observed.size, 1e3)

    x_init = np.zeros(9)
    x_init[8] = np.log(0.6)
    try:
        fit = least_squares(residuals, x_init, method="lm", diff_step=0.01,
                            x_scale=np.full(9, 0.3), xtol=1e-5, ftol=1e-6, max_nfev=300)
    except (ValueError, np.linalg.LinAlgError):
        return None
    shift = fit.x[:8].reshape(4, 2)
    try:
        res, coef = levels_fit(fit.x)
    except np.linalg.LinAlgError:
        return None
    contrast = abs(coef[1] - coef[0])
    ratio = float(np.sqrt(np.mean(res**2)) / max(contrast, 1e-9))
    if stats is not None:
        stats.update(residual_ratio=ratio, contrast=float(contrast),
                     shift_px=float(np.max(np.linalg.norm(shift, axis=1))))
    if not fit.success or np.any(np.linalg.norm(shift, axis=1) > max_shift_px):
        return None
    # A fit that explains the grey levels poorly (a print without a quiet zone, glare, a partly hidden marker)
    # is not trusted over the detector's corners.
    if contrast < 10 or ratio > max_residual:
        return None
    return uv0 + shift


def _find_charuco(grey: np.ndarray, target: CharucoTarget, upscale: int):
    img = grey if upscale == 1 else cv2.resize(grey, None, fx=upscale, fy=upscale, interpolation=cv2.INTER_CUBIC)
    params = cv2.aruco.CharucoParameters()
    params.tryRefineMarkers = True
    detector = cv2.aruco.CharucoDetector(target.board(), params, _detector_parameters())
    corners, ids, _, _ = detector.detectBoard(img)
    if ids is None or corners is None or len(ids) == 0:
        return None
    return (corners.reshape(-1, 2).astype(float) + 0.5) / upscale - 0.5, ids.ravel().astype(int)


def _detect_charuco(grey: np.ndarray, target: CharucoTarget, K: Intrinsics):
    """The board's chessboard corners in undistorted pixels (M, 2), their ids (M,) and object points, or None."""
    found = _find_charuco(grey, target, 1)
    if (found is None or len(found[1]) < MIN_CHARUCO_CORNERS) and max(grey.shape) <= 2048:
        # Small markers (a board across the room in a wide navigation view) are found more often at twice the
        # resolution; keep whichever scale gave more corners.
        again = _find_charuco(grey, target, 2)
        if again is not None and (found is None or len(again[1]) > len(found[1])):
            found = again
    if found is None or len(found[1]) < MIN_CHARUCO_CORNERS:
        return None
    uv, ids = found
    uv = _refine_chessboard_corners(grey, uv, ids, target)
    return _undistort(uv, K), ids, target.object_points(ids)


def _refine_chessboard_corners(grey: np.ndarray, uv: np.ndarray, ids: np.ndarray, target: CharucoTarget):
    """Re-run the subpixel corner search on each chessboard corner with a window that fits the board.

    The window must stay inside the white margin between the corner and the nearest marker (a quarter of
    square minus marker on each side). CharucoDetector's fixed window reaches into the markers when the squares
    are small (a board across the room in the navigation camera) and biases the corners by up to half a pixel;
    on a large board a wider window averages more noise away.
    """
    obj = target.object_points(ids)[:, :2]
    d_px = np.linalg.norm(uv[:, None] - uv[None], axis=2)
    d_m = np.linalg.norm(obj[:, None] - obj[None], axis=2)
    np.fill_diagonal(d_m, np.inf)
    margin_m = (target.square_m - target.marker_m) / 2.0
    out = uv.copy()
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-3)
    for k in range(len(ids)):
        # Local scale (pixels per metre) from the nearest detected neighbour on the board.
        px_per_m = d_px[k][np.argmin(d_m[k])] / d_m[k].min()
        win = int(np.clip(round(margin_m * px_per_m), 2, 12))
        pt = uv[k:k + 1].astype(np.float32).reshape(1, 1, 2)
        if not (win <= pt[0, 0, 0] < grey.shape[1] - win and win <= pt[0, 0, 1] < grey.shape[0] - win):
            continue
        refined = cv2.cornerSubPix(grey, pt, (win, win), (-1, -1), criteria).reshape(2)
        if np.linalg.norm(refined - uv[k]) < 0.5 * win:  # a corner that runs off is kept where it was
            out[k] = refined
    return out


def detect(image: np.ndarray, target: Target, K: Intrinsics) -> MarkerObservation | None:
    """Detect ``target`` in ``image`` and return its corners in undistorted pixels, or None when not found.

    Args:
        image: (H, W) grey or (H, W, 3) BGR uint8, the raw image of camera ``K``.
        target: a :class:`MarkerTarget` or :class:`CharucoTarget`.
        K: the camera's intrinsics; its distortion is removed from the detected corners.

    Returns:
        A :class:`MarkerObservation` (image points (M, 2) in undistorted pixels, object points (M, 3) in the
        target frame, corner ids (M,)), or None when the marker id or enough board corners are not visible.
    """
    if not isinstance(K, Intrinsics):
        raise InputError(f"K: expected Intrinsics, got {type(K).__name__}")
    grey = as_grey(image)
    if isinstance(target, MarkerTarget):
        found = _detect_marker(grey, target, K)
    elif isinstance(target, CharucoTarget):
        found = _detect_charuco(grey, target, K)
    else:
        raise InputError(f"target: expected MarkerTarget or CharucoTarget, got {type(target).__name__}")
    if found is None:
        return None
    uv, ids, obj = found
    return MarkerObservation(image_points=uv, object_points=obj, corner_ids=ids)
