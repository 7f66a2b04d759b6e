"""The behaviour-cloning term shared by every CRAIL loss (Eq. 5 and Eq. 16).

    J_BC(phi_i, x) = KL(pi_bar(.|x) || pi_i(.|x))
                   = E_{u ~ pi_bar(.|x)} [log pi_bar(u|x) - log pi_i(u|x)]

It is estimated with actions drawn from the behaviour policy at replay
states, with no extra environment interaction (Alg. 3 line 3, Alg. 4 line 5).
Only ``log pi_i`` depends on the module's parameters, so the gradient is that
of the cross-entropy ``-E[log pi_i(u|x)]``; ``log pi_bar`` only makes the
reported value a KL.

The loss only reads its targets, from its batch: ``tensor_keys.bc_action`` (and optionally
``tensor_keys.bc_log_prob``; without it the loss reports a cross-entropy, not a KL). A boolean
``tensor_keys.bc_mask`` of the batch's shape, when present, says which states carry targets: the
KL is then averaged over those states only (the learner's ``bc_states`` option). The targets are
drawn in one place, :mod:`crail_torchrl.objectives.bc_targets`: by the CRAIL learner once per batch
for every loss that trains on it, and in a pipeline of your own by
:func:`~crail_torchrl.objectives.add_bc_targets` (a mixture, a demonstrator, any policy).
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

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

    def _init_bc(self, bc_coef: float) -> None:
        self.register_buffer("bc_coef", torch.tensor(check_coef("bc_coef", bc_coef)))
        set_unregistered(self, "_bc_active", self.bc_coef.item() > 0)
        self.register_load_state_dict_post_hook(_refresh_bc_active)
        self.register_load_state_dict_pre_hook(_keep_bc_coef_if_absent)

    def _assign(self, name: str, value: Any) -> tuple[bool, Any]:
        if name == "bc_coef" and "bc_coef" in get_unregistered(self, "_buffers", {}):
            value = check_coef("bc_coef", value.item() if torch.is_tensor(value) else value)
            set_unregistered(self, "_bc_active", value > 0)
        return False, value

    @property
    def bc_active(self) -> bool:
        """Whether ``bc_coef`` > 0: the BC term is computed (a Python bool, read without a device sync)."""
        return get_unregistered(self, "_bc_active", False)

    def _bc_targets(self, states: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The batch's BC actions ``[1, *batch, d]`` and their log-probs ``[1, *batch]`` (or ``None``)."""
        keys = self.tensor_keys
        if keys.bc_action not in states.keys(True):
            raise KeyError(
                f"{type(self).__name__}: bc_coef={self.bc_coef.item()} > 0 needs BC targets under {keys.bc_action!r} "
                f"in the batch: batch = add_bc_targets(batch, policy, keys=loss.tensor_keys) "
                f"(crail_torchrl.objectives; policy: a mixture's as_stepwise(), a demonstrator), or set bc_coef=0."
            )
        action = states.get(keys.bc_action).unsqueeze(0)
        log_prob = states.get(keys.bc_log_prob, None)
        return action, (None if log_prob is None else log_prob.unsqueeze(0))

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
