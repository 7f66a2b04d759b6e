"""Soft actor-critic with behaviour cloning (paper Alg. 4, Eq. 13 to 17)."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SACLoss

from crail_torchrl.modules.actors import StochasticActor
from crail_torchrl.objectives.bc import BehaviourCloningMixin
from crail_torchrl.objectives.state_value import LossStateValue, direct_output

__all__ = ["SACBCLoss"]


class SACBCLoss(BehaviourCloningMixin, SACLoss):
    r"""torchrl's ``SACLoss`` plus the paper's behaviour-cloning term.

    - ``loss_qvalue``: the soft Bellman residual against the target V network
      (Eq. 13), or, without a ``value_network`` (SAC "v2"), against
      ``min_j Q_j - alpha log pi`` at the next state.
    - ``loss_value`` (v1 only): Eq. 14, ``V(x)`` against
      ``E_{u~pi}[Q(x,u) - alpha log pi(u|x)]``.
    - ``loss_actor``: Eq. 15, ``E[alpha log pi(u|x) - Q(x,u)]``, u ~ pi.
    - ``loss_bc``: Eq. 16 weighted by eta = ``bc_coef``:
      ``bc_coef * KL(pi_bar(.|x) || pi(.|x))``, u ~ pi_bar at replay states.
      ``loss_actor + loss_bc`` is Eq. 17.
    - ``loss_alpha``: torchrl's temperature loss (the paper fixes alpha;
      pass ``fixed_alpha=True`` to do the same).

    The paper's alpha is an inverse temperature (Eq. 8, reward + H / alpha);
    torchrl's (and ours) multiplies the entropy, so ``alpha_torchrl = 1 / alpha_paper``.
    With ``bc_coef=0`` the losses and gradients are exactly ``SACLoss``'s and
    ``loss_bc`` is a constant 0.

    Args:
        actor_network: a ``ProbabilisticActor``, e.g. :class:`~crail_torchrl.modules.StochasticActor`.
        qvalue_network: the Q network.
        value_network (optional): the V network. Given: the paper's SAC with
            V and target V (torchrl's v1). ``None``: SAC v2.

    Keyword Args:
        bc_coef (float): eta >= 0 (Eq. 17). Defaults to 0.
        behaviour_policy (TensorDictModuleBase, optional): the module the BC
            targets are sampled from, e.g. a ``MixtureActor``. Without it the
            targets are read from ``tensor_keys.bc_action`` in the batch.
        bc_num_samples (int): behaviour actions per state. Defaults to 1.
        **kwargs: passed to ``SACLoss`` (``num_qvalue_nets``, ``alpha_init``,
            ``fixed_alpha``, ``loss_function``, ...).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from crail_torchrl.modules import make_actor, make_critic
        >>> from crail_torchrl.objectives import SACBCLoss
        >>> spec = Bounded(-1.0, 1.0, (2,))
        >>> actor = make_actor("RBF", "stochastic", 3, spec)
        >>> demo = make_actor("RBF", "stochastic", 3, spec)
        >>> loss = SACBCLoss(actor, make_critic("RBF", "Q", 3, 2), make_critic("RBF", "V", 3),
        ...                  bc_coef=0.5, behaviour_policy=demo)
        >>> data = TensorDict({
        ...     "observation": torch.randn(8, 3), "action": spec.rand((8,)),
        ...     ("next", "observation"): torch.randn(8, 3), ("next", "reward"): torch.randn(8, 1),
        ...     ("next", "done"): torch.zeros(8, 1, dtype=torch.bool),
        ...     ("next", "terminated"): torch.zeros(8, 1, dtype=torch.bool)}, [8])
        >>> out = loss(data)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_alpha', 'loss_bc', 'loss_qvalue', 'loss_value']
        >>> sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    """

    @dataclass
    class _AcceptedKeys(SACLoss._AcceptedKeys):
        """Keys of ``SACLoss`` plus:

        Attributes:
            bc_action (NestedKey): precomputed BC target actions. Defaults to ``"bc_action"``.
            bc_log_prob (NestedKey): their behaviour log-probs. Defaults to ``"bc_action_log_prob"``.
        """

        bc_action: NestedKey = "bc_action"
        bc_log_prob: NestedKey = "bc_action_log_prob"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        actor_network: TensorDictModule,
        qvalue_network: TensorDictModule,
        value_network: TensorDictModule | None = None,
        *,
        bc_coef: float = 0.0,
        behaviour_policy: TensorDictModuleBase | None = None,
        bc_num_samples: int = 1,
        **kwargs,
    ):
        super().__init__(actor_network, qvalue_network, value_network, **kwargs)
        self._init_bc(bc_coef, behaviour_policy, bc_num_samples)
        self.__dict__["_caller_value_network"] = value_network  # for direct_output, not registered

    @property
    def out_keys(self):
        keys = list(SACLoss.out_keys.fget(self))
        return keys + [k for k in ("loss_bc", "bc_kl", "bc_cross_entropy") if k not in keys]

    @out_keys.setter
    def out_keys(self, values):
        SACLoss.out_keys.fset(self, values)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = super().forward(tensordict)
        return self.add_bc_term(out, tensordict, self._actor_dist_params(tensordict) if self.bc_coef > 0 else None)

    def _actor_dist_params(self, tensordict: TensorDictBase):
        """The actor's ``(loc, scale)`` at the batch states, with their graph, if ``SACLoss.actor_loss``
        left them in ``tensordict`` (``get_dist`` runs the actor in place); else ``None`` and the BC
        term runs the actor again. Sharing them saves one policy forward and backward."""
        if not (isinstance(self.actor_network, StochasticActor) and torch.is_grad_enabled()):
            return None
        loc_key, scale_key = self.actor_network.module[0].out_keys
        loc, scale = tensordict.get(loc_key, None), tensordict.get(scale_key, None)
        if loc is None or scale is None or loc.grad_fn is None or loc.shape[:-1] != tensordict.shape:
            return None
        return loc, scale

    @torch.no_grad()
    def state_value(self, tensordict: TensorDictBase, num_samples: int = 4) -> torch.Tensor:
        """V_i(x) for the mixture weights (Eq. 2), with the parameters being trained.

        v1: the V network. v2: ``E_{u~pi}[min_j Q_j(x,u) - alpha log pi(u|x)]``
        estimated with ``num_samples`` actions.
        """
        if self._version == 1:
            value = direct_output(self.__dict__["_caller_value_network"], self.value_network_params, tensordict)
            if value is not None:
                return value
            td = tensordict.select(*self.value_network.in_keys, strict=False)
            with self.value_network_params.to_module(self.value_network, preserve_module_state=False):
                return self.value_network(td).get(self.tensor_keys.value)
        td = tensordict.select(*self.actor_network.in_keys, strict=False)
        with set_exploration_type(ExplorationType.RANDOM), self.actor_network_params.to_module(
            self.actor_network, preserve_module_state=False
        ):
            dist = self.actor_network.get_dist(td)
        values = []
        for _ in range(num_samples):
            action = dist.rsample()
            log_prob = dist.log_prob(action)
            td_q = tensordict.select(*self.qvalue_network.in_keys, strict=False).set(self.tensor_keys.action, action)
            q = self._vmap_qnetworkN0(td_q, self.qvalue_network_params).get(self.tensor_keys.state_action_value)
            values.append(q.min(0)[0] - self._alpha * log_prob.unsqueeze(-1))
        return torch.stack(values).mean(0)

    def state_value_network(self) -> LossStateValue:
        """A TensorDict module writing ``"state_value"`` = :meth:`state_value`, for the mixture."""
        keys = self.value_network.in_keys if self._version == 1 else self.actor_network.in_keys
        return LossStateValue(self, keys)
