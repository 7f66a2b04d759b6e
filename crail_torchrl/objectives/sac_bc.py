"""Soft actor-critic with behaviour cloning (paper Alg. 4, Eq. 13 to 17)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import LossModule

from crail_torchrl.objectives.bc import BehaviourCloningMixin
from crail_torchrl.objectives.inputs import CheckedInputs
from crail_torchrl.objectives.one_step import OneStepTarget
from crail_torchrl.objectives.calls import BoundNetworks, call, call_ensemble, check_loss_function, distance, read, tanh_normal_rsample
from crail_torchrl.objectives.state_value import LossStateValue

__all__ = ["MIXING_VALUES", "SACBCLoss"]

# what state_value() returns for the mixture weights (Eq. 2)
MIXING_VALUES = ("soft", "no_entropy")


class SACBCLoss(BoundNetworks, OneStepTarget, CheckedInputs, BehaviourCloningMixin, LossModule):
    r"""Soft actor-critic plus the paper's behaviour-cloning term; every term computed here.

    - ``loss_qvalue`` (Eq. 13): ``Q_j(x,u)`` against ``r + gamma (1 - terminated) V(x'; psi_bar)``
      with the target V network (v1, the paper's SAC), or, without a
      ``value_network`` (v2), against ``min_j Q_j(x', u'; theta_bar) - alpha log pi(u'|x')``, ``u' ~ pi``.
      In v1 with several Q networks each one trains on its own share of the
      batch, as in torchrl's ``SACLoss``.
    - ``loss_value`` (v1 only, Eq. 14): ``V(x)`` against
      ``min_j Q_j(x,u; theta_bar) - alpha log pi(u|x)``, ``u ~ pi``.
    - ``loss_actor`` (Eq. 15): ``E[alpha log pi(u|x) - min_j Q_j(x,u)]``, ``u ~ pi`` reparameterised.
    - ``loss_bc`` (Eq. 16): ``bc_coef * KL(pi_bar(.|x) || pi(.|x))``, ``u ~ pi_bar`` at replay
      states. ``loss_actor + loss_bc`` is Eq. 17. It reuses the actor's pass of ``loss_actor``.
      With ``bc_relative=True``, ``loss_actor`` is divided by the batch's mean ``|min_j Q_j(x,u)|``
      (held fixed, ``q_scale``), as torchrl's ``TD3BCLoss`` weighs its policy term, so that ``bc_coef``
      weighs the KL against a policy term of unit scale whatever the returns' scale (TD3+BC's
      ``alpha`` of 2.5 is ``bc_coef = 0.4``); a deviation from Eq. 17, which weighs them as they are.
    - ``loss_alpha``: the temperature loss ``-log alpha (log pi + target_entropy)``
      (the paper fixes alpha; pass ``fixed_alpha=True`` to do the same).

    With ``bc_coef=0`` the terms and their gradients equal torchrl's
    ``SACLoss`` on the same parameters, batch and random draws (tested). The
    input batch is only read, never written.

    The paper's alpha is an inverse temperature (Eq. 8, reward + H / alpha);
    ours (and torchrl's) multiplies the entropy, so ``alpha = 1 / alpha_paper``.

    Args:
        actor_network: a stochastic actor: one with ``dist_params(td) -> (loc, scale)``
            (:class:`~crail_torchrl.modules.StochasticActor`,
            :class:`~crail_torchrl.modules.StateDependentActor`), or any torchrl
            ``ProbabilisticActor`` with a ``TanhNormal``.
        qvalue_network: the Q network; ``num_qvalue_nets`` copies are trained.
        value_network (optional): the V network. Given: the paper's SAC with V
            and target V (torchrl's v1). ``None``: SAC v2.

    Keyword Args:
        num_qvalue_nets (int): Q networks (min over them). Defaults to 2 (torchrl's default).
        loss_function (str): ``"smooth_l1"`` (torchrl's default), ``"l2"`` or ``"l1"``.
        alpha_init (float): initial temperature. Defaults to 1.
        min_alpha, max_alpha (float, optional): clamp of the temperature.
        fixed_alpha (bool): keep alpha at ``alpha_init``. Defaults to ``False``.
        target_entropy (float or "auto"): ``"auto"`` is minus the action size.
        delay_qvalue (bool): target Q networks. Defaults to ``True``. v1 always has a target V.
        gamma (float): the discount, also set by ``make_value_estimator(gamma=...)``. Defaults to 0.99.
        mixing_value (str): what :meth:`state_value` returns for the mixture
            weights: ``"soft"`` (the soft value, with its entropy bonus) or
            ``"no_entropy"`` (the soft value less ``alpha * H / (1 - gamma)``,
            ``H`` the running mean of the policy's entropy at replay states).
            Defaults to ``"soft"``.
        bc_coef (float): eta >= 0 (Eq. 17). Defaults to 0.
            A registered buffer, schedulable in torchrl's way (``_schedulable_buffers``):
            ``loss.bc_coef = 0.05`` writes it in place, and ``state_dict`` saves it.
        bc_relative (bool): divide the policy term by its batch's mean ``|Q|`` (above). Defaults to ``False``
            (Eq. 17).
        The BC targets are read from the batch (``tensor_keys.bc_action``; ``add_bc_targets``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from crail_torchrl.modules import make_actor, make_critic
        >>> from crail_torchrl.objectives import SACBCLoss, add_bc_targets
        >>> spec = Bounded(-1.0, 1.0, (2,))
        >>> actor = make_actor("RBF", "stochastic", 3, spec)
        >>> demo = make_actor("RBF", "stochastic", 3, spec)
        >>> loss = SACBCLoss(actor, make_critic("RBF", "Q", 3, 2), make_critic("RBF", "V", 3),
        ...                  bc_coef=0.5)
        >>> data = TensorDict({
        ...     "observation": torch.randn(8, 3), "action": spec.rand((8,)),
        ...     ("next", "observation"): torch.randn(8, 3), ("next", "reward"): torch.randn(8, 1),
        ...     ("next", "done"): torch.zeros(8, 1, dtype=torch.bool),
        ...     ("next", "terminated"): torch.zeros(8, 1, dtype=torch.bool)}, [8])
        >>> out = loss(add_bc_targets(data, demo, keys=loss.tensor_keys))  # u ~ demo at the replay states
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_alpha', 'loss_bc', 'loss_qvalue', 'loss_value']
        >>> sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys.

        Attributes:
            action (NestedKey): the stored action. Defaults to ``"action"``.
            value (NestedKey): the V network's output. Defaults to ``"state_value"``.
            state_action_value (NestedKey): the Q network's output. Defaults to ``"state_action_value"``.
            log_prob (NestedKey): the actor's log-prob output. Defaults to ``"action_log_prob"``.
            reward (NestedKey): read under ``"next"``. Defaults to ``"reward"``.
            done (NestedKey): read under ``"next"``. Defaults to ``"done"``.
            terminated (NestedKey): read under ``"next"``; stops the bootstrap. Defaults to ``"terminated"``.
            priority (NestedKey): kept for torchrl compatibility (this loss never writes it). Defaults to ``"td_error"``.
            bc_action (NestedKey): precomputed BC target actions. Defaults to ``"bc_action"``.
            bc_log_prob (NestedKey): their behaviour log-probs. Defaults to ``"bc_action_log_prob"``.
            bc_mask (NestedKey): which states carry BC targets (optional). Defaults to ``"bc_mask"``.
        """

        action: NestedKey = "action"
        value: NestedKey = "state_value"
        state_action_value: NestedKey = "state_action_value"
        log_prob: NestedKey = "action_log_prob"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        priority: NestedKey = "td_error"
        bc_action: NestedKey = "bc_action"
        bc_log_prob: NestedKey = "bc_action_log_prob"
        bc_mask: NestedKey = "bc_mask"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    actor_network: TensorDictModule
    actor_network_params: TensorDict
    target_actor_network_params: TensorDict | None
    value_network: TensorDictModule | None
    value_network_params: TensorDict | None
    target_value_network_params: TensorDict | None
    qvalue_network: TensorDictModule
    qvalue_network_params: TensorDict
    target_qvalue_network_params: TensorDict | None

    def __init__(
        self,
        actor_network: TensorDictModule,
        qvalue_network: TensorDictModule,
        value_network: TensorDictModule | None = None,
        *,
        num_qvalue_nets: int = 2,
        loss_function: str = "smooth_l1",
        alpha_init: float = 1.0,
        min_alpha: float | None = None,
        max_alpha: float | None = None,
        fixed_alpha: bool = False,
        target_entropy: float | str = "auto",
        delay_qvalue: bool = True,
        gamma: float = 0.99,
        mixing_value: str = "soft",
        bc_coef: float = 0.0,
        bc_relative: bool = False,
    ) -> None:
        super().__init__()
        if not isinstance(bc_relative, bool):
            raise TypeError(f"bc_relative must be True or False, got {bc_relative!r}.")
        self.bc_relative = bc_relative
        if int(num_qvalue_nets) < 1:
            raise ValueError(f"num_qvalue_nets must be >= 1, got {num_qvalue_nets!r}.")
        if mixing_value not in MIXING_VALUES:
            raise ValueError(f"Unknown mixing_value {mixing_value!r}; valid: {list(MIXING_VALUES)}.")
        if not alpha_init > 0:
            raise ValueError(f"alpha_init must be > 0, got {alpha_init!r}.")
        self.loss_function = check_loss_function(loss_function)
        self.num_qvalue_nets = int(num_qvalue_nets)
        self.version = 1 if value_network is not None else 2
        self.convert_to_functional(actor_network, "actor_network")
        self.online_networks = ("actor_network",) if value_network is None else ("actor_network", "value_network")
        if value_network is not None:
            self.convert_to_functional(value_network, "value_network", create_target_params=True)
        self.convert_to_functional(
            qvalue_network, "qvalue_network", self.num_qvalue_nets, create_target_params=delay_qvalue
        )
        self.delay_qvalue = delay_qvalue
        self.fixed_alpha = fixed_alpha
        log_alpha = torch.tensor(math.log(alpha_init))
        if fixed_alpha:
            self.register_buffer("log_alpha", log_alpha)
        else:
            self.log_alpha = torch.nn.Parameter(log_alpha)
        self.log_alpha_bounds = (
            -math.inf if min_alpha is None else math.log(min_alpha),
            math.inf if max_alpha is None else math.log(max_alpha),
        )
        if target_entropy == "auto":
            spec = getattr(actor_network, "spec", None)
            if spec is not None and hasattr(spec, "keys"):
                spec = spec.get("action", None)
            if spec is None:
                raise ValueError("target_entropy='auto' needs an actor with an action spec; pass target_entropy=.")
            target_entropy = -float(spec.shape[-1:].numel())
        self.register_buffer("target_entropy", torch.tensor(float(target_entropy)))
        self.mixing_value = mixing_value
        # running mean of the policy entropy at replay states, for mixing_value="no_entropy"
        self.register_buffer("entropy_mean", torch.tensor(float("nan")))
        self.gamma = float(gamma)
        self._init_bc(bc_coef)

    # ------------------------------------------------------------ torchrl API
    @property
    def in_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        actor_in = list(self.actor_network.in_keys)
        out = [keys.action, ("next", keys.reward), ("next", keys.done), ("next", keys.terminated),
               *actor_in, *(("next", k) for k in actor_in), *self._obs_keys(self.qvalue_network)]
        if self.version == 1:
            out += [*self._value_in_keys, *(("next", k) for k in self._value_in_keys)]
        return list(dict.fromkeys(out))

    @property
    def out_keys(self) -> list[str]:
        keys = ["loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy"]
        if self.version == 1:
            keys.append("loss_value")
        if self.bc_relative:
            keys.append("q_scale")
        return keys + ["loss_bc", "bc_kl", "bc_cross_entropy"]

    # ------------------------------------------------------------ pieces
    @property
    def alpha(self) -> torch.Tensor:
        """The current temperature (detached)."""
        return self.log_alpha.detach().clamp(*self.log_alpha_bounds).exp()

    @property
    def _value_in_keys(self) -> list:
        """The V network's in_keys (v1), or none (v2)."""
        network = self.value_network if self.version == 1 else None  # v2 has no value_network attribute
        return [] if network is None else list(network.in_keys)

    def _obs_keys(self, qnet: TensorDictModule) -> list:
        return [k for k in qnet.in_keys if k != self.tensor_keys.action]

    def _policy(self, params: TensorDictBase, states: TensorDictBase | dict) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Pre-tanh ``(loc, scale)`` at ``states``, or ``None`` for an actor without ``dist_params``."""
        if not hasattr(self.actor_network, "dist_params"):
            return None
        if params is self.actor_network_params:  # the online actor holds these very tensors
            return self.bound("actor_network").dist_params(states)
        with params.to_module(self.actor_network):
            return self.actor_network.dist_params(states)

    def _sample(
        self, params: TensorDictBase, states: TensorDictBase | dict
    ) -> tuple[torch.Tensor, torch.Tensor, tuple[torch.Tensor, torch.Tensor] | None]:
        """``u ~ pi(.|x)`` (reparameterised), ``log pi(u|x)`` and the ``(loc, scale)`` used."""
        dist_params = self._policy(params, states)
        if dist_params is not None:
            return (*tanh_normal_rsample(*dist_params), dist_params)
        td = TensorDict({k: states[k] for k in self.actor_network.in_keys}, batch_size=[])
        with params.to_module(self.actor_network), set_exploration_type(ExplorationType.RANDOM):
            dist = self.actor_network.get_dist(td.auto_batch_size_(1))
            action = dist.rsample()
            return action, dist.log_prob(action), None

    def _q(self, params: TensorDictBase, obs: dict, action: torch.Tensor, batched_inputs: bool = False) -> torch.Tensor:
        """``[n, *batch]`` Q values of the ``n`` Q networks."""
        inputs = {**obs, self.tensor_keys.action: action}
        return call_ensemble(self.qvalue_network, params, inputs, batched_inputs).squeeze(-1)

    # ------------------------------------------------------------ the loss
    def required_keys(self) -> list:
        keys, actor_in, q_obs = self.tensor_keys, self.actor_network.in_keys, self._obs_keys(self.qvalue_network)
        state = list(dict.fromkeys([*actor_in, *q_obs, *self._value_in_keys]))
        following = self._value_in_keys if self.version == 1 else dict.fromkeys([*actor_in, *q_obs])
        return [*state, keys.action, ("next", keys.reward), ("next", keys.terminated), *(("next", k) for k in following)]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.check_batch(tensordict)  # every key present (named if not), every value finite
        keys, owner = self.tensor_keys, type(self).__name__
        actor_in = self.actor_network.in_keys
        q_obs_keys = self._obs_keys(self.qvalue_network)
        state_keys = list(dict.fromkeys([*actor_in, *q_obs_keys, *self._value_in_keys]))
        x = {k: read(tensordict, k, owner) for k in state_keys}
        u = read(tensordict, keys.action, owner)
        reward = read(tensordict, ("next", keys.reward), owner).squeeze(-1)
        not_terminal = (~read(tensordict, ("next", keys.terminated), owner).squeeze(-1)).to(reward.dtype)
        alpha = self.alpha
        n = self.num_qvalue_nets
        target_q_params = self.target_qvalue_network_params if self.delay_qvalue else self.qvalue_network_params.data

        # Eq. 13: the soft Bellman target
        with torch.no_grad():
            if self.version == 1:
                next_x = {k: read(tensordict, ("next", k), owner) for k in self._value_in_keys}
                next_v = call(self.value_network, self.target_value_network_params, next_x).squeeze(-1)
            else:
                next_x = {k: read(tensordict, ("next", k), owner) for k in dict.fromkeys([*actor_in, *q_obs_keys])}
                next_u, next_log_prob, _ = self._sample(self.actor_network_params, next_x)
                next_q = self._q(target_q_params, {k: next_x[k] for k in q_obs_keys}, next_u)
                next_v = (next_q - alpha * next_log_prob).min(0)[0]
            target = reward + self.gamma * not_terminal * next_v
        q_obs = {k: x[k] for k in q_obs_keys}
        if self.version == 1 and n > 1:  # each Q network trains on its share of the batch, as torchrl does
            if u.shape[0] % n:
                raise ValueError(f"batch size {u.shape[0]} is not divisible by num_qvalue_nets={n}.")
            chunks = {k: v.reshape(n, -1, *v.shape[1:]) for k, v in q_obs.items()}
            pred = self._q(self.qvalue_network_params, chunks, u.reshape(n, -1, *u.shape[1:]), batched_inputs=True)
            loss_qvalue = distance(pred, target.reshape(n, -1), self.loss_function).mean()
        else:
            pred = self._q(self.qvalue_network_params, q_obs, u)
            loss_qvalue = distance(pred, target.expand_as(pred), self.loss_function).sum(0).mean()
        out = {"loss_qvalue": loss_qvalue}

        # one policy pass at x serves Eq. 14, Eq. 15 and the BC term (each draws its own noise)
        dist_params = self._policy(self.actor_network_params, x)

        # Eq. 14: V against the soft value of a fresh action, with the target Q networks
        if self.version == 1:
            pred_v = call(self.bound("value_network"), None, {k: x[k] for k in self._value_in_keys})
            with torch.no_grad():  # the detached actor
                if dist_params is None:
                    v_u, v_log_prob, _ = self._sample(self.actor_network_params, x)
                else:
                    v_u, v_log_prob = tanh_normal_rsample(*(t.detach() for t in dist_params))
                target_v = self._q(target_q_params, q_obs, v_u).min(0)[0] - alpha * v_log_prob
            out["loss_value"] = distance(pred_v.squeeze(-1), target_v, self.loss_function).mean()

        # Eq. 15: the policy term, against the current Q networks held fixed
        if dist_params is None:
            a, log_prob, _ = self._sample(self.actor_network_params, x)
        else:
            a, log_prob = tanh_normal_rsample(*dist_params)
        min_q = self._q(self.qvalue_network_params.detach(), q_obs, a).min(0)[0]
        out["loss_actor"] = (alpha * log_prob - min_q).mean()
        if self.bc_relative:  # TD3+BC's lambda: the policy term at unit scale, so bc_coef is free of the returns' scale
            out["q_scale"] = min_q.detach().abs().mean().clamp_min(1e-6)
            out["loss_actor"] = out["loss_actor"] / out["q_scale"]
        log_prob = log_prob.detach()
        out["loss_alpha"] = (-self.log_alpha * (log_prob + self.target_entropy)).mean()
        out["alpha"] = alpha
        out["entropy"] = -log_prob.mean()
        self._track_entropy(out["entropy"])
        # Eq. 16-17: the BC term, on the same policy pass
        out.update(self.bc_outputs(tensordict, dist_params, loss_qvalue.device))
        return TensorDict(out, batch_size=[])

    @torch.no_grad()
    def _track_entropy(self, entropy: torch.Tensor, rate: float = 0.01) -> None:
        if self.mixing_value != "no_entropy":
            return
        if torch.isnan(self.entropy_mean):
            self.entropy_mean.copy_(entropy)
        else:
            self.entropy_mean.lerp_(entropy, rate)

    # ------------------------------------------------------------ the mixture's V_i
    @torch.no_grad()
    def state_value(self, tensordict: TensorDictBase, num_samples: int = 4) -> torch.Tensor:
        """V_i(x) for the mixture weights (Eq. 2), with the parameters being trained, ``[*batch, 1]``.

        v1: the V network. v2: ``E_{u~pi}[min_j Q_j(x,u) - alpha log pi(u|x)]`` estimated
        with ``num_samples`` actions. With ``mixing_value="no_entropy"`` the entropy
        bonus ``alpha * H / (1 - gamma)`` is taken out (``H``: the running mean
        entropy at replay states; nothing is taken out before the first update).
        """
        if self.version == 1:
            value = call(self.bound("value_network"), None, {k: tensordict.get(k) for k in self._value_in_keys})
        else:
            x = {k: tensordict.get(k) for k in dict.fromkeys([*self.actor_network.in_keys, *self._obs_keys(self.qvalue_network)])}
            q_obs = {k: x[k] for k in self._obs_keys(self.qvalue_network)}
            values = []
            for _ in range(num_samples):
                a, log_prob, _ = self._sample(self.actor_network_params, x)
                values.append(self._q(self.qvalue_network_params, q_obs, a).min(0)[0] - self.alpha * log_prob)
            value = torch.stack(values).mean(0).unsqueeze(-1)
        if self.mixing_value == "no_entropy" and not torch.isnan(self.entropy_mean):
            value = value - self.alpha * self.entropy_mean / (1 - self.gamma)
        return value

    def state_value_network(self) -> LossStateValue:
        """A TensorDict module writing ``"state_value"`` = :meth:`state_value`, for the mixture."""
        if self.version == 1:
            keys = self._value_in_keys
        else:
            keys = list(dict.fromkeys([*self.actor_network.in_keys, *self._obs_keys(self.qvalue_network)]))
        return LossStateValue(self, keys)
