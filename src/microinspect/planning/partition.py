"""Partitioning a segmented surface in the navigation image into inspection windows (paper, Algorithm 1).

A window is the inspection camera's footprint projected into the navigation image (:func:`window_size`). Three
partitioners share one signature ``(mask, size, overlap, occupancy) -> list[Window]``:

* :func:`partition_reference`: Algorithm 1 exactly as printed, in plain Python loops. It is the reference.
* :func:`partition_fast`: the same windows in the same order, counted with a summed-area table.
* :func:`partition_complete`: a coverage-complete variant (the pipeline's default). Algorithm 1 anchors its grid
  at the mask's first pixel, so the last column and row overhang the far edge, often fail the occupancy test and
  leave a strip of surface that no window covers. This variant fits the grid to the surface and adds a coverage
  rule so that every mask pixel lies in an accepted window (see its docstring).

Boxes are half-open integer pixel ranges ``[x0, x1) x [y0, y1)`` in the navigation image (pixel ``i`` spans
``[i, i + 1)``); they may extend past the image, where they count no mask pixels. A window's centre in OpenCV's
pixel-centre convention is ``((x0 + x1 - 1) / 2, (y0 + y1 - 1) / 2)``.

Rows are numbered in visit order: row 0 is the bottom grid row (Algorithm 1 sweeps bottom to top, each row left to
right).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from microinspect.errors import ConfigError, InputError
from microinspect.geometry._validate import as_points
from microinspect.geometry.camera import Intrinsics
from microinspect.geometry.metrics import angle_between
from microinspect.geometry.transforms import gimbal_rotation

__all__ = [
    "PartitionConfigError",
    "VISIT_ORDERS",
    "Window",
    "WindowSize",
    "gimbal_travel_rad",
    "mask_coverage",
    "partition_complete",
    "partition_fast",
    "partition_reference",
    "visit_order",
    "window_boxes",
    "window_centers_uv",
    "window_size",
]

VISIT_ORDERS = ("paper", "serpentine")


class PartitionConfigError(InputError, ConfigError):
    """The window size and overlap give a zero stride: the grid would never advance.

    Both an :class:`InputError` (a bad argument) and a :class:`ConfigError` (it comes from the configuration).
    """


@dataclass(frozen=True)
class WindowSize:
    """Size of one inspection window in navigation pixels (positive integers)."""

    width: int
    height: int

    def __post_init__(self):
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise InputError(
                    f"window size: {name} must be a positive integer number of pixels, got {v!r}; "
                    "use window_size(K_nav, K_ins) to derive it from the cameras"
                )
            object.__setattr__(self, name, int(v))

    @property
    def area(self) -> int:
        return self.width * self.height


def window_size(K_nav: Intrinsics, K_ins: Intrinsics) -> WindowSize:
    """The inspection image's footprint in the navigation image: ``floor(W_ins f_nav / f_ins)`` per axis.

    The paper's partition-size equation prints the navigation image size; the footprint of the inspection camera
    is its own image size scaled by the focal-length ratio (the original implementation does this).

    >>> nav, ins = Intrinsics.from_hfov(640, 480, 120.0), Intrinsics.from_hfov(1280, 720, 12.0)
    >>> window_size(nav, ins)
    WindowSize(width=38, height=21)

    Raises:
        InputError: when the footprint is smaller than one navigation pixel.
    """
    if not isinstance(K_nav, Intrinsics) or not isinstance(K_ins, Intrinsics):
        raise InputError(
            f"window_size: expected two Intrinsics (K_nav, K_ins), got {type(K_nav).__name__}, {type(K_ins).__name__}"
        )
    # A tiny epsilon so that a ratio that is an integer in exact arithmetic is not floored one pixel short.
    w = math.floor(K_ins.width * K_nav.fx / K_ins.fx + 1e-9)
    h = math.floor(K_ins.height * K_nav.fy / K_ins.fy + 1e-9)
    if w < 1 or h < 1:
        raise InputError(
            f"window_size: the inspection footprint is {K_ins.width * K_nav.fx / K_ins.fx:.3g} x "
            f"{K_ins.height * K_nav.fy / K_ins.fy:.3g} navigation pixels, under one pixel; "
            "check that K_nav and K_ins are not swapped"
        )
    return WindowSize(w, h)


@dataclass(frozen=True)
class Window:
    """One accepted inspection window.

    Attributes:
        x0, y0, x1, y1: half-open box ``[x0, x1) x [y0, y1)`` in navigation pixels; may extend past the image.
        occupancy: share of mask pixels in the window, ``count / (w * h)`` (the part outside the image counts
            as empty).
        row: grid row, 0 = the first visited (bottom) row.
        col: column within the row's grid, 0 = leftmost candidate. In Algorithm 1 every row shares one column
            grid; in :func:`partition_complete` each row has its own.
        rescued: accepted by :func:`partition_complete`'s coverage rule although below the occupancy threshold.
    """

    x0: int
    y0: int
    x1: int
    y1: int
    occupancy: float
    row: int
    col: int
    rescued: bool = False

    @property
    def box(self) -> tuple[int, int, int, int]:
        return (self.x0, self.y0, self.x1, self.y1)

    @property
    def width(self) -> int:
        return self.x1 - self.x0

    @property
    def height(self) -> int:
        return self.y1 - self.y0

    @property
    def center_uv(self) -> tuple[float, float]:
        """Centre (u, v) in OpenCV's pixel-centre convention (pixel (0, 0) is the centre of the top-left pixel)."""
        return ((self.x0 + self.x1 - 1) / 2.0, (self.y0 + self.y1 - 1) / 2.0)


def window_boxes(windows: Sequence[Window]) -> np.ndarray:
    """Boxes ``(x0, y0, x1, y1)`` of the windows, shape (N, 4), float (the input of ``window_depths``)."""
    return np.array([w.box for w in windows], dtype=float).reshape(-1, 4)


def window_centers_uv(windows: Sequence[Window]) -> np.ndarray:
    """Window centres in navigation pixels (pixel-centre convention), shape (N, 2)."""
    return np.array([w.center_uv for w in windows], dtype=float).reshape(-1, 2)


# validation -------------------------------------------------------------------------------------------------------


def _as_mask(mask) -> np.ndarray:
    """The mask as a C-contiguous bool array (H, W); only boolean or 0/1 values are accepted."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise InputError(f"mask: expected a 2D array (H, W), got shape {m.shape}")
    if m.dtype == bool:
        return np.ascontiguousarray(m)
    if not (np.issubdtype(m.dtype, np.integer) or np.issubdtype(m.dtype, np.floating)):
        raise InputError(f"mask: expected boolean or 0/1 values, got dtype {m.dtype}")
    bad = (m != 0) & (m != 1)  # NaN compares unequal to both, so it is caught too
    if np.any(bad):
        found = np.unique(m[bad])
        shown = ", ".join(f"{v:g}" for v in found[:5].tolist()) + (", ..." if len(found) > 5 else "")
        raise InputError(
            f"mask: expected boolean or 0/1 values, found {shown} ({int(bad.sum())} pixels); "
            "threshold it first, e.g. mask > 127 for an 8-bit image"
        )
    return m == 1


def _as_size(size) -> WindowSize:
    if isinstance(size, WindowSize):
        return size
    try:
        w, h = size
    except (TypeError, ValueError):
        raise InputError(f"window size: expected WindowSize or (width, height), got {size!r}") from None
    return WindowSize(w, h)


def _check_params(size, overlap, occupancy) -> tuple[WindowSize, float, float, int, int]:
    """Validate the configuration; returns (size, overlap, occupancy, sx, sy)."""
    ws = _as_size(size)
    try:
        o = float(overlap)
        tau = float(occupancy)
    except (TypeError, ValueError):
        raise InputError(f"overlap and occupancy must be numbers, got {overlap!r}, {occupancy!r}") from None
    if not 0.0 <= o < 1.0:
        raise InputError(f"overlap: expected 0 <= overlap < 1 (a share of the window), got {overlap!r}")
    if not 0.0 < tau <= 1.0:
        raise InputError(f"occupancy: expected 0 < occupancy <= 1 (a share of the window area), got {occupancy!r}")
    sx = math.floor(ws.width * (1.0 - o))
    sy = math.floor(ws.height * (1.0 - o))
    if sx < 1 or sy < 1:
        raise PartitionConfigError(
            f"partition: window {ws.width}x{ws.height} px with overlap {o:g} gives strides "
            f"sx = floor({ws.width} * (1 - {o:g})) = {sx}, sy = floor({ws.height} * (1 - {o:g})) = {sy}; "
            "a zero stride never advances. Lower the overlap (or use a larger window)"
        )
    return ws, o, tau, sx, sy


def _extents(M: np.ndarray) -> tuple[int, int, int, int] | None:
    """(xmin, xmax, ymin, ymax) of the mask pixels, inclusive; None for an empty mask."""
    rows = np.flatnonzero(M.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(M[rows[0]:rows[-1] + 1].any(axis=0))
    return int(cols[0]), int(cols[-1]), int(rows[0]), int(rows[-1])


# Algorithm 1 ------------------------------------------------------------------------------------------------------


def partition_reference(mask, size, overlap: float = 0.0, occupancy: float = 0.5) -> list[Window]:
    """Algorithm 1 exactly as printed, in plain Python loops (the reference for the other partitioners).

    Grid starts ``X0 = xmin:sx:xmax`` and ``Y0 = ymin:sy:ymax`` (inclusive, ``Y0`` reversed so the bottom row
    comes first), strides ``sx = floor(w (1 - o))``, ``sy = floor(h (1 - o))``; a window is accepted when its
    mask count (the box clipped to the image) reaches ``occupancy * w * h``.

    Args:
        mask: (H, W) boolean or 0/1 array, the segmented surface in the navigation image.
        size: window size, :class:`WindowSize` or (width, height) in pixels.
        overlap: o in [0, 1), share of the window shared with its neighbour.
        occupancy: tau in (0, 1], the least share of mask pixels for a window to be accepted.

    Returns:
        Accepted windows in Algorithm 1's order (rows bottom to top, each left to right). An empty mask gives [].

    Raises:
        InputError: on a bad mask, size, overlap or occupancy; :class:`PartitionConfigError` on a zero stride.
    """
    ws, _, tau, sx, sy = _check_params(size, overlap, occupancy)
    M = _as_mask(mask)
    ext = _extents(M)
    if ext is None:
        return []
    xmin, xmax, ymin, ymax = ext
    w, h = ws.width, ws.height
    A = w * h
    threshold = tau * A
    X0 = list(range(xmin, xmax + 1, sx))
    Y0 = list(range(ymin, ymax + 1, sy))[::-1]
    out: list[Window] = []
    for row, y0 in enumerate(Y0):
        y1 = y0 + h
        for col, x0 in enumerate(X0):
            x1 = x0 + w
            c = int(M[y0:y1, x0:x1].sum())
            if c >= threshold:
                out.append(Window(x0, y0, x1, y1, c / A, row, col))
    return out


def _band_column_sums(M: np.ndarray, y0s: np.ndarray, h: int, x_lo: int, x_hi: int) -> np.ndarray:
    """Mask counts per column of each horizontal band ``[y0, y0 + h)`` (clipped), columns ``[x_lo, x_hi)``.

    Eight columns are summed per machine add: the bool rows are viewed as uint64 words of eight one-byte lanes,
    and since a band of at most 255 rows cannot push a lane past 255, no carry crosses into the next column and
    the sum viewed back as uint8 is the per-column count (byte order does not matter without carries). Taller
    bands are summed in float32, which holds these integer counts exactly below 2**24. numpy's own sums over a
    bool array cast element by element and are several times slower; so is its cumsum, hence no full
    summed-area table. Shape (len(y0s), x_hi - x_lo), int64.
    """
    H = M.shape[0]
    y_lo = [min(max(y, 0), H) for y in y0s.tolist()]
    y_hi = [min(max(y + h, 0), H) for y in y0s.tolist()]
    top, bottom = min(y_lo), max(y_hi)
    rows = M[top:bottom]  # whole rows: contiguous, so the uint64 view needs no copy when W % 8 == 0
    if h <= 255:
        pad = -rows.shape[1] % 8
        if pad or not rows.flags.c_contiguous:
            rows = np.pad(rows, ((0, 0), (0, pad)))
        words = rows.view(np.uint64)
        out = np.zeros((len(y_lo), words.shape[1]), dtype=np.uint64)
        for r, (a, b) in enumerate(zip(y_lo, y_hi)):
            if b > a:
                np.add.reduce(words[a - top:b - top], axis=0, out=out[r])
        return out.view(np.uint8)[:, x_lo:x_hi].astype(np.int64)
    f = rows[:, x_lo:x_hi].view(np.uint8).astype(np.float32)
    out = np.zeros((len(y_lo), x_hi - x_lo), dtype=np.float32)
    for r, (a, b) in enumerate(zip(y_lo, y_hi)):
        if b > a:
            np.add.reduce(f[a - top:b - top], axis=0, out=out[r])
    return out.astype(np.int64)


def _row_window_counts(band: np.ndarray, x0s: np.ndarray, w: int, x_lo: int) -> np.ndarray:
    """Mask counts (R, len(x0s)) of windows ``[x0, x0 + w)`` in bands whose column counts ``band`` (R, C) start at
    column ``x_lo``: sums between consecutive window edges (``np.add.reduceat``), then a difference of prefix
    sums over those few segments."""
    C = band.shape[1]
    a = np.minimum(np.maximum(x0s - x_lo, 0), C)
    b = np.minimum(np.maximum(x0s + w - x_lo, 0), C)
    edges = np.unique(np.concatenate([a, b]))
    P = np.zeros((band.shape[0], len(edges)), dtype=np.int64)
    if len(edges) > 1:
        seg = np.add.reduceat(band[:, :edges[-1]], edges[:-1], axis=1)
        np.cumsum(seg, axis=1, out=P[:, 1:])
    return P[:, np.searchsorted(edges, b)] - P[:, np.searchsorted(edges, a)]


def _make_window(x0, y0, x1, y1, occupancy, row, col, rescued=False) -> Window:
    """A :class:`Window` without the dataclass ``__init__``: the fast path builds thousands of them.

    The frozen dataclass's generated ``__init__`` sets each field through ``object.__setattr__``; assigning the
    instance dict once is about three times faster and gives an equal object. Only for trusted values (the
    tests compare these windows with ones built by ``Window(...)``).
    """
    win = object.__new__(Window)
    object.__setattr__(win, "__dict__", {
        "x0": x0, "y0": y0, "x1": x1, "y1": y1, "occupancy": occupancy, "row": row, "col": col, "rescued": rescued,
    })
    return win


def partition_fast(mask, size, overlap: float = 0.0, occupancy: float = 0.5) -> list[Window]:
    """Algorithm 1, vectorised: the same windows in the same order as :func:`partition_reference`.

    Counts come from a summed-area table restricted to the grid: per-column counts of each row band (eight
    columns per machine add), then prefix sums along each band evaluated at the window edges. Acceptance is one
    comparison on the (rows, cols) count array, whose row-major order is Algorithm 1's visit order. A full
    table over the image would cost more than the reference loop itself: numpy's cumulative sums over a bool
    image run at several nanoseconds per pixel. Same arguments, returns and errors as :func:`partition_reference`.
    """
    ws, _, tau, sx, sy = _check_params(size, overlap, occupancy)
    M = _as_mask(mask)
    ext = _extents(M)
    if ext is None:
        return []
    xmin, xmax, ymin, ymax = ext
    w, h = ws.width, ws.height
    A = w * h
    X0 = np.arange(xmin, xmax + 1, sx)
    Y0 = np.arange(ymin, ymax + 1, sy)[::-1]
    x_hi = min(int(X0[-1]) + w, M.shape[1])
    band = _band_column_sums(M, Y0, h, xmin, x_hi)
    counts = _row_window_counts(band, X0, w, xmin)
    # The same float threshold as the reference, so ties at exactly tau * A are decided identically.
    rr, cc = np.nonzero(counts >= tau * A)
    xs, ys, ns = X0[cc].tolist(), Y0[rr].tolist(), counts[rr, cc].tolist()
    return [
        _make_window(x0, y0, x0 + w, y0 + h, n / A, r, c)
        for x0, y0, n, r, c in zip(xs, ys, ns, rr.tolist(), cc.tolist())
    ]


# coverage-complete variant ----------------------------------------------------------------------------------------


def _fitted_starts(lo: int, hi: int, size: int, stride: int) -> np.ndarray:
    """Window starts covering the pixel run ``[lo, hi]`` (inclusive) with windows of ``size``.

    A run no longer than a window gets one window centred on it. A longer run gets as many windows as a grid
    of ``stride`` from ``lo`` needs to reach ``hi`` (Algorithm 1's count, plus one where its last window would
    overhang), with the last one shifted inward to end exactly at ``hi`` and the slack shared evenly between
    all gaps: consecutive starts differ by at most ``stride``, so the overlap is never less than asked, and no
    window nearly duplicates its neighbour (which shifting only the last one would do).
    """
    span = hi - lo + 1
    if span <= size:
        return np.array([lo - (size - span) // 2])
    n = -(-(span - size) // stride) + 1  # ceil((span - size) / stride) + 1
    return lo + (np.arange(n) * (span - size)) // (n - 1)


def partition_complete(mask, size, overlap: float = 0.0, occupancy: float = 0.5) -> list[Window]:
    """Coverage-complete partitioning: every mask pixel lies in an accepted window.

    Grid, fitted to the surface:

    * Rows: from ``ymin`` to ``ymax`` with the last (bottom) row shifted up to end at ``ymax`` and the slack
      shared evenly between the rows (steps of at most ``sy``); a mask no taller than a window gets one row
      centred on it.
    * Columns, per row: each row band ``[y0, y0 + h)`` has its own run of mask columns ``[xmin_r, xmax_r]`` (the
      extent of the mask inside the band); its windows run from ``xmin_r`` to ``xmax_r`` in the same way
      (steps of at most ``sx``, the last one ending at ``xmax_r``). A run no wider than a window gets one window
      centred on it.

    Acceptance:

    1. the occupancy test of Algorithm 1, ``count >= occupancy * w * h``;
    2. the coverage rule: a candidate below the threshold is still accepted (``rescued=True``) when it holds
       mask pixels that no accepted window covers. Candidates are considered fullest first, so a sparse window
       whose pixels a fuller neighbour already covers stays out.

    Because the fitted grid's candidates cover every mask pixel (the rows span ``[ymin, ymax]`` and each row's
    windows span its run), the coverage rule makes the guarantee hold for any mask, convex or not, at any
    threshold. The occupancy threshold still decides which windows need no rescue, and with overlap it drops
    sparse windows made redundant by their neighbours. The price: an isolated speck of mask also gets a window,
    so clean the segmentation first. For a convex surface at least a window wide and tall, at the usual
    thresholds (0.3-0.5), the rescued windows are the partial ones on its rim.

    The windows come in visit order (rows bottom to top, each left to right); ``col`` counts within the row's
    own grid. Same arguments and errors as :func:`partition_reference`.
    """
    ws, _, tau, sx, sy = _check_params(size, overlap, occupancy)
    M = _as_mask(mask)
    ext = _extents(M)
    if ext is None:
        return []
    H, W = M.shape
    _, _, ymin, ymax = ext
    w, h = ws.width, ws.height
    A = w * h
    Y0 = _fitted_starts(ymin, ymax, h, sy)[::-1]
    band = _band_column_sums(M, Y0, h, 0, W)  # (rows, W)

    # Candidates in visit order: (row, col, x0, y0, count).
    cands: list[tuple[int, int, int, int, int]] = []
    for r, y0 in enumerate(Y0.tolist()):
        cols = np.flatnonzero(band[r])
        if cols.size == 0:  # a band that falls in a horizontal gap of the mask
            continue
        x0s = _fitted_starts(int(cols[0]), int(cols[-1]), w, sx)
        counts = _row_window_counts(band[r:r + 1], x0s, w, 0)[0]
        cands.extend((r, c, int(x0), y0, int(n)) for c, (x0, n) in enumerate(zip(x0s.tolist(), counts.tolist())))
    if not cands:
        return []

    counts = np.array([c[4] for c in cands])
    accepted = counts >= tau * A
    rescued = np.zeros(len(cands), dtype=bool)

    # Pixels covered so far; windows are clipped to the image for painting and testing.
    covered = np.zeros_like(M)

    def clip(i):
        _, _, x0, y0, _ = cands[i]
        return slice(max(y0, 0), min(y0 + h, H)), slice(max(x0, 0), min(x0 + w, W))

    for i in np.flatnonzero(accepted):
        covered[clip(i)] = True
    pending = np.flatnonzero(~accepted & (counts > 0))
    for i in pending[np.argsort(-counts[pending], kind="stable")]:
        ys, xs = clip(i)
        if np.any(M[ys, xs] & ~covered[ys, xs]):
            rescued[i] = True
            covered[ys, xs] = True

    return [
        Window(x0, y0, x0 + w, y0 + h, n / A, r, c, rescued=bool(rescued[i]))
        for i, (r, c, x0, y0, n) in enumerate(cands)
        if accepted[i] or rescued[i]
    ]


# visit order and coverage -----------------------------------------------------------------------------------------


def visit_order(windows: Sequence[Window], order: str = "paper") -> list[Window]:
    """The windows in the order the gimbal visits them.

    * ``"paper"``: rows bottom to top (ascending ``row``), each left to right: Algorithm 1's output order.
    * ``"serpentine"``: the same rows, every second visited row right to left, the first one left to right, so
      the gimbal steps to the neighbouring window at each row change instead of flying back across the surface.
      Rows with no window are skipped before alternating, so consecutive visited rows always reverse.
    """
    if order not in VISIT_ORDERS:
        raise InputError(f"visit order: expected one of {', '.join(VISIT_ORDERS)}, got {order!r}")
    ordered = sorted(windows, key=lambda w: (w.row, w.x0, w.y0))
    if order == "paper":
        return ordered
    out: list[Window] = []
    rows: dict[int, list[Window]] = {}
    for win in ordered:
        rows.setdefault(win.row, []).append(win)
    for k, row in enumerate(sorted(rows)):
        out.extend(rows[row][::-1] if k % 2 else rows[row])
    return out


def gimbal_travel_rad(pan_tilt_rad) -> float:
    """Total angle (radians) the inspection axis turns through a sequence of setpoints.

    Args:
        pan_tilt_rad: (N, 2) pan and tilt in radians (body-relative, the G frame), in visit order.

    Returns:
        The sum of the great-circle angles between successive pointing directions (G_t's x axis in G);
        0 for fewer than two setpoints.
    """
    pt, _ = as_points(pan_tilt_rad, 2, "pan_tilt_rad")
    if len(pt) < 2:
        return 0.0
    x_G = gimbal_rotation(pt[:, 0], pt[:, 1])[:, :, 0]  # (N, 3) pointing directions in G
    return float(np.sum(angle_between(x_G[:-1], x_G[1:])))


def mask_coverage(mask, windows: Sequence[Window]) -> float:
    """Share of mask pixels inside the union of the windows (clipped to the image); 1.0 for an empty mask."""
    M = _as_mask(mask)
    total = int(M.sum())
    if total == 0:
        return 1.0
    H, W = M.shape
    covered = np.zeros_like(M)
    for win in windows:
        covered[max(win.y0, 0):min(win.y1, H), max(win.x0, 0):min(win.x1, W)] = True
    return int(np.count_nonzero(M & covered)) / total
