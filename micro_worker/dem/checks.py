"""Range checks of settings: one error text that names the field and its admissible range."""

from __future__ import annotations

import math


def check_range(name: str, value, low, high, low_open: bool = False) -> None:
    """Raise ValueError unless ``low <= value <= high`` (``low < value`` with ``low_open``).

    NaN is refused, and so is an infinite value when ``high`` is finite.
    """
    bad = (value <= low) if low_open else (value < low)
    if math.isnan(value) or bad or value > high or (math.isinf(value) and math.isfinite(high)):
        bracket = "(" if low_open else "["
        raise ValueError(
            f"{name} = {value!r} is outside the admissible range {bracket}{low}, {high}]"
        )
