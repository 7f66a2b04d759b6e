"""The mixture as a policy whose state holds everything it reads, for collectors in other processes."""
from __future__ import annotations

from collections.abc import Mapping

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

__all__ = ["ActingPolicy"]


class ActingPolicy(TensorDictModuleBase):
    """Acts as ``mixture`` does, and registers every module's loss as a child.

    The mixture reads each V_i (Eq. 2) through its module's loss, which it does
    not own (:class:`~crail_torchrl.objectives.LossStateValue`), so the
    mixture's own parameters leave out the value networks, the Q networks and
    the temperatures that V_i is computed from. A collector that runs the
    policy in other processes (torchrl's ``MultiSyncCollector``) sends the
    parameters and buffers of the policy it was given to its workers in
    ``update_policy_weights_()``: given this wrapper, it sends all of them, so
    the workers' weights and actions follow the learner's latest update.

    Args:
        mixture (TensorDictModuleBase): the learner's ``MixtureActor``.
        losses (mapping): module name -> that module's loss.
    """

    def __init__(self, mixture: TensorDictModuleBase, losses: Mapping[str, nn.Module]) -> None:
        super().__init__()
        self.mixture = mixture
        self.losses = nn.ModuleDict(dict(losses))
        self.in_keys = list(mixture.in_keys)
        self.out_keys = list(mixture.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.mixture(tensordict)
