"""The value-estimator API of losses that bootstrap one step from random transitions."""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

from torchrl.objectives import ValueEstimators

if TYPE_CHECKING:
    from typing_extensions import Self

__all__ = ["OneStepTarget", "set_gamma"]


class OneStepTarget:
    """``make_value_estimator`` for a ``LossModule`` that computes its own TD(0) target.

    SAC and DPG train on independent transitions ``(x, u, r, x')``, where only
    the one-step target ``r + gamma (1 - terminated) V(x')`` applies; the loss
    computes it itself and keeps ``gamma`` as an attribute.
    """

    default_value_estimator = ValueEstimators.TD0

    def _forward_value_estimator_keys(self, **kwargs: Any) -> None:
        pass

    def make_value_estimator(self, value_type: ValueEstimators | None = None, **hyperparams: Any) -> Self:
        """Only ``ValueEstimators.TD0`` applies; ``gamma=`` sets the discount.

        Raises:
            NotImplementedError: for any other estimator, saying why.
            TypeError: for any other keyword.
            ValueError: for a ``gamma`` outside [0, 1].
        """
        value_type = value_type or self.default_value_estimator
        name = type(self).__name__
        if value_type != ValueEstimators.TD0:
            raise NotImplementedError(
                f"{name} computes its one-step TD target itself; value_type={value_type} is not supported "
                f"(valid: [ValueEstimators.TD0]). It trains on independent transitions, where multi-step "
                f"estimators do not apply."
            )
        set_gamma(self, hyperparams)
        return self


def set_gamma(loss: Any, hyperparams: dict[str, Any]) -> None:
    """``make_value_estimator``'s keywords: ``gamma`` in [0, 1] sets ``loss.gamma``; any other is an error."""
    unknown = set(hyperparams) - {"gamma"}
    if unknown:
        raise TypeError(f"{type(loss).__name__}.make_value_estimator got unknown arguments {sorted(unknown)}; valid: ['gamma'].")
    if "gamma" in hyperparams:
        if not 0 <= hyperparams["gamma"] <= 1:
            raise ValueError(f"gamma must be in [0, 1], got {hyperparams['gamma']!r}.")
        loss.gamma = float(hyperparams["gamma"])
