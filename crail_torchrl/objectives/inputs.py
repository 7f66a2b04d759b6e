"""What a loss reads from its batch: every key present, every value finite, checked before any computation."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from crail_torchrl.objectives.calls import MissingKeyError, read
from crail_torchrl.utils import check_finite

__all__ = ["CheckedInputs"]


class CheckedInputs:
    """Checks a loss's batch at the start of its ``forward``.

    - **Keys.** Every key of :meth:`required_keys` must be present; a missing one
      is a ``KeyError`` that names the key, the loss and the keys present.
    - **Values.** With ``check_inputs`` (the default), the observations, actions,
      rewards and log-probabilities read must be finite; a NaN or an inf is a
      :class:`~crail_torchrl.utils.NonFiniteInputError` that names the tensor and
      the loss, raised before anything is computed, so no parameter changes.

    The value check costs one device synchronisation per call. It is skipped
    inside ``torch.compile``'d code; the CRAIL learner turns it off
    (``check_inputs = False``) because its replay buffer checks every frame when
    it is stored.
    """

    check_inputs: bool = True

    def required_keys(self) -> list[NestedKey]:
        """The keys ``forward`` reads from its batch (with this loss's ``tensor_keys``)."""
        raise NotImplementedError

    def missing_key_hint(self, key: NestedKey) -> str | None:
        """A sentence added to the error for a missing ``key`` (what needs it, how to do without)."""
        return None

    def check_batch(self, tensordict: TensorDictBase) -> None:
        owner = type(self).__name__
        values = {}
        for key in self.required_keys():
            try:
                values[key] = read(tensordict, key, owner)
            except MissingKeyError as err:
                hint = self.missing_key_hint(key)
                if hint is None:
                    raise
                raise MissingKeyError(f"{err} {hint}") from None
        if self.check_inputs and not torch.compiler.is_compiling():
            check_finite(values, owner)
