"""Deterministic policy gradient with behaviour cloning (paper Alg. 5)."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import LossModule

from crail_torchrl.objectives.bc import BehaviourCloningMixin
from crail_torchrl.objectives.inputs import CheckedInputs
from crail_torchrl.objectives.one_step import OneStepTarget
from crail_torchrl.objectives.calls import BoundNetworks, call, check_loss_function, distance, read
from crail_torchrl.objectives.state_value import LossStateValue

__all__ = ["DDPGBCLoss"]


class DDPGBCLoss(BoundNetworks, OneStepTarget, CheckedInputs, BehaviourCloningMixin, LossModule):
    r"""Deterministic policy gradient plus the paper's behaviour-cloning term; every term computed here.

    - ``loss_value`` (Alg. 5 line 2): ``(Q(x,u) - (r + gamma (1 - terminated) Q(x', pi(x'); theta_bar)))^2``
      with a target Q; ``"l2"`` has no factor 1/2, as in torchrl's ``DDPGLoss``.
    - ``loss_actor`` (Alg. 5 line 4, Eq. 10): ``-Q(x, pi(x))`` with Q held fixed.
    - ``loss_bc``: ``bc_coef * KL(pi_bar(.|x) || pi(.|x))``, where pi is the
      actor's declared exploration density ``tanh(N(mu(x), sigma^2))``
      (``DeterministicActor.exploration_scale``). Its gradient pulls the
      pre-tanh mean towards ``atanh(u)`` of the behaviour actions, weighted
      by ``1 / sigma^2``. It reuses the actor's pass of ``loss_actor``.

    ``state_value`` gives V_i(x) = Q_i(x, pi_i(x)) (section 3.2.3), the value
    the mixture weighs this module by. With ``bc_coef=0`` the terms and their
    gradients equal torchrl's ``DDPGLoss`` (tested). The input batch is only
    read, never written.

    Args:
        actor_network: a :class:`~crail_torchrl.modules.DeterministicActor`
            (or any TensorDict actor writing ``tensor_keys.action``).
        value_network: the Q network.

    Keyword Args:
        loss_function (str): ``"l2"`` (default), ``"smooth_l1"`` or ``"l1"``.
        delay_actor (bool): a target actor for the bootstrap. Defaults to ``False``
            (the online actor, detached), as torchrl's ``DDPGLoss``.
        delay_value (bool): a target Q network. Defaults to ``True``.
        gamma (float): the discount, also set by ``make_value_estimator(gamma=...)``. Defaults to 0.99.
        bc_coef (float): eta >= 0. Defaults to 0.
            A registered buffer, schedulable in torchrl's way (``_schedulable_buffers``):
            ``loss.bc_coef = 0.05`` writes it in place, and ``state_dict`` saves it.
        The BC targets are read from the batch (``tensor_keys.bc_action``; ``add_bc_targets``).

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
    class _AcceptedKeys:
        """Configurable keys.

        Attributes:
            action (NestedKey): the stored action and the actor's output. Defaults to ``"action"``.
            state_action_value (NestedKey): the Q network's output. Defaults to ``"state_action_value"``.
            state_value (NestedKey): where :meth:`state_value_network` writes V(x). Defaults to ``"state_value"``.
            reward (NestedKey): read under ``"next"``. Defaults to ``"reward"``.
            done (NestedKey): read under ``"next"``. Defaults to ``"done"``.
            terminated (NestedKey): read under ``"next"``; stops the bootstrap. Defaults to ``"terminated"``.
            priority (NestedKey): kept for torchrl compatibility (this loss never writes it). Defaults to ``"td_error"``.
            bc_action (NestedKey): precomputed BC target actions. Defaults to ``"bc_action"``.
            bc_log_prob (NestedKey): their behaviour log-probs. Defaults to ``"bc_action_log_prob"``.
            bc_mask (NestedKey): which states carry BC targets (optional). Defaults to ``"bc_mask"``.
        """

        action: NestedKey = "action"
        state_action_value: NestedKey = "state_action_value"
        state_value: NestedKey = "state_value"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        priority: NestedKey = "td_error"
        bc_action: NestedKey = "bc_action"
        bc_log_prob: NestedKey = "bc_action_log_prob"
        bc_mask: NestedKey = "bc_mask"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    online_networks = ("actor_network", "value_network")
    out_keys = ["loss_actor", "loss_value", "pred_value", "target_value", "pred_value_max", "target_value_max",
                "loss_bc", "bc_kl", "bc_cross_entropy"]

    actor_network: TensorDictModule
    actor_network_params: TensorDict
    target_actor_network_params: TensorDict | None
    value_network: TensorDictModule
    value_network_params: TensorDict
    target_value_network_params: TensorDict | None

    def __init__(
        self,
        actor_network: TensorDictModule,
        value_network: TensorDictModule,
        *,
        loss_function: str = "l2",
        delay_actor: bool = False,
        delay_value: bool = True,
        gamma: float = 0.99,
        bc_coef: float = 0.0,
    ) -> None:
        super().__init__()
        self.loss_function = check_loss_function(loss_function)
        self.delay_actor, self.delay_value = delay_actor, delay_value
        self.convert_to_functional(actor_network, "actor_network", create_target_params=delay_actor)
        self.convert_to_functional(value_network, "value_network", create_target_params=delay_value)
        self.gamma = float(gamma)
        self._init_bc(bc_coef)

    # ------------------------------------------------------------ torchrl API
    @property
    def in_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        obs = self._obs_keys()
        return list(dict.fromkeys([keys.action, ("next", keys.reward), ("next", keys.done), ("next", keys.terminated),
                                   *obs, *(("next", k) for k in obs)]))

    # ------------------------------------------------------------ pieces
    def _obs_keys(self) -> list:
        return list(dict.fromkeys([*self.actor_network.in_keys,
                                   *(k for k in self.value_network.in_keys if k != self.tensor_keys.action)]))

    def _act(self, params: TensorDictBase, x: dict) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``(pi(x), pre-tanh loc or None)``: the deterministic action."""
        if params is self.actor_network_params:  # the online actor holds these very tensors
            return self._act_with(self.bound("actor_network"), x)
        with params.to_module(self.actor_network):
            return self._act_with(self.actor_network, x)

    def _act_with(self, actor: TensorDictModuleBase, x: dict) -> tuple[torch.Tensor, torch.Tensor | None]:
        if hasattr(actor, "dist_params"):
            loc, _ = actor.dist_params(x)
            return torch.tanh(loc), loc
        td = TensorDict({k: x[k] for k in actor.in_keys}).auto_batch_size_(1)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return actor(td).get(self.tensor_keys.action), None

    def _q(self, params: TensorDictBase, x: dict, action: torch.Tensor) -> torch.Tensor:
        inputs = {k: (action if k == self.tensor_keys.action else x[k]) for k in self.value_network.in_keys}
        if params is self.value_network_params:
            return call(self.bound("value_network"), None, inputs).squeeze(-1)
        return call(self.value_network, params, inputs).squeeze(-1)

    # ------------------------------------------------------------ the loss
    def required_keys(self) -> list:
        keys, obs = self.tensor_keys, self._obs_keys()
        return [*obs, keys.action, ("next", keys.reward), ("next", keys.terminated), *(("next", k) for k in obs)]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.check_batch(tensordict)  # every key present (named if not), every value finite
        keys, owner = self.tensor_keys, type(self).__name__
        obs = self._obs_keys()
        x = {k: read(tensordict, k, owner) for k in obs}
        u = read(tensordict, keys.action, owner)
        reward = read(tensordict, ("next", keys.reward), owner).squeeze(-1)
        not_terminal = (~read(tensordict, ("next", keys.terminated), owner).squeeze(-1)).to(reward.dtype)

        # Alg. 5 line 2: the TD target with the target networks
        with torch.no_grad():
            next_x = {k: read(tensordict, ("next", k), owner) for k in obs}
            actor_target = self.target_actor_network_params if self.delay_actor else self.actor_network_params.data
            value_target = self.target_value_network_params if self.delay_value else self.value_network_params.data
            next_u, _ = self._act(actor_target, next_x)
            target = reward + self.gamma * not_terminal * self._q(value_target, next_x, next_u)
        pred = self._q(self.value_network_params, x, u)
        loss_value = distance(pred, target, self.loss_function).mean()

        # Alg. 5 line 4 (Eq. 10): the policy term, Q held fixed
        a, loc = self._act(self.actor_network_params, x)
        loss_actor = -self._q(self.value_network_params.detach(), x, a).mean()
        dist_params = None if loc is None else (loc, self.actor_network.exploration_scale)
        pred, target = pred.detach(), target.detach()
        out = {
            "loss_actor": loss_actor,
            "loss_value": loss_value,
            "pred_value": pred.mean(),
            "target_value": target.mean(),
            "pred_value_max": pred.max(),
            "target_value_max": target.max(),
        }
        out.update(self.bc_outputs(tensordict, dist_params, loss_value.device))  # Eq. 6, on the same policy pass
        return TensorDict(out, batch_size=[])

    # ------------------------------------------------------------ the mixture's V_i
    @torch.no_grad()
    def state_value(self, tensordict: TensorDictBase) -> torch.Tensor:
        """V_i(x) = Q_i(x, pi_i(x)) with the parameters being trained, shape ``[*batch, 1]``."""
        x = {k: tensordict.get(k) for k in self._obs_keys()}
        a, _ = self._act(self.actor_network_params, x)
        return self._q(self.value_network_params, x, a).unsqueeze(-1)

    def state_value_network(self) -> LossStateValue:
        """A TensorDict module writing ``"state_value"`` = :meth:`state_value`, for the mixture."""
        return LossStateValue(self, self._obs_keys(), self.tensor_keys.state_value)
