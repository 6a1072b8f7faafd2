"""Input checks shared by the public functions: every message names the argument and the problem."""

from __future__ import annotations

import numpy as np


def as_points(name: str, value: object, *, dims: tuple[int, ...] = (2, 3), min_points: int = 1) -> np.ndarray:
    """Return ``value`` as a C-contiguous float64 ``(K, D)`` array, or raise ``ValueError``.

    ``dims`` lists the allowed point dimensions D; ``min_points`` the smallest K accepted.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric (K, D) array: {exc}") from None
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-D (K, D) array of points, got shape {arr.shape}")
    if arr.shape[1] not in dims:
        allowed = " or ".join(str(d) for d in dims)
        raise ValueError(f"{name} must have {allowed} columns (D), got shape {arr.shape}")
    if arr.shape[0] < min_points:
        raise ValueError(f"{name} needs at least {min_points} point(s), got {arr.shape[0]}")
    bad = ~np.isfinite(arr)
    if bad.any():
        row = int(np.nonzero(bad.any(axis=1))[0][0])
        kind = "NaN" if np.isnan(arr).any() else "inf"
        rows = int(bad.any(axis=1).sum())
        raise ValueError(f"{name} contains {kind} values ({rows} rows, first at row {row})")
    return np.ascontiguousarray(arr)


def positive(name: str, value: float) -> float:
    """``value`` as a finite float > 0, or ``ValueError``."""
    v = float(value)
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return v


def non_negative(name: str, value: float) -> float:
    """``value`` as a finite float >= 0, or ``ValueError``."""
    v = float(value)
    if not np.isfinite(v) or v < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return v


def unit_interval(name: str, value: float) -> float:
    """``value`` as a float in [0, 1), or ``ValueError``."""
    v = float(value)
    if not np.isfinite(v) or not 0.0 <= v < 1.0:
        raise ValueError(f"{name} must lie in [0, 1), got {value!r}")
    return v


def positive_int(name: str, value: int) -> int:
    """``value`` as an int >= 1, or ``ValueError``."""
    if isinstance(value, bool) or int(value) != value or int(value) < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def finite_rows(cloud: object) -> tuple[np.ndarray, int]:
    """A cloud (M, 3) as contiguous float64 with its non-finite rows dropped, and how many were
    dropped; ValueError for anything that is not a numeric (M, 3) array."""
    try:
        Y = np.asarray(cloud, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"cloud must be a numeric (M, 3) array: {exc}") from None
    if Y.ndim != 2 or Y.shape[1] != 3:
        raise ValueError(f"cloud must have shape (M, 3), got {Y.shape}")
    if np.isfinite(Y).all():
        return np.ascontiguousarray(Y), 0
    good = np.isfinite(Y).all(axis=1)
    return np.ascontiguousarray(Y[good]), int(len(Y) - good.sum())
