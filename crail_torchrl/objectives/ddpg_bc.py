"""Deterministic policy gradient with behaviour cloning (paper Alg. 5)."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import DDPGLoss

from crail_torchrl.modules.actors import DeterministicActor
from crail_torchrl.objectives.bc import BehaviourCloningMixin
from crail_torchrl.objectives.state_value import LossStateValue, direct_output, shares_tensors

__all__ = ["DDPGBCLoss"]


class DDPGBCLoss(BehaviourCloningMixin, DDPGLoss):
    r"""torchrl's ``DDPGLoss`` plus the paper's behaviour-cloning term.

    - ``loss_value``: ``(Q(x,u) - (r + gamma Q(x', pi(x'); theta_bar)))^2``
      with a target Q (Alg. 5 line 2); torchrl's ``"l2"`` has no factor 1/2.
    - ``loss_actor``: ``-Q(x, pi(x))``, the DPG gradient of Alg. 5 line 4.
    - ``loss_bc``: ``bc_coef * KL(pi_bar(.|x) || pi(.|x))``, where pi is the
      actor's declared exploration density ``tanh(N(mu(x), sigma^2))``
      (``DeterministicActor.exploration_scale``). Its gradient pulls the
      pre-tanh mean towards ``atanh(u)`` of the behaviour actions, weighted
      by ``1 / sigma^2``.

    ``state_value`` gives V_i(x) = Q_i(x, pi_i(x)) (section 3.2.3), the value
    the mixture weighs this module by. With ``bc_coef=0`` the losses and
    gradients are exactly ``DDPGLoss``'s and ``loss_bc`` is a constant 0.

    Args:
        actor_network: a :class:`~crail_torchrl.modules.DeterministicActor`
            (or any actor with ``dist_params``/``get_dist``, for the BC term).
        value_network: the Q network.

    Keyword Args:
        bc_coef (float): eta >= 0. Defaults to 0.
        behaviour_policy (TensorDictModuleBase, optional): where BC targets
            are sampled; without it they are read from ``tensor_keys.bc_action``.
        bc_num_samples (int): behaviour actions per state. Defaults to 1.
        **kwargs: passed to ``DDPGLoss`` (``loss_function``, ``delay_actor``, ...).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from crail_torchrl.modules import make_actor, make_critic
        >>> from crail_torchrl.objectives import DDPGBCLoss
        >>> spec = Bounded(-1.0, 1.0, (2,))
        >>> loss = DDPGBCLoss(make_actor("NN", "deterministic", 3, spec), make_critic("NN", "Q", 3, 2), bc_coef=1.0)
        >>> data = TensorDict({
        ...     "observation": torch.randn(8, 3), "action": spec.rand((8,)),
        ...     "bc_action": spec.rand((8,)),
        ...     ("next", "observation"): torch.randn(8, 3), ("next", "reward"): torch.randn(8, 1),
        ...     ("next", "done"): torch.zeros(8, 1, dtype=torch.bool),
        ...     ("next", "terminated"): torch.zeros(8, 1, dtype=torch.bool)}, [8])
        >>> out = loss(data)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_bc', 'loss_value']
        >>> loss.state_value(data).shape
        torch.Size([8, 1])
    """

    @dataclass
    class _AcceptedKeys(DDPGLoss._AcceptedKeys):
        """Keys of ``DDPGLoss`` plus:

        Attributes:
            state_value (NestedKey): where :meth:`state_value_network` writes V(x). Defaults to ``"state_value"``.
            bc_action (NestedKey): precomputed BC target actions. Defaults to ``"bc_action"``.
            bc_log_prob (NestedKey): their behaviour log-probs. Defaults to ``"bc_action_log_prob"``.
        """

        state_value: NestedKey = "state_value"
        bc_action: NestedKey = "bc_action"
        bc_log_prob: NestedKey = "bc_action_log_prob"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = DDPGLoss.out_keys + ["loss_bc", "bc_kl", "bc_cross_entropy"]

    def __init__(
        self,
        actor_network: TensorDictModule,
        value_network: TensorDictModule,
        *,
        bc_coef: float = 0.0,
        behaviour_policy: TensorDictModuleBase | None = None,
        bc_num_samples: int = 1,
        **kwargs,
    ):
        super().__init__(actor_network, value_network, **kwargs)
        self._init_bc(bc_coef, behaviour_policy, bc_num_samples)
        # for direct_output, not registered
        self.__dict__["_caller_networks"] = (actor_network, value_network)

    def loss_actor(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """``DDPGLoss.loss_actor`` (Eq. 10, ``-Q(x, mu(x))``) plus the BC term (Eq. 6) in its metadata.

        The same steps as torchrl's, keeping the actor's pre-tanh ``loc`` for
        the BC term: one policy forward and backward instead of two. With
        ``bc_coef=0`` the result is exactly ``DDPGLoss``'s (tested).
        """
        weights = self._maybe_get_priority_weight(tensordict)
        td_copy = tensordict.select(*self.actor_in_keys, *self.value_exclusive_keys, strict=False).detach()
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            td_copy = self.actor_network(td_copy)
        dist_params = None
        if isinstance(self.actor_network, DeterministicActor):
            dist_params = (td_copy.get("loc"), self.actor_network.exploration_scale)
        with self._cached_detached_value_params.to_module(self.value_network, preserve_module_state=False):
            td_copy = self.value_network(td_copy)
        loss_actor = -td_copy.get(self.tensor_keys.state_action_value).squeeze(-1)
        loss_actor = self._reduce_loss(loss_actor, tensordict=tensordict, weights=weights)
        self._clear_weakrefs(
            tensordict, loss_actor, "value_network_params", "target_value_network_params",
            "target_actor_network_params", "actor_network_params",
        )
        return loss_actor, self.bc_outputs(tensordict, dist_params, loss_actor.device)

    @torch.no_grad()
    def state_value(self, tensordict: TensorDictBase) -> torch.Tensor:
        """V_i(x) = Q_i(x, pi_i(x)) with the parameters being trained, shape ``[*batch, 1]``."""
        actor, qvalue = self.__dict__["_caller_networks"]
        if isinstance(actor, DeterministicActor) and shares_tensors(actor, self.actor_network_params):
            action = torch.tanh(actor.dist_params(tensordict)[0])
            value = direct_output(qvalue, self.value_network_params, tensordict, {actor.out_keys[1]: action})
            if value is not None:
                return value
        td = tensordict.select(*self.actor_in_keys, *self.value_exclusive_keys, strict=False)
        # the deterministic action pi_i(x), whatever the ambient exploration type
        with set_exploration_type(ExplorationType.DETERMINISTIC), self.actor_network_params.to_module(
            self.actor_network, preserve_module_state=False
        ):
            td = self.actor_network(td)
        with self.value_network_params.to_module(self.value_network, preserve_module_state=False):
            td = self.value_network(td)
        return td.get(self.tensor_keys.state_action_value)

    def state_value_network(self) -> LossStateValue:
        """A TensorDict module writing ``"state_value"`` = :meth:`state_value`, for the mixture."""
        keys = list(dict.fromkeys([*self.actor_in_keys, *self.value_exclusive_keys]))
        return LossStateValue(self, keys, self.tensor_keys.state_value)
