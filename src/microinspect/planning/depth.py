"""Robust per-window depth from the navigation camera's depth image.

The gimbal setpoint of a window needs one depth ``d`` along N's optical axis at the window centre (paper, Eqs. 1-2).
The original implementation took the mean of a 5x5 patch at the centre, dropping NaN but not inf, so one bad pixel
moved the gimbal. Here the depth is the median over the window's *valid* pixels: finite, > 0 and inside the
sensor's range. Pixels on the surface mask come first (the window's corners may see the background); without
any, every valid pixel of the window is used; without those, there is no depth and a reason says why. No depth is
a normal event, never an exception.

Boxes follow :class:`microinspect.planning.partition.Window`: ``(x0, y0, x1, y1)`` half-open in navigation pixels,
pixel ``i`` spanning ``[i, i + 1)``. A box may be fractional (a window shifted by the tracker's (du, dv)): the
pixels used are those whose centres lie inside it, i.e. columns ``ceil(x0 - 0.5) .. ceil(x1 - 0.5) - 1``, which
for an integer box is exactly ``x0 .. x1 - 1``. Parts of the box outside the image are ignored.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from microinspect.errors import InputError

__all__ = ["DEFAULT_DEPTH_RANGE_M", "WindowDepth", "WindowDepths", "window_depth", "window_depths"]

#: The simulated navigation camera's depth range (metres); the ZED 2 on the real rig reads 0.3-10 m.
DEFAULT_DEPTH_RANGE_M = (0.2, 19.0)

REASON_OUTSIDE = "window outside the image"
REASON_NO_PIXEL = "window holds no pixel centre"
REASON_NO_DEPTH = "no valid depth in window"
NOTE_FALLBACK = "no valid depth on the mask in window; used every valid pixel of the window"


@dataclass(frozen=True)
class WindowDepth:
    """The depth of one window.

    Attributes:
        depth_m: median depth along N's optical axis (metres), or None when there is none.
        source: ``"mask"`` (mask pixels of the window), ``"window"`` (all valid pixels of the window: no mask was
            given, or the mask had no valid depth there) or None.
        valid_pixels: how many pixels the median was taken over.
        reason: why there is no depth (``"window outside the image"``, ``"window holds no pixel centre"``,
            ``"no valid depth in window ..."``), or a
            note when a given mask had to be abandoned for the whole window; None otherwise.
    """

    depth_m: float | None
    source: str | None
    valid_pixels: int
    reason: str | None = None

    @property
    def ok(self) -> bool:
        return self.depth_m is not None


@dataclass(frozen=True)
class WindowDepths:
    """Depths of N windows (the vectorised result of :func:`window_depths`).

    Attributes:
        depth_m: (N,) median depths in metres, NaN where there is none.
        source: (N,) object array of ``"mask"``, ``"window"`` or None.
        valid_pixels: (N,) int, pixels the median was taken over.
        reasons: N entries, None or a reason as in :class:`WindowDepth`.
    """

    depth_m: np.ndarray
    source: np.ndarray
    valid_pixels: np.ndarray
    reasons: tuple[str | None, ...]

    def __len__(self) -> int:
        return len(self.depth_m)

    def __getitem__(self, i: int) -> WindowDepth:
        d = float(self.depth_m[i])
        return WindowDepth(None if math.isnan(d) else d, self.source[i], int(self.valid_pixels[i]), self.reasons[i])

    @property
    def ok(self) -> np.ndarray:
        """(N,) bool: the window has a depth."""
        return np.isfinite(self.depth_m)


def _check_range(depth_range_m) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in depth_range_m)
    except (TypeError, ValueError):
        raise InputError(f"depth_range_m: expected (min_m, max_m), got {depth_range_m!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo < hi):
        raise InputError(f"depth_range_m: expected finite 0 <= min < max metres, got {depth_range_m!r}")
    return lo, hi


def _check_inputs(depth_m, boxes, mask) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    D = np.asarray(depth_m)
    if D.ndim != 2:
        raise InputError(f"depth_m: expected a 2D depth image (H, W) in metres, got shape {D.shape}")
    if not (np.issubdtype(D.dtype, np.floating) or np.issubdtype(D.dtype, np.integer)):
        raise InputError(f"depth_m: expected a numeric depth image in metres, got dtype {D.dtype}")
    B = np.asarray(boxes, dtype=float)
    if B.ndim == 1 and B.shape == (4,):
        B = B[None, :]
    if B.ndim != 2 or B.shape[1] != 4:
        raise InputError(f"boxes: expected shape (N, 4) of (x0, y0, x1, y1) in pixels, got {np.shape(boxes)}")
    if not np.all(np.isfinite(B)):
        raise InputError("boxes: contain NaN or inf; a window needs finite corners")
    if np.any(B[:, 2] <= B[:, 0]) or np.any(B[:, 3] <= B[:, 1]):
        raise InputError("boxes: expected x1 > x0 and y1 > y0 (half-open boxes (x0, y0, x1, y1))")
    M = None
    if mask is not None:
        M = np.asarray(mask)
        if M.shape != D.shape:
            raise InputError(f"mask: expected the depth image's shape {D.shape}, got {M.shape}")
        if M.dtype != bool:
            bad = (M != 0) & (M != 1)
            if np.any(bad):
                raise InputError(f"mask: expected boolean or 0/1 values, found {np.unique(M[bad])[:5].tolist()}")
            M = M == 1
    return D, B, M


def _masked_median(values: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row-wise median of ``values`` (N, P) over the entries where ``keep`` (N, P); NaN for an empty row.

    Sorting with the dropped entries set to +inf puts the kept ones first, so the median is read at the
    positions ``(k - 1) // 2`` and ``k // 2`` of each row (k kept entries): no Python loop, no warnings.
    """
    k = keep.sum(axis=1)
    s = np.sort(np.where(keep, values, np.inf), axis=1)
    rows = np.arange(len(s))
    lo = s[rows, np.where(k > 0, (k - 1) // 2, 0)]
    hi = s[rows, np.where(k > 0, k // 2, 0)]
    med = np.where(k > 0, 0.5 * (lo + hi), np.nan)
    return med, k


def window_depths(depth_m, boxes, mask=None, depth_range_m=DEFAULT_DEPTH_RANGE_M) -> WindowDepths:
    """Robust depths of N windows at once.

    Args:
        depth_m: (H, W) depth image of the navigation camera, metres along its optical axis; NaN, inf, 0 and
            out-of-range values are ignored.
        boxes: (N, 4) or (4,) boxes ``(x0, y0, x1, y1)`` in navigation pixels (module docstring), possibly
            fractional or partly outside the image.
        mask: optional (H, W) boolean or 0/1 surface mask; its valid pixels in a window are preferred.
        depth_range_m: (min, max) valid depth in metres, inclusive.

    Returns:
        :class:`WindowDepths`; index it for one :class:`WindowDepth`.

    Raises:
        InputError: on a malformed depth image, box array, mask or range (never for missing depth).

    >>> d = np.full((4, 6), 2.0); d[1, 1] = np.inf; d[2, 2] = 0.0
    >>> r = window_depths(d, [[0, 0, 3, 3], [10, 10, 12, 12]])
    >>> r[0].depth_m, r[0].valid_pixels, r[1].reason
    (2.0, 7, 'window outside the image')
    """
    lo_m, hi_m = _check_range(depth_range_m)
    D, B, M = _check_inputs(depth_m, boxes, mask)
    H, W = D.shape
    n = len(B)
    # Pixel index ranges whose centres (i + 0.5 in edge coordinates) lie in [x0, x1): i in [ceil(x0 - .5), ceil(x1 - .5)).
    ia = np.ceil(B[:, :2] - 0.5).astype(np.int64)  # (N, 2): first column, first row
    ib = np.ceil(B[:, 2:] - 0.5).astype(np.int64)  # (N, 2): one past the last column, row
    spans = np.maximum(ib - ia, 0)
    if n == 0:
        empty = np.zeros(0)
        return WindowDepths(empty, np.zeros(0, dtype=object), np.zeros(0, dtype=np.int64), ())
    pw, ph = int(spans[:, 0].max()), int(spans[:, 1].max())

    # Gather every window as a (ph, pw) patch of indices; cells past the box or the image are dropped.
    cols = ia[:, 0:1] + np.arange(max(pw, 1))  # (N, pw)
    rows = ia[:, 1:2] + np.arange(max(ph, 1))  # (N, ph)
    in_box_c = (cols < ib[:, 0:1]) & (cols >= 0) & (cols < W)
    in_box_r = (rows < ib[:, 1:2]) & (rows >= 0) & (rows < H)
    inside = in_box_r[:, :, None] & in_box_c[:, None, :]  # (N, ph, pw)
    rr = np.clip(rows, 0, H - 1)[:, :, None]
    cc = np.clip(cols, 0, W - 1)[:, None, :]
    vals = D[rr, cc].astype(float)
    with np.errstate(invalid="ignore"):
        valid = inside & np.isfinite(vals) & (vals > 0) & (vals >= lo_m) & (vals <= hi_m)
    vals = vals.reshape(n, -1)
    valid = valid.reshape(n, -1)

    med_win, k_win = _masked_median(vals, valid)
    depth = med_win
    k = k_win
    source = np.where(k_win > 0, "window", None).astype(object)
    if M is not None:
        on_mask = valid & M[rr, cc].reshape(n, -1)
        med_mask, k_mask = _masked_median(vals, on_mask)
        use_mask = k_mask > 0
        depth = np.where(use_mask, med_mask, med_win)
        k = np.where(use_mask, k_mask, k_win)
        source[use_mask] = "mask"

    n_inside = inside.reshape(n, -1).sum(axis=1)
    outside = (B[:, 2] <= 0) | (B[:, 0] >= W) | (B[:, 3] <= 0) | (B[:, 1] >= H)
    reasons: list[str | None] = []
    for i in range(n):
        if outside[i]:
            reasons.append(REASON_OUTSIDE)
        elif n_inside[i] == 0:
            reasons.append(REASON_NO_PIXEL)
        elif k_win[i] == 0:
            reasons.append(f"{REASON_NO_DEPTH} (none of its {n_inside[i]} pixels is finite and within "
                           f"{lo_m:g}-{hi_m:g} m)")
        elif M is not None and source[i] == "window":
            reasons.append(NOTE_FALLBACK)
        else:
            reasons.append(None)
    return WindowDepths(depth.astype(float), source, k.astype(np.int64), tuple(reasons))


def window_depth(depth_m, box, mask=None, depth_range_m=DEFAULT_DEPTH_RANGE_M) -> WindowDepth:
    """Robust depth of one window ``box = (x0, y0, x1, y1)``: :func:`window_depths` for a single box.

    >>> d = np.full((5, 5), 3.0); d[2, 2] = np.nan; d[0, 0] = 250.0
    >>> window_depth(d, (0, 0, 5, 5))
    WindowDepth(depth_m=3.0, source='window', valid_pixels=23, reason=None)
    """
    box = np.asarray(box, dtype=float)
    if box.shape != (4,):
        raise InputError(f"box: expected (x0, y0, x1, y1), got shape {box.shape}")
    return window_depths(depth_m, box[None, :], mask, depth_range_m)[0]
