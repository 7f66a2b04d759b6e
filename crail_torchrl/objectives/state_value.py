"""A TensorDict module that reads a loss's current V_i(x), for the mixture weights (Eq. 2)."""
from __future__ import annotations

import itertools
from typing import Any, Iterable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from crail_torchrl.compat import set_unregistered

__all__ = ["LossStateValue", "shares_tensors"]


def shares_tensors(module: torch.nn.Module, params: TensorDictBase) -> bool:
    """Whether ``module``'s parameters and buffers are the storage of ``params``."""
    shared = sorted(t.data_ptr() for t in params.values(True, True))
    return shared == sorted(t.data_ptr() for t in itertools.chain(module.parameters(), module.buffers()))


class LossStateValue(TensorDictModuleBase):
    """Writes ``"state_value"`` = ``loss.state_value(td)``, evaluated with the loss's own parameters.

    The mixture must read V_i from the parameters the loss trains: torchrl's
    ``SACLoss`` clones its Q networks, so the module a user passed in is not
    the one trained. Each CRAIL loss defines ``state_value``; this wrapper
    makes it a TensorDict module without registering the loss as a child
    (its parameters stay owned by the loss).

    Args:
        loss: a loss with a ``state_value(tensordict) -> Tensor[*batch, 1]`` method.
        in_keys (list): the keys ``state_value`` reads.
        out_key (str): where to write. Defaults to ``"state_value"``.
    """

    def __init__(self, loss: Any, in_keys: Iterable[NestedKey], out_key: NestedKey = "state_value") -> None:
        super().__init__()
        set_unregistered(self, "loss", loss)
        self.in_keys = list(in_keys)
        self.out_keys = [out_key]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.loss.state_value(tensordict))
        return tensordict
