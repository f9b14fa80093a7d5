"""Validation at the public boundary of the math core: convert once, check shape and range, say what was expected."""

from __future__ import annotations

import numpy as np

from microinspect.errors import InputError


def as_points(x, dim: int, name: str, *, finite: bool = True) -> tuple[np.ndarray, bool]:
    """Return ``x`` as a float array of shape (N, dim) and whether the input was a single point of shape (dim,).

    Raises:
        InputError: when the shape is neither (dim,) nor (N, dim), or (with ``finite``) a value is NaN or inf.
    """
    a = np.asarray(x, dtype=float)
    single = a.ndim == 1
    if single:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != dim:
        raise InputError(f"{name}: expected shape ({dim},) or (N, {dim}), got {np.shape(x)}")
    if finite and not np.all(np.isfinite(a)):
        raise InputError(f"{name}: contains NaN or inf; drop invalid entries before calling")
    return a, single


def as_values(x, n: int, name: str, *, positive: bool = False) -> np.ndarray:
    """Return ``x`` as a float array of shape (n,), broadcasting a scalar.

    Raises:
        InputError: on a shape mismatch, NaN/inf, or (with ``positive``) a value <= 0.
    """
    a = np.asarray(x, dtype=float)
    if a.ndim == 0:
        a = np.full(n, float(a))
    a = a.reshape(-1) if a.ndim == 2 and 1 in a.shape else a
    if a.shape != (n,):
        raise InputError(f"{name}: expected a scalar or shape ({n},), got {np.shape(x)}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name}: contains NaN or inf; drop invalid entries before calling")
    if positive and np.any(a <= 0):
        raise InputError(f"{name}: expected values > 0, got min {a.min():g}")
    return a


def as_rotations(R, n: int, name: str) -> np.ndarray:
    """Return ``R`` as an array of shape (n, 3, 3) (a single (3, 3) is broadcast); checks orthonormality."""
    a = np.asarray(R, dtype=float)
    if a.shape == (3, 3):
        a = np.broadcast_to(a, (n, 3, 3))
    if a.shape != (n, 3, 3):
        raise InputError(f"{name}: expected shape (3, 3) or ({n}, 3, 3), got {np.shape(R)}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name}: contains NaN or inf")
    err = np.abs(np.einsum("nij,nkj->nik", a, a) - np.eye(3)).max()
    if err > 1e-6:
        raise InputError(f"{name}: not a rotation matrix (|R R^T - I| = {err:.2e}); orthonormalise it first")
    return a
