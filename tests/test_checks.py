"""aegis_gym.checks: one set of argument rules (finite numbers, bool is never a number) for every layer."""

from __future__ import annotations

import numpy as np
import pytest

from aegis_gym.checks import count, finite_array, finite_float, float_in, positive_float, shape_text, value_text
from aegis_gym.errors import AegisGymError, ConfigError

INF, NAN = float("inf"), float("nan")


def test_numbers_are_converted_and_returned():
    assert finite_float("x", -3) == -3.0 and type(finite_float("x", np.float32(0.5))) is float
    assert positive_float("x", 2.5) == 2.5 and positive_float("x", 0, allow_zero=True) == 0.0
    assert float_in("x", 1, -1, 1) == 1.0 and float_in("x", -1.0, -1.0, 1.0) == -1.0
    assert count("n", 3) == 3 and count("n", np.int64(0), minimum=0) == 0 and type(count("n", np.int32(4))) is int


@pytest.mark.parametrize("value", [INF, -INF, NAN, True, False, np.bool_(True), "1.0", None, [1.0]])
def test_finite_float_refuses_non_finite_bools_and_non_numbers(value):
    with pytest.raises(ConfigError, match=r"^x must be a finite number; got "):
        finite_float("x", value)


@pytest.mark.parametrize(
    ("value", "allow_zero", "message"),
    [
        (0.0, False, "x must be a finite number > 0; got 0.0"),
        (-1, True, "x must be a finite number >= 0; got -1"),
        (INF, False, "x must be a finite number > 0; got inf"),
        (True, False, "x must be a finite number > 0; got True"),
    ],
)
def test_positive_float_refusals(value, allow_zero, message):
    with pytest.raises(ConfigError) as caught:
        positive_float("x", value, allow_zero=allow_zero)
    assert str(caught.value) == message


def test_float_in_bounds_open_and_closed():
    with pytest.raises(ConfigError, match=r"x must be a finite number in \[0.0, 1.0\]; got 1.5"):
        float_in("x", 1.5, 0.0, 1.0)
    with pytest.raises(ConfigError, match=r"x must be a finite number in \(0.0, 1.0\]; got 0"):
        float_in("x", 0, 0.0, 1.0, low_open=True)
    with pytest.raises(ConfigError, match="got nan"):
        float_in("x", NAN, 0.0, 1.0)


@pytest.mark.parametrize("value", [True, 2.0, "3", 0, -1, None, np.float64(2.0)])
def test_count_refuses_bools_floats_and_small_values(value):
    with pytest.raises(ConfigError, match=r"^n must be an integer >= 1; got "):
        count("n", value)


def test_finite_array_shape_and_finiteness():
    assert finite_array("p", [[1, 2, 3]], (None, 3)).dtype == np.float64
    with pytest.raises(ConfigError, match=r"p must have shape \(n, 3\); got shape \(3,\)"):
        finite_array("p", [1, 2, 3], (None, 3))
    with pytest.raises(ConfigError, match=r"p must be finite; got \[1.0, inf, 0.0\]"):
        finite_array("p", [1, INF, 0], (3,))
    with pytest.raises(ConfigError, match=r"p must be a numeric array of shape \(3,\)"):
        finite_array("p", ["a", "b", "c"], (3,))


def test_messages_helpers_and_the_hierarchy():
    assert shape_text((2, None)) == "(2, n)" and value_text(np.zeros(20)).startswith("[0. 0. 0.")
    assert issubclass(ConfigError, AegisGymError) and issubclass(ConfigError, ValueError)
