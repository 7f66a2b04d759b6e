"""Small checks shared by every layer."""
from __future__ import annotations

import math

__all__ = ["check_coef"]


def check_coef(name: str, value: float) -> float:
    """Checks that a coefficient (``bc_coef`` = eta, ``beta``, ...) is a finite number >= 0.

    Raises:
        ValueError: naming the coefficient and the bad value.
    """
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}.") from None
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}.")
    return value
