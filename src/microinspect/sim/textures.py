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
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw.tobytes(), 3))
            + chunk(b"IEND", b""))


def periodic_noise(rng: np.random.Generator, height: int, width: int, scale_px: tuple[float, float]) -> np.ndarray:
    """Seamlessly tiling Gaussian-filtered noise (H, W) float32, zero mean, unit standard deviation.

    White noise drawn directly in the Fourier domain and shaped by a Gaussian envelope (one inverse FFT).

    Args:
        scale_px: (along rows v, along columns u) correlation lengths in pixels; unequal values stretch the
            pattern (bark fissures run along the trunk).
    """
    fy = np.fft.fftfreq(height).astype(np.float32)[:, None]
    fx = np.fft.rfftfreq(width).astype(np.float32)[None, :]
    sy, sx = (np.float32(v) for v in scale_px)
    envelope = np.exp(np.float32(-2.0 * np.pi**2) * ((fy * sy) ** 2 + (fx * sx) ** 2))
    shape = (height, width // 2 + 1)
    spectrum = (rng.standard_normal(shape, dtype=np.float32) + 1j * rng.standard_normal(shape, dtype=np.float32))
    out = np.fft.irfft2(spectrum * envelope, s=(height, width)).astype(np.float32)
    out -= out.mean()
    return out / (out.std() + np.float32(1e-12))


def _to_uint8(rgb: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)


def _mix(a, b, t: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float32)
    b = np.asarray(b, dtype=np.float32)
    return a + (b - a) * t[..., None]


def bark_texture(rng: np.random.Generator, height: int = 1024, width: int = 1024, *, px_per_m: float = 1700.0,
                 base_rgb=(0.40, 0.29, 0.19), fissure_rgb=(0.13, 0.09, 0.06),
                 ridge_rgb=(0.55, 0.43, 0.31)) -> np.ndarray:
    """Old-oak bark: long ridges broken into blocks, separated by wide dark furrows, relief-shaded, with fine grain
    (uint8 (H, W, 3)).

    Rows run along the trunk (v), columns around it (u). ``px_per_m`` sets the physical scale the pattern is
    drawn for (ridges 3-6 cm wide, furrows 1-2 cm), so that the mesh can map one tile to ``width / px_per_m``
    metres. The default colours keep the hue in a narrow orange-brown band (OpenCV H about 12-16) at moderate
    saturation, which the tree scene's HSV range relies on.
    """
    if height < 16 or width < 16:
        raise InputError(f"bark_texture: expected at least 16x16 pixels, got {height}x{width}")
    m = px_per_m
    # Ridge height field: long along the trunk, a few centimetres across, meandering.
    ridges = periodic_noise(rng, height, width, (0.08 * m, 0.007 * m))
    meander = periodic_noise(rng, height, width, (0.05 * m, 0.025 * m))
    fine = periodic_noise(rng, height, width, (0.015 * m, 0.0035 * m))
    # Blocks: ridges are cut across every few centimetres.
    blocks = periodic_noise(rng, height, width, (0.006 * m, 0.015 * m))
    h = ridges + 0.35 * meander + 0.35 * fine
    h = h - 0.8 * np.clip(-blocks - 1.0, 0.0, None)
    furrow = np.clip((-0.55 - h) / 0.5, 0.0, 1.0)  # 0 on a ridge, 1 deep in a furrow
    furrow = furrow * furrow * (3 - 2 * furrow)
    # Relief shading: light from the upper left, from the slope of the height field.
    gu = np.roll(h, -1, axis=1) - np.roll(h, 1, axis=1)
    gv = np.roll(h, -1, axis=0) - np.roll(h, 1, axis=0)
    shade = np.clip(1.0 - 0.22 * (gu + 0.5 * gv) / (np.std(gu) + 1e-9) * 0.35, 0.7, 1.3)
    grain = periodic_noise(rng, height, width, (0.003 * m, 0.0015 * m))
    speck = periodic_noise(rng, height, width, (0.0008 * m, 0.0008 * m))
    top = np.clip(0.5 + 0.4 * h, 0.0, 1.0)
    rgb = _mix(base_rgb, ridge_rgb, top * (1 - furrow))
    rgb = rgb * (1 - furrow[..., None]) + np.asarray(fissure_rgb, dtype=np.float32) * furrow[..., None]
    rgb = rgb * shade[..., None] * (1.0 + 0.08 * grain[..., None] + 0.05 * speck[..., None])
    # A few pale-grey lichen flecks on ridge tops (desaturated, not green: the branches own the olive band).
    lichen = np.clip(periodic_noise(rng, height, width, (0.012 * m, 0.012 * m)) - 1.6, 0.0, 0.6) * (1 - furrow)
    rgb = _mix(rgb.reshape(-1, 3), (0.55, 0.51, 0.45), (lichen / 0.6 * 0.7).reshape(-1)).reshape(rgb.shape)
    return _to_uint8(rgb)


def sticky_trap_tile(rng: np.random.Generator, px: int = 512, *, cells: int = 4, line_frac: float = 0.03,
                     yellow_rgb=(0.96, 0.84, 0.04), line_rgb=(0.55, 0.50, 0.06)) -> np.ndarray:
    """A square of ``cells`` x ``cells`` grid cells of a yellow sticky trap (uint8 (px, px, 3)): the printed grid
    (a line along the top and left edge of every cell, ``line_frac`` of a cell wide) over a faint glue mottle.
    The board's texture coordinates tile it; several cells per tile keep the mottle from repeating cell by cell."""
    if px < 16 * cells or cells < 1:
        raise InputError(f"sticky_trap_tile: expected cells >= 1 and px >= 16 * cells, got px={px}, cells={cells}")
    cell = px / cells
    glue = periodic_noise(rng, px, px, (cell / 16, cell / 16))
    rgb = np.asarray(yellow_rgb, dtype=float) * (1.0 + 0.015 * glue[..., None])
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
