"""Procedural textures for the simulator's scenes (numpy only; nothing is downloaded).

Every generator takes a :class:`numpy.random.Generator` and returns an ``uint8`` image (H, W, 3) in RGB, row 0 at
texture coordinate v = 0 (MuJoCo indexes image rows from the top). Noise is built in the Fourier domain, so every
texture tiles seamlessly and a mesh can repeat it with texture coordinates beyond 1. :func:`png_bytes` encodes an
image for MuJoCo's ``assets`` dict.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

from microinspect.errors import InputError


def png_bytes(img: np.ndarray) -> bytes:
    """Encode an ``uint8`` image (H, W, 3) RGB or (H, W, 4) RGBA as PNG (8 bit, no interlace), deterministically."""
    a = np.ascontiguousarray(img)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] not in (3, 4):
        raise InputError(f"png_bytes: expected uint8 (H, W, 3|4), got {a.dtype} {a.shape}")
    h, w, c = a.shape
    raw = np.zeros((h, 1 + w * c), dtype=np.uint8)  # filter byte 0 (None) on every row
    raw[:, 1:] = a.reshape(h, w * c)

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", w, h, 8, 2 if c == 3 else 6, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw.tobytes(), 6))
            + chunk(b"IEND", b""))


def periodic_noise(rng: np.random.Generator, height: int, width: int, scale_px: tuple[float, float]) -> np.ndarray:
    """Seamlessly tiling Gaussian-filtered noise (H, W), zero mean, unit standard deviation.

    Args:
        scale_px: (along rows v, along columns u) correlation lengths in pixels; unequal values stretch the
            pattern (bark fissures run along the trunk).
    """
    white = rng.standard_normal((height, width))
    fy = np.fft.fftfreq(height)[:, None]
    fx = np.fft.rfftfreq(width)[None, :]
    sy, sx = scale_px
    envelope = np.exp(-2.0 * np.pi**2 * ((fy * sy) ** 2 + (fx * sx) ** 2))
    out = np.fft.irfft2(np.fft.rfft2(white) * envelope, s=(height, width))
    return (out - out.mean()) / (out.std() + 1e-12)


def _to_uint8(rgb: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)


def _mix(a, b, t: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    return a + (b - a) * t[..., None]


def bark_texture(rng: np.random.Generator, height: int = 1024, width: int = 1024, *, px_per_m: float = 1700.0,
                 base_rgb=(0.42, 0.30, 0.20), fissure_rgb=(0.17, 0.12, 0.08), ridge_rgb=(0.56, 0.44, 0.32)) -> np.ndarray:
    """Old-oak bark: vertical plates broken by deep dark fissures, fine grain on top (uint8 (H, W, 3)).

    Rows run along the trunk (v), columns around it (u). ``px_per_m`` sets the physical scale the pattern is
    drawn for (plates ~6 cm wide, fissures ~1-2 cm), so that the mesh can map one tile to ``width / px_per_m``
    metres. The default colours keep the hue in a narrow orange-brown band (OpenCV H about 12-16) at moderate
    saturation, which the tree scene's HSV range relies on.
    """
    if height < 16 or width < 16:
        raise InputError(f"bark_texture: expected at least 16x16 pixels, got {height}x{width}")
    m = px_per_m
    # Plates: long along the trunk, ~6 cm across; fissures where the plate field crosses zero.
    plates = periodic_noise(rng, height, width, (0.09 * m, 0.012 * m))
    wobble = periodic_noise(rng, height, width, (0.05 * m, 0.05 * m))
    field = plates + 0.35 * wobble
    fissure = np.exp(-(field / 0.32) ** 2)  # 1 inside a fissure, 0 on a plate
    # Cross-cracks split plates into blocks.
    cracks = periodic_noise(rng, height, width, (0.01 * m, 0.06 * m))
    fissure = np.maximum(fissure, 0.7 * np.exp(-(cracks / 0.12) ** 2) * (np.abs(field) < 0.9))
    grain = periodic_noise(rng, height, width, (0.0025 * m, 0.0015 * m))
    lichen = np.clip(periodic_noise(rng, height, width, (0.03 * m, 0.03 * m)) - 1.3, 0.0, 1.0)
    ridge = np.clip(0.5 + 0.5 * np.tanh(field * 1.5), 0.0, 1.0) * (1 - fissure)
    rgb = _mix(base_rgb, ridge_rgb, ridge * 0.6)
    rgb = rgb * (1 - fissure[..., None]) + np.asarray(fissure_rgb) * fissure[..., None]
    rgb = rgb * (1.0 + 0.10 * grain[..., None])
    # Sparse pale-grey lichen flecks (desaturated, not green: the branches own the green band).
    rgb = _mix(rgb.reshape(-1, 3), (0.55, 0.50, 0.44), (0.5 * lichen).reshape(-1)).reshape(rgb.shape)
    return _to_uint8(rgb)


def sticky_trap_tile(rng: np.random.Generator, px: int = 512, *, cells: int = 4, line_frac: float = 0.03,
                     yellow_rgb=(0.96, 0.84, 0.04), line_rgb=(0.55, 0.50, 0.06)) -> np.ndarray:
    """A square of ``cells`` x ``cells`` grid cells of a yellow sticky trap (uint8 (px, px, 3)): the printed grid
    (a line along the top and left edge of every cell, ``line_frac`` of a cell wide) over a faint glue mottle.
    The board's texture coordinates tile it; several cells per tile keep the mottle from repeating cell by cell."""
    if px < 16 * cells or cells < 1:
        raise InputError(f"sticky_trap_tile: expected cells >= 1 and px >= 16 * cells, got px={px}, cells={cells}")
    cell = px / cells
    glue = periodic_noise(rng, px, px, (cell / 10, cell / 10))
    rgb = np.asarray(yellow_rgb, dtype=float) * (1.0 + 0.025 * glue[..., None])
    rgb = np.broadcast_to(rgb, (px, px, 3)).copy()
    w = max(1, int(round(line_frac * cell)))
    on_line = (np.arange(px) % cell) < w
    rgb[on_line, :, :] = line_rgb
    rgb[:, on_line, :] = line_rgb
    return _to_uint8(rgb)


def speckle_texture(rng: np.random.Generator, px: int, rgb_a, rgb_b, *, scale_px: float = 4.0,
                    contrast: float = 1.0) -> np.ndarray:
    """Two-colour mottle (uint8 (px, px, 3)), e.g. leaves or soil: a smooth blend between ``rgb_a`` and ``rgb_b``."""
    n = periodic_noise(rng, px, px, (scale_px, scale_px))
    t = np.clip(0.5 + 0.25 * contrast * n, 0.0, 1.0)
    return _to_uint8(_mix(rgb_a, rgb_b, t))


def paint_texture(rng: np.random.Generator, px: int, rgb, *, flake: float = 0.03) -> np.ndarray:
    """Car paint: a flat colour with a faint metallic-flake noise (uint8 (px, px, 3))."""
    n = periodic_noise(rng, px, px, (1.0, 1.0))
    return _to_uint8(np.asarray(rgb, dtype=float) * (1.0 + flake * n[..., None]))
