"""A uniform random policy that declares its density, for warm-up frames."""
from __future__ import annotations

import math

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Composite, Unbounded

from crail_torchrl.modules.actors import check_action_spec

__all__ = ["UniformRandomPolicy"]


class UniformRandomPolicy(TensorDictModuleBase):
    """Acts uniformly in [-1, 1]^d and writes the true density of what it did.

    torchrl's ``init_random_frames`` acts with a ``RandomPolicy`` that writes no
    log-probability, and a buffer then holds 0 for those frames, which is wrong
    for importance sampling (Eq. 4). This policy writes
    ``"action_log_prob"`` = ``"selected_log_prob"`` = ``-d log 2``, the log
    density of the uniform law on [-1, 1]^d, so every importance weight of a
    warm-up frame is right. Actions are drawn strictly inside (-1, 1).

    Args:
        action_spec (Bounded): the env's action spec, bounded in [-1, 1].

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from crail_torchrl.modules import UniformRandomPolicy
        >>> td = UniformRandomPolicy(Bounded(-1.0, 1.0, (6,)))(TensorDict({}, [4]))
        >>> td["action"].shape, round(td["action_log_prob"][0].item(), 4)
        (torch.Size([4, 6]), -4.1589)
    """

    def __init__(self, action_spec: Bounded):
        super().__init__()
        check_action_spec(action_spec)
        self.action_dim = action_spec.shape[-1]
        self.spec = Composite(action=action_spec, action_log_prob=Unbounded(shape=action_spec.shape[:-1]))
        self.in_keys: list[NestedKey] = []
        self.out_keys = ["action", "action_log_prob", "selected_log_prob"]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        shape = (*tensordict.batch_size, self.action_dim)
        device = tensordict.device
        action = (torch.rand(shape, device=device) * 2 - 1).clamp(-1 + 1e-6, 1 - 1e-6)
        log_prob = torch.full(tensordict.batch_size, -self.action_dim * math.log(2.0), device=device)
        tensordict.set("action", action)
        tensordict.set("action_log_prob", log_prob)
        tensordict.set("selected_log_prob", log_prob.clone())
        return tensordict
