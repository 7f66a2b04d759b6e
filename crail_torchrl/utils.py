"""Small checks shared by every layer."""
from __future__ import annotations

import math
from typing import Any, Mapping

__all__ = ["NonFiniteInputError", "check_coef", "check_finite"]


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


class NonFiniteInputError(ValueError):
    """An input tensor holds NaN or infinite entries: ``key`` names the tensor, ``owner`` the module that got it."""

    def __init__(self, key: object, owner: str, count: int, numel: int) -> None:
        self.key, self.owner = key, owner
        super().__init__(
            f"{owner}: {key!r} holds {count} non-finite value(s) (NaN or inf) out of {numel}; nothing was computed "
            f"or updated. Find where they come from (the env, a transform, a reward function) before this module."
        )


def check_finite(tensors: Mapping[Any, Any], owner: str) -> None:
    """Raises :class:`NonFiniteInputError` for the first floating-point tensor of ``tensors``
    (key -> tensor) that is not finite everywhere. One device synchronisation for all of them.

    Examples:
        >>> import torch
        >>> check_finite({"observation": torch.zeros(3)}, "MyLoss")
        >>> check_finite({"observation": torch.tensor([0.0, float("nan")])}, "MyLoss")
        Traceback (most recent call last):
        ...
        crail_torchrl.utils.NonFiniteInputError: MyLoss: 'observation' holds 1 non-finite value(s) (NaN or inf)
        out of 2; nothing was computed or updated. Find where they come from (the env, a transform, a reward
        function) before this module.
    """
    import torch

    floats = [(k, v) for k, v in tensors.items() if torch.is_tensor(v) and v.is_floating_point() and v.numel()]
    if not floats:
        return
    bad = torch.stack([(~torch.isfinite(v)).any() for _, v in floats])
    if bool(bad.any()):
        key, value = floats[int(bad.nonzero()[0, 0])]
        raise NonFiniteInputError(key, owner, int((~torch.isfinite(value)).sum()), value.numel())
