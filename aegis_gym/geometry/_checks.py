"""Argument checks shared by the geometry and CBF modules (messages name the argument)."""

from __future__ import annotations

import math

import numpy as np

_SMALL = 64
"""Arrays up to this size are screened for non-finite entries in plain floats."""


def finite_array(name: str, value: object, shape: tuple[int | None, ...]) -> np.ndarray:
    """Return ``value`` as a float64 array of ``shape`` (``None`` = any length) with finite entries.

    Raises:
        ValueError: naming ``name`` and showing the shape or the offending value.
    """
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be a numeric array of shape {_shape_text(shape)}; got {value!r}") from error
    if array.shape != shape and (
        array.ndim != len(shape) or any(want is not None and got != want for got, want in zip(array.shape, shape))
    ):
        raise ValueError(f"{name} must have shape {_shape_text(shape)}; got shape {array.shape}")
    # Small arrays (poses, shapes): a float sum screens them faster than numpy; inf/NaN make it non-finite.
    if not (array.size <= _SMALL and math.isfinite(sum(array.ravel().tolist()))) and not np.isfinite(array).all():
        raise ValueError(f"{name} must be finite; got {value_text(array)}")
    return array


def value_text(array: np.ndarray) -> str:
    """A short rendering of an array for error messages: a list when small, a summary when large."""
    return str(array.tolist()) if array.size <= 12 else np.array2string(array, threshold=12)


def positive_float(name: str, value: object, *, allow_zero: bool = False) -> float:
    """Return ``value`` as a finite float > 0 (or >= 0 with ``allow_zero``), else raise ValueError naming ``name``."""
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        number = float("nan")
    if not np.isfinite(number) or number < 0.0 or (number == 0.0 and not allow_zero):
        raise ValueError(f"{name} must be a finite number {'>=' if allow_zero else '>'} 0; got {value!r}")
    return number


def _shape_text(shape: tuple[int | None, ...]) -> str:
    return "(" + ", ".join("n" if n is None else str(n) for n in shape) + ("," if len(shape) == 1 else "") + ")"
