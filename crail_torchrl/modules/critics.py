"""Critics: the state value V(x) and the action value Q(x, u) as ``ValueOperator``s."""
from __future__ import annotations

from typing import Sequence

from torch import nn
from torchrl.modules import ValueOperator

__all__ = ["ActionValueCritic", "StateValueCritic"]


class StateValueCritic(ValueOperator):
    """``V(x)``: reads ``"observation"``, writes ``"state_value"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from crail_torchrl.modules import StateValueCritic
        >>> from crail_torchrl.networks import make_approximator
        >>> v = StateValueCritic(make_approximator("NN", "V", 17, 1))
        >>> v(TensorDict({"observation": torch.randn(3, 17)}, [3]))["state_value"].shape
        torch.Size([3, 1])
    """

    def __init__(self, net: nn.Module, in_keys: Sequence[str] = ("observation",)):
        super().__init__(net, in_keys=list(in_keys), out_keys=["state_value"])


class ActionValueCritic(ValueOperator):
    """``Q(x, u)``: reads ``"observation"`` and ``"action"``, writes ``"state_action_value"``.

    The approximator receives both inputs and concatenates them (torchrl's
    ``MLP`` and our ``NormalizedRBF`` both do), so its ``in_features`` is
    ``obs_dim + action_dim``.
    """

    def __init__(self, net: nn.Module, in_keys: Sequence[str] = ("observation", "action")):
        super().__init__(net, in_keys=list(in_keys), out_keys=["state_action_value"])
