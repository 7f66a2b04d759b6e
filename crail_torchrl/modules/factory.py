"""Builds any actor or critic from any of the paper's approximators."""
from __future__ import annotations

from typing import Any

from torchrl.data import Bounded

from crail_torchrl.modules.actors import DeterministicActor, StateDependentActor, StochasticActor
from crail_torchrl.modules.critics import ActionValueCritic, StateValueCritic
from crail_torchrl.networks import ApproximatorSpec, make_approximator

__all__ = ["ACTOR_KINDS", "make_actor", "make_critic"]

ACTOR_KINDS = ("stochastic", "state_dependent", "deterministic")


def make_actor(
    preset: str | ApproximatorSpec, kind: str, obs_dim: int, action_spec: Bounded, **kwargs: Any
) -> StochasticActor | DeterministicActor | StateDependentActor:
    """An actor whose policy network is ``preset``'s ``"pi"`` approximator.

    Args:
        preset: ``"NN"``, ``"RBF"``, ``"BASE"``, ``"WIDE"``, ``"DEEP"`` or an ``ApproximatorSpec``.
        kind (str): ``"stochastic"`` (the paper's SAC and REINFORCE: global log-std),
            ``"state_dependent"`` (modern SAC: the std is an output of the network)
            or ``"deterministic"`` (DPG).
        obs_dim (int): observation size.
        action_spec (Bounded): the env's action spec, in [-1, 1].
        **kwargs: passed to the actor (``init_log_std``, ``exploration_scale``, ``in_keys``).

    Examples:
        >>> from torchrl.data import Bounded
        >>> from crail_torchrl.modules import make_actor
        >>> actor = make_actor("RBF", "deterministic", 17, Bounded(-1.0, 1.0, (6,)), exploration_scale=0.2)
        >>> actor.exploration_scale
        0.2
    """
    if kind not in ACTOR_KINDS:
        raise ValueError(f"Unknown actor kind {kind!r}; valid kinds: {list(ACTOR_KINDS)}.")
    outputs = action_spec.shape[-1] * (2 if kind == "state_dependent" else 1)  # loc and scale
    net = make_approximator(preset, "pi", obs_dim, outputs)
    cls = {"stochastic": StochasticActor, "state_dependent": StateDependentActor, "deterministic": DeterministicActor}[kind]
    return cls(net, action_spec, **kwargs)


def make_critic(
    preset: str | ApproximatorSpec, role: str, obs_dim: int, action_dim: int | None = None, *, outputs: int = 1
) -> StateValueCritic | ActionValueCritic:
    """``V(x)`` (``role="V"``) or ``Q(x, u)`` (``role="Q"``, needs ``action_dim``) from ``preset``, with
    ``outputs`` values (one per head, for example one per module for the arbiter's ``bootstrap="module"``)."""
    if isinstance(outputs, bool) or not isinstance(outputs, int) or outputs < 1:
        raise ValueError(f"outputs must be an integer >= 1, got {outputs!r}.")
    if role == "V":
        return StateValueCritic(make_approximator(preset, "V", obs_dim, outputs))
    if role == "Q":
        if action_dim is None:
            raise ValueError("role='Q' needs action_dim.")
        return ActionValueCritic(make_approximator(preset, "Q", obs_dim + action_dim, outputs))
    raise ValueError(f"Unknown critic role {role!r}; valid roles: ['V', 'Q'].")
