"""How our losses call their networks: on plain tensors, with the loss's parameters.

A torchrl ``LossModule`` keeps each network's parameters in a
``TensorDictParams`` (``loss.<name>_params``, plus ``target_<name>_params``
for the targets that ``SoftUpdate`` updates). The losses of this package
evaluate a network with a given set of parameters through tensordict's public
``params.to_module(module)`` and call the wrapped ``nn.Module`` on tensors,
skipping the TensorDict wrapper on the hot path. Ensembles of Q networks
(stacked parameters, leading dim ``n``) run under ``torch.vmap`` of
``torch.func.functional_call``.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Mapping

import torch
import torch.nn.functional as F
from torch.func import functional_call
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey

from crail_torchrl.compat import ApplyHook, get_unregistered, pop_unregistered, set_unregistered

__all__ = ["BoundNetworks", "MissingKeyError", "call", "call_ensemble", "check_loss_function", "distance", "read", "tanh_normal_rsample"]

_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)
LOSS_FUNCTIONS = ("l2", "smooth_l1", "l1")

if TYPE_CHECKING:  # what the mixin reads from the LossModule it is mixed into
    from torchrl.objectives import LossModule as _LossBase
else:
    _LossBase = ApplyHook  # an nn.Module at run time; mypy reads the LossModule it is mixed into


class BoundNetworks(_LossBase):
    """Lets a ``LossModule`` call its online networks directly, without swapping parameters.

    ``convert_to_functional`` keeps the network a user passed and builds its
    ``<name>_params`` from that network's own tensors. :meth:`bound` makes
    sure the network still holds exactly those tensors (binding them with
    tensordict's public ``params.to_module(network)`` when it does not), so a
    plain call of the network is a call with the loss's parameters. The
    binding is redone after the loss moves device or dtype (``.to``, ``.cuda``,
    ``.double``: ``nn.Module._apply``) and after a copy or unpickling.
    List the networks in ``online_networks`` (non-expanded ones only).
    """

    online_networks: tuple[str, ...] = ()

    def bound(self, name: str) -> Any:
        """The network ``name``, holding exactly the tensors of ``<name>_params``."""
        if not get_unregistered(self, "_networks_bound", False):
            for network in self.online_networks:
                getattr(self, network + "_params").to_module(getattr(self, network))
            set_unregistered(self, "_networks_bound", True)
        return getattr(self, name)

    def _before_apply(self) -> None:  # .to / .cuda / .double replace the tensors: bind again at the next call
        pop_unregistered(self, "_networks_bound")

    def __setstate__(self, state: dict[str, Any]) -> None:
        state.pop("_networks_bound", None)
        super().__setstate__(state)


class MissingKeyError(KeyError):
    """A ``KeyError`` whose message prints as written (``KeyError`` prints its repr)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def read(tensordict: TensorDictBase, key: NestedKey, owner: str) -> torch.Tensor:
    """``tensordict[key]``, or a ``KeyError`` that names the key, the loss and the keys present."""
    value = tensordict.get(key, None)
    if value is None:
        present = sorted(str(k) for k in tensordict.keys(True, True))
        raise MissingKeyError(
            f"{owner} needs {key!r} in its batch, which holds {present}. "
            f"Rename the key in your data or point the loss at it with set_keys(...)."
        )
    return value


def _forward(module: TensorDictModuleBase, inputs: Mapping[NestedKey, torch.Tensor]) -> torch.Tensor:
    if isinstance(module, TensorDictModule) and len(module.out_keys) == 1:
        return module.module(*(inputs[k] for k in module.in_keys))
    td = TensorDict({k: inputs[k] for k in module.in_keys}, batch_size=next(iter(inputs.values())).shape[:-1])
    return module(td).get(module.out_keys[0])


def call(module: TensorDictModuleBase, params: TensorDictBase | None, inputs: Mapping[NestedKey, torch.Tensor]) -> torch.Tensor:
    """The single output of ``module`` at ``inputs`` (its in_keys -> tensors), with ``params``
    (``None``: the module's own)."""
    if params is None:
        return _forward(module, inputs)
    with params.to_module(module):
        return _forward(module, inputs)


def call_ensemble(
    module: TensorDictModuleBase, params: TensorDictBase, inputs: Mapping[NestedKey, torch.Tensor], batched_inputs: bool = False
) -> torch.Tensor:
    """``[n, *batch, out]``: ``module`` under each of the ``n`` stacked parameter sets of ``params``.

    ``batched_inputs``: the inputs carry the leading ``n`` too (net ``j`` sees slice ``j``).
    """
    n = params.batch_size[0]
    if n == 1:
        first = {k: v[0] for k, v in inputs.items()} if batched_inputs else inputs
        return call(module, params[0], first).unsqueeze(0)
    keys = list(inputs)
    flat = dict(params.flatten_keys(".").items())
    direct = isinstance(module, TensorDictModule) and len(module.out_keys) == 1 and all(k.startswith("module.") for k in flat)
    if direct:  # the wrapped nn.Module on tensors, as _forward does
        flat = {k[len("module."):]: v for k, v in flat.items()}

    def one(p: dict[str, torch.Tensor], *values: torch.Tensor) -> torch.Tensor:
        by_key = dict(zip(keys, values))
        if direct:
            return functional_call(module.module, p, tuple(by_key[k] for k in module.in_keys))
        td = TensorDict(by_key, batch_size=values[0].shape[:-1])
        return functional_call(module, p, (td,)).get(module.out_keys[0])

    # torch.func.functional_call under vmap (torch's model-ensembling recipe), which
    # torch.compile traces; a parameter swap inside vmap does not compile
    dims = (0,) + ((0,) if batched_inputs else (None,)) * len(keys)
    return torch.vmap(one, in_dims=dims)(flat, *(inputs[k] for k in keys))


def tanh_normal_rsample(loc: torch.Tensor, scale: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``u = tanh(loc + scale * eps)`` and ``log pi(u)`` from the pre-tanh draw, summed over the last dim.

    ``log pi(u) = log N(z; loc, scale) - sum log(1 - tanh(z)^2)``, with
    ``log(1 - tanh(z)^2) = 2 (log 2 - z - softplus(-2 z))``: finite for any z, no atanh.
    The noise is drawn as ``torch.randn`` of ``loc``'s shape (the same draws as torch's ``Normal.rsample``).
    """
    eps = torch.randn_like(loc)
    z = loc + scale * eps
    log_normal = -0.5 * eps.pow(2) - scale.log() - _LOG_SQRT_2PI
    log_det = 2.0 * (math.log(2.0) - z - F.softplus(-2.0 * z))
    return torch.tanh(z), (log_normal - log_det).sum(-1)


def distance(pred: torch.Tensor, target: torch.Tensor, loss_function: str) -> torch.Tensor:
    """Elementwise regression loss, as torchrl's ``distance_loss`` (``"l2"`` has no factor 1/2)."""
    if loss_function == "l2":
        return (pred - target).pow(2)
    if loss_function == "smooth_l1":
        return F.smooth_l1_loss(pred, target, reduction="none")
    if loss_function == "l1":
        return (pred - target).abs()
    raise ValueError(f"Unknown loss_function {loss_function!r}; valid: {list(LOSS_FUNCTIONS)}.")


def check_loss_function(loss_function: str) -> str:
    if loss_function not in LOSS_FUNCTIONS:
        raise ValueError(f"Unknown loss_function {loss_function!r}; valid: {list(LOSS_FUNCTIONS)}.")
    return loss_function
