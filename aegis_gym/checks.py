"""Argument checks shared by every layer: one set of rules, messages that name the argument.

The rules, the same everywhere:

- a number is finite: NaN and ±inf are refused (a limit that means "none" is ``None`` in the
  signature, never ``inf``);
- ``bool`` is never a number: ``True`` is refused where a float or a count is expected;
- a count is an ``int`` (numpy integers too); a whole ``float`` such as ``2.0`` is refused;
- an array is converted to float64 and must have the given shape and finite entries.

Every check raises :class:`aegis_gym.errors.ConfigError` (a ``ValueError``) whose message starts
with the argument's name, and returns the value converted (``float``, ``int``, ``ndarray``).
Pure: numpy only, importable from the geometry core.
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from aegis_gym.errors import ConfigError

_SMALL = 64
"""Arrays up to this size are screened for non-finite entries in plain floats."""


def _real(name: str, value: object, requirement: str) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise ConfigError(f"{name} must be {requirement}; got {value!r}")
    number = float(value)
    if not math.isfinite(number):
        raise ConfigError(f"{name} must be {requirement}; got {value!r}")
    return number


def finite_float(name: str, value: object) -> float:
    """``value`` as a finite float.

    Example:
        >>> finite_float("gain", 2)
        2.0
        >>> finite_float("gain", True)
        Traceback (most recent call last):
        ...
        aegis_gym.errors.ConfigError: gain must be a finite number; got True
    """
    return _real(name, value, "a finite number")


def positive_float(name: str, value: object, *, allow_zero: bool = False) -> float:
    """``value`` as a finite float > 0 (≥ 0 with ``allow_zero``).

    Example:
        >>> positive_float("alpha", 10)
        10.0
        >>> positive_float("alpha", float("inf"))
        Traceback (most recent call last):
        ...
        aegis_gym.errors.ConfigError: alpha must be a finite number > 0; got inf
    """
    requirement = f"a finite number {'>=' if allow_zero else '>'} 0"
    number = _real(name, value, requirement)
    if number < 0.0 or (number == 0.0 and not allow_zero):
        raise ConfigError(f"{name} must be {requirement}; got {value!r}")
    return number


def float_in(name: str, value: object, low: float, high: float, *, low_open: bool = False) -> float:
    """``value`` as a finite float in ``[low, high]`` (``(low, high]`` with ``low_open``).

    Example:
        >>> float_in("scale", 0.5, 0.0, 1.0, low_open=True)
        0.5
        >>> float_in("scale", 0.0, 0.0, 1.0, low_open=True)
        Traceback (most recent call last):
        ...
        aegis_gym.errors.ConfigError: scale must be a finite number in (0.0, 1.0]; got 0.0
    """
    requirement = f"a finite number in {'(' if low_open else '['}{low}, {high}]"
    number = _real(name, value, requirement)
    if number > high or number < low or (low_open and number == low):
        raise ConfigError(f"{name} must be {requirement}; got {value!r}")
    return number


def count(name: str, value: object, *, minimum: int = 1) -> int:
    """``value`` as an int ≥ ``minimum`` (bools and floats refused).

    Example:
        >>> count("workers", 2), count("max_retries", 0, minimum=0)
        (2, 0)
        >>> count("horizon", True)
        Traceback (most recent call last):
        ...
        aegis_gym.errors.ConfigError: horizon must be an integer >= 1; got True
    """
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ConfigError(f"{name} must be an integer >= {minimum}; got {value!r}")
    return int(value)


def finite_array(name: str, value: object, shape: tuple[int | None, ...]) -> np.ndarray:
    """``value`` as a float64 array of ``shape`` (``None`` = any length) with finite entries.

    Example:
        >>> finite_array("center", [0, 1, 2], (3,)).tolist()
        [0.0, 1.0, 2.0]
        >>> finite_array("points", [[0, 1]], (None, 3))
        Traceback (most recent call last):
        ...
        aegis_gym.errors.ConfigError: points must have shape (n, 3); got shape (1, 2)
    """
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ConfigError(f"{name} must be a numeric array of shape {shape_text(shape)}; got {value!r}") from error
    if array.shape != shape and (
        array.ndim != len(shape) or any(want is not None and got != want for got, want in zip(array.shape, shape))
    ):
        raise ConfigError(f"{name} must have shape {shape_text(shape)}; got shape {array.shape}")
    # Small arrays (poses, shapes: the filter's hot path): a float sum screens them faster than numpy;
    # inf/NaN make it non-finite.
    if not (array.size <= _SMALL and math.isfinite(sum(array.ravel().tolist()))) and not np.isfinite(array).all():
        raise ConfigError(f"{name} must be finite; got {value_text(array)}")
    return array


def value_text(array: np.ndarray) -> str:
    """A short rendering of an array for error messages: a list when small, a summary when large.

    Example:
        >>> value_text(np.array([1.0, np.nan]))
        '[1.0, nan]'
    """
    return str(array.tolist()) if array.size <= 12 else np.array2string(array, threshold=12)


def shape_text(shape: tuple[int | None, ...]) -> str:
    """A shape as the messages write it: ``(n, 3)``, ``(7,)``.

    Example:
        >>> shape_text((None, 3)), shape_text((7,))
        ('(n, 3)', '(7,)')
    """
    return "(" + ", ".join("n" if n is None else str(n) for n in shape) + ("," if len(shape) == 1 else "") + ")"
