"""A TensorDict module that reads a loss's current V_i(x), for the mixture weights (Eq. 2)."""
from __future__ import annotations

import itertools

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase

__all__ = ["LossStateValue", "direct_output", "shares_tensors"]


def shares_tensors(module: torch.nn.Module, params: TensorDictBase) -> bool:
    """Whether ``module``'s parameters and buffers are the storage of ``params``."""
    shared = sorted(t.data_ptr() for t in params.values(True, True))
    return shared == sorted(t.data_ptr() for t in itertools.chain(module.parameters(), module.buffers()))


def direct_output(module, params: TensorDictBase, tensordict: TensorDictBase, inputs: dict | None = None):
    """The output of ``module`` at ``tensordict`` (``inputs`` override keys), called
    directly, if ``module`` still holds the very tensors of the loss's ``params``.

    torchrl's losses keep the caller's networks' tensors by reference (unless
    they expand them, as ``SACLoss`` does with its Q networks) and evaluate a
    stateless copy under ``params.to_module(...)``. Calling the caller's
    network itself gives the same values without swapping parameters and
    without the TensorDict wrapper: about 30 us instead of 170 us a call at
    batch 1, which the mixture pays for every module at every env step.

    Returns ``None`` when the shortcut does not apply (another kind of
    module, or tensors not shared); the caller then takes the loss's path.
    """
    if not isinstance(module, TensorDictModule) or len(module.out_keys) != 1 or not shares_tensors(module, params):
        return None
    inputs = inputs or {}
    return module.module(*(inputs[k] if k in inputs else tensordict.get(k) for k in module.in_keys))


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

    def __init__(self, loss, in_keys, out_key: str = "state_value"):
        super().__init__()
        self.__dict__["loss"] = loss
        self.in_keys = list(in_keys)
        self.out_keys = [out_key]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.loss.state_value(tensordict))
        return tensordict
