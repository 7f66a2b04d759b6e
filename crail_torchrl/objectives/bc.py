"""The behaviour-cloning term shared by every CRAIL loss (Eq. 5 and Eq. 16).

    J_BC(phi_i, x) = KL(pi_bar(.|x) || pi_i(.|x))
                   = E_{u ~ pi_bar(.|x)} [log pi_bar(u|x) - log pi_i(u|x)]

It is estimated with actions drawn from the behaviour policy at replay
states, with no extra environment interaction (Alg. 3 line 3, Alg. 4 line 5).
Only ``log pi_i`` depends on the module's parameters, so the gradient is that
of the cross-entropy ``-E[log pi_i(u|x)]``; ``log pi_bar`` only makes the
reported value a KL.

The targets come from one of two places:

- precomputed targets under ``tensor_keys.bc_action`` (and optionally
  ``tensor_keys.bc_log_prob``) in the batch, for a behaviour policy of your
  own, a demonstrator say, or to share one sample among several losses
  (the CRAIL learner does). When present they are used. A boolean
  ``tensor_keys.bc_mask`` of the batch's shape, when present, says which
  states carry targets: the KL is then averaged over those states only
  (the learner's ``bc_states`` option);
- otherwise a behaviour-policy module given to the loss (``behaviour_policy=``): any
  TensorDict module that, under ``ExplorationType.RANDOM``, writes an
  ``"action"`` and, ideally, its ``"action_log_prob"``, such as
  :class:`~crail_torchrl.modules.MixtureActor`. The loss samples from it.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from crail_torchrl.compat import AssignmentHook, get_unregistered, set_unregistered
from crail_torchrl.modules.densities import ACTION_EPS, squashed_normal_log_prob
from crail_torchrl.utils import check_coef

__all__ = ["BehaviourCloningMixin", "actor_log_density", "actor_log_density_and_params", "check_coef"]


def _refresh_bc_active(loss: BehaviourCloningMixin, incompatible_keys: Any) -> None:
    set_unregistered(loss, "_bc_active", loss.bc_coef.item() > 0)  # bc_coef was restored in place


def _keep_bc_coef_if_absent(loss: BehaviourCloningMixin, state_dict: dict[str, Any], prefix: str, *args: Any) -> None:
    """A state dict saved when ``bc_coef`` was a plain attribute (not saved): keep the current value."""
    state_dict.setdefault(prefix + "bc_coef", loss.bc_coef.detach().clone())


def actor_log_density(actor: TensorDictModuleBase, tensordict: TensorDictBase, action: torch.Tensor) -> torch.Tensor:
    """``log pi(u|x)`` of ``actor`` at ``action``.

    ``action`` may carry extra leading sample dimensions ``[K, *batch, d]``;
    the actor runs once on the states of ``tensordict`` (batch ``[*batch]``).
    Our actors expose ``dist_params``; any other ``ProbabilisticActor`` is
    evaluated through ``get_dist(...).log_prob`` with the action clamped
    strictly inside (-1, 1).
    """
    return actor_log_density_and_params(actor, tensordict, action)[0]


def actor_log_density_and_params(
    actor: TensorDictModuleBase, tensordict: TensorDictBase, action: torch.Tensor
) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor | float] | None]:
    """:func:`actor_log_density` and the actor's pre-tanh ``(loc, scale)``, flattened to
    ``[N, d]`` for the BC term (``None`` for an actor without ``dist_params``)."""
    if hasattr(actor, "dist_params"):
        loc, scale = actor.dist_params(tensordict)
        d = loc.shape[-1]
        flat = (loc.reshape(-1, d), scale.reshape(-1, d) if torch.is_tensor(scale) else scale)
        return squashed_normal_log_prob(loc, scale, action), flat
    dist = actor.get_dist(tensordict)
    return dist.log_prob(action.clamp(-1 + ACTION_EPS, 1 - ACTION_EPS)), None


if TYPE_CHECKING:  # what the mixin reads from the LossModule it is mixed into
    from torchrl.objectives import LossModule as _LossBase
else:
    _LossBase = AssignmentHook  # an nn.Module at run time; mypy reads the LossModule it is mixed into


class BehaviourCloningMixin(_LossBase):
    """Adds the BC term to a ``LossModule``; the one place it is implemented.

    A loss that mixes this in calls :meth:`_init_bc` in its constructor and
    :meth:`add_bc_term` at the end of its forward, and declares ``bc_action``
    and ``bc_log_prob`` in its ``_AcceptedKeys``.
    """

    # torchrl's convention: ``loss.bc_coef = 0.05`` writes into the registered buffer in place
    # (device and dtype kept), so a schedule can change it during training and checkpoints save it
    _schedulable_buffers = frozenset({"bc_coef"})
    bc_coef: torch.Tensor
    tensor_keys: Any
    actor_network: Any
    actor_network_params: Any

    def _init_bc(self, bc_coef: float, behaviour_policy: TensorDictModuleBase | None, bc_num_samples: int) -> None:
        self.register_buffer("bc_coef", torch.tensor(check_coef("bc_coef", bc_coef)))
        set_unregistered(self, "_bc_active", self.bc_coef.item() > 0)
        self.register_load_state_dict_post_hook(_refresh_bc_active)
        self.register_load_state_dict_pre_hook(_keep_bc_coef_if_absent)
        if int(bc_num_samples) < 1:
            raise ValueError(f"bc_num_samples must be an integer >= 1, got {bc_num_samples!r}.")
        self.bc_num_samples = int(bc_num_samples)
        self.set_behaviour_policy(behaviour_policy)

    def _assign(self, name: str, value: Any) -> tuple[bool, Any]:
        if name == "behaviour_policy":  # a module assigned here must not become a submodule of the loss
            self.set_behaviour_policy(value)
            return True, value
        if name == "bc_coef" and "bc_coef" in get_unregistered(self, "_buffers", {}):
            value = check_coef("bc_coef", value.item() if torch.is_tensor(value) else value)
            set_unregistered(self, "_bc_active", value > 0)
        return False, value

    @property
    def bc_active(self) -> bool:
        """Whether ``bc_coef`` > 0: the BC term is computed (a Python bool, read without a device sync)."""
        return get_unregistered(self, "_bc_active", False)

    @property
    def behaviour_policy(self) -> TensorDictModuleBase | None:
        """The module the BC targets are sampled from (``None``: read them from the batch).

        Assign it (``loss.behaviour_policy = mixture``) or pass it to the constructor; see
        :meth:`set_behaviour_policy`.
        """
        return get_unregistered(self, "_behaviour_policy")

    def set_behaviour_policy(self, module: TensorDictModuleBase | None) -> None:
        """Sets the behaviour policy the BC targets are sampled from.

        It is kept out of the ``nn.Module`` registry: it holds the other
        modules' parameters, which this loss must neither own nor train.

        Raises:
            TypeError: if ``module`` is neither ``None`` nor a TensorDict module (with ``in_keys``).
        """
        if module is not None and not (callable(module) and hasattr(module, "in_keys")):
            raise TypeError(
                f"{type(self).__name__}.behaviour_policy must be a TensorDict module (with in_keys) that writes "
                f"'action' and 'action_log_prob', or None; got {type(module).__name__}."
            )
        set_unregistered(self, "_behaviour_policy", module)

    def _bc_targets(self, states: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Actions ``[K, *batch, d]`` from the behaviour policy and their log-probs ``[K, *batch]``."""
        keys = self.tensor_keys
        policy = self.behaviour_policy
        if keys.bc_action in states.keys(True):  # precomputed targets win over sampling
            action = states.get(keys.bc_action).unsqueeze(0)
            log_prob = states.get(keys.bc_log_prob, None)
            return action, (None if log_prob is None else log_prob.unsqueeze(0))
        if policy is not None:
            k = self.bc_num_samples
            td = states.select(*policy.in_keys, strict=False)
            td = td.unsqueeze(0).expand(k, *td.batch_size).clone()
            with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
                td = policy(td)
            return td.get("action"), td.get("action_log_prob", None)
        raise KeyError(
            f"{type(self).__name__}: bc_coef={self.bc_coef.item()} > 0 needs BC targets: set loss.behaviour_policy = "
            f"<a mixture or demonstrator> (or make_mixture(...)), or put behaviour actions under {keys.bc_action!r} "
            f"in the batch."
        )

    def _bc_mean(self, states: TensorDictBase) -> Callable[[torch.Tensor], torch.Tensor]:
        """The mean over the states that carry BC targets: all of them, or those of
        ``tensor_keys.bc_mask`` (``[*batch]``, True where the targets hold) when the batch has one."""
        key = getattr(self.tensor_keys, "bc_mask", None)
        mask = None if key is None else states.get(key, None)
        if mask is None:
            return torch.mean
        weight = mask.to(torch.get_default_dtype())

        def masked_mean(x: torch.Tensor) -> torch.Tensor:  # x: [K, *batch], K samples per state
            return (x * weight).sum() / (weight.sum().clamp_min(1.0) * (x.numel() // weight.numel()))

        return masked_mean

    def bc_term(
        self,
        states: TensorDictBase,
        actor: TensorDictModuleBase,
        actor_params: TensorDictBase,
        dist_params: tuple[torch.Tensor, torch.Tensor | float] | None = None,
    ) -> dict[str, torch.Tensor]:
        """The weighted BC loss and its diagnostics.

        Args:
            states (TensorDictBase): replay states (batch ``[*batch]``).
            actor: the module's actor (stateless copy inside the loss).
            actor_params (TensorDictParams): the parameters to evaluate it with.
            dist_params (tuple, optional): the actor's pre-tanh ``(loc, scale)``
                at ``states`` (batch ``[*batch, d]``), already computed (with their graph) by the
                loss's own term; saves a second forward and backward of the
                policy. Without it the actor is run again.

        Returns:
            a dict with ``"loss_bc"`` = ``bc_coef * KL`` (or ``bc_coef *``
            cross-entropy when the behaviour log-probs are unknown),
            ``"bc_cross_entropy"`` and, when known, ``"bc_kl"``.
        """
        action, behaviour_log_prob = self._bc_targets(states)
        if dist_params is not None:
            loc, scale = dist_params
            log_prob = squashed_normal_log_prob(loc, scale, action.detach())
        else:
            with actor_params.to_module(actor, preserve_module_state=False):
                log_prob = actor_log_density(actor, states, action.detach())
        mean = self._bc_mean(states)
        cross_entropy = -mean(log_prob)
        out = {"bc_cross_entropy": cross_entropy.detach()}
        if behaviour_log_prob is not None:
            kl = mean(behaviour_log_prob.detach()) + cross_entropy
            out["bc_kl"] = kl.detach()
        else:
            kl = cross_entropy
        out["loss_bc"] = self.bc_coef * kl
        return out

    def add_bc_term(
        self, out: TensorDictBase, states: TensorDictBase, dist_params: tuple[torch.Tensor, torch.Tensor | float] | None = None
    ) -> TensorDictBase:
        """Adds :meth:`bc_term` of the loss's own actor to the loss output ``out``.

        With ``bc_coef == 0`` nothing is computed and ``loss_bc`` is a constant 0,
        so the loss is exactly its base algorithm. ``dist_params``: see :meth:`bc_term`.
        """
        out.update(self.bc_outputs(states, dist_params, out["loss_actor"].device))
        return out

    def bc_outputs(
        self,
        states: TensorDictBase,
        dist_params: tuple[torch.Tensor, torch.Tensor | float] | None = None,
        device: torch.device | str | None = None,
    ) -> dict[str, torch.Tensor]:
        """:meth:`bc_term` of the loss's own actor, or ``{"loss_bc": 0}`` when ``bc_coef == 0``."""
        if self.bc_active:
            return self.bc_term(states, self.actor_network, self.actor_network_params, dist_params)
        return {"loss_bc": torch.zeros((), device=device)}
