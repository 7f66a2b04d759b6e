"""BC targets: actions of the behaviour policy pi_bar at replay states (Alg. 3 line 3, Alg. 4 line 5).

The BC term of every CRAIL loss (Eq. 5, Eq. 16) is estimated with u ~ pi_bar(.|x) at replay states,
with no env interaction. The losses only read those targets from their batch, under
``loss.tensor_keys.bc_action`` (``"bc_action"``), ``bc_log_prob`` (``"bc_action_log_prob"``,
optional: without it the loss reports a cross-entropy instead of a KL) and ``bc_mask`` (optional: the
states that carry targets). This file draws them: :class:`~crail_torchrl.learner.CRAIL` once per
batch for every loss that trains on it, and a pipeline of your own with :func:`add_bc_targets`,
from a mixture, a demonstrator, or any TensorDict policy that writes ``"action"`` and
``"action_log_prob"`` under ``ExplorationType.RANDOM``.
"""
from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

__all__ = ["BC_KEYS", "add_bc_targets", "pick_states", "sample_bc_targets", "write_bc_targets"]

# where the losses read the targets (their ``tensor_keys`` defaults)
BC_KEYS = {"bc_action": "bc_action", "bc_log_prob": "bc_action_log_prob", "bc_mask": "bc_mask"}


def _check_policy(policy: Any) -> None:
    if not (callable(policy) and hasattr(policy, "in_keys")):
        raise TypeError(f"BC targets come from a TensorDict policy (with in_keys) that writes 'action' and "
                        f"'action_log_prob'; got {type(policy).__name__}.")


def sample_bc_targets(policy: TensorDictModuleBase, states: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor | None]:
    """``u ~ policy(.|x)`` under ``ExplorationType.RANDOM`` at flat states ``[N]``: the actions ``[N, d]`` and
    their log-probabilities ``[N]`` (``None`` when the policy writes none). ``states`` is not written to."""
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        td = policy(states.select(*policy.in_keys, strict=False).clone(False))
    return td.get("action"), td.get("action_log_prob", None)


def pick_states(n: int, max_states: int | None, device: torch.device | str | None = None) -> torch.Tensor | None:
    """At most ``max_states`` of ``n`` states, drawn uniformly without replacement (``None``: all of them)."""
    if max_states is None or n <= max_states:
        return None
    return torch.randperm(n, device=device)[:max_states]


def write_bc_targets(batch: TensorDictBase, keys: Any, action: torch.Tensor, log_prob: torch.Tensor | None,
                     pick: torch.Tensor | None = None) -> TensorDictBase:
    """A shallow copy of ``batch`` holding the targets of its flat states (``action`` ``[N, d]``, or at the
    ``pick`` indices only, with ``bc_mask`` saying which) under ``keys`` (a loss's ``tensor_keys``, or any
    object with ``bc_action``, ``bc_log_prob`` and ``bc_mask``). ``batch`` itself is not written to."""
    batch = batch.clone(False)
    if pick is not None:
        n = batch.numel()
        full_action = action.new_zeros(n, *action.shape[1:])
        full_action[pick] = action
        if log_prob is not None:
            full_log_prob = log_prob.new_zeros(n)
            full_log_prob[pick] = log_prob
            log_prob = full_log_prob
        mask = torch.zeros(n, dtype=torch.bool, device=action.device)
        mask[pick] = True
        batch.set(keys.bc_mask, mask.reshape(batch.shape))
        action = full_action
    batch.set(keys.bc_action, action.reshape(*batch.shape, *action.shape[1:]))
    if log_prob is not None:
        batch.set(keys.bc_log_prob, log_prob.reshape(batch.shape))
    return batch


class _Keys:
    def __init__(self, keys: Any) -> None:
        names = dict(BC_KEYS)
        if keys is not None:
            names.update({k: getattr(keys, k) for k in BC_KEYS if hasattr(keys, k)})
        self.bc_action, self.bc_log_prob, self.bc_mask = names["bc_action"], names["bc_log_prob"], names["bc_mask"]


def add_bc_targets(batch: TensorDictBase, policy: TensorDictModuleBase, *, keys: Any = None,
                   max_states: int | None = None) -> TensorDictBase:
    """The batch with BC targets drawn from ``policy`` at its states: what a CRAIL loss reads when it is used
    alone, in a pipeline of your own.

    Args:
        batch (TensorDictBase): replay data, any batch shape (transitions ``[B]``, sequences ``[K, T]``).
        policy (TensorDictModuleBase): pi_bar (``mixture.as_stepwise()``), a demonstrator, any TensorDict
            policy that writes ``"action"`` and ``"action_log_prob"`` under ``ExplorationType.RANDOM``.

    Keyword Args:
        keys: where to write (a loss's ``tensor_keys``); default ``BC_KEYS``.
        max_states (int, optional): targets at this many states drawn without replacement, the others
            masked out (``bc_mask``). Defaults to every state.

    Returns:
        a shallow copy of ``batch`` with the targets; ``batch`` is not written to.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from crail_torchrl.modules import make_actor, make_critic
        >>> from crail_torchrl.objectives import DDPGBCLoss, add_bc_targets
        >>> spec = Bounded(-1.0, 1.0, (2,))
        >>> demo = make_actor("NN", "stochastic", 3, spec)
        >>> loss = DDPGBCLoss(make_actor("NN", "deterministic", 3, spec), make_critic("NN", "Q", 3, 2), bc_coef=0.5)
        >>> batch = TensorDict({"observation": torch.randn(8, 3), "action": torch.rand(8, 2) * 2 - 1,
        ...     "next": {"observation": torch.randn(8, 3), "reward": torch.randn(8, 1),
        ...              "done": torch.zeros(8, 1, dtype=torch.bool), "terminated": torch.zeros(8, 1, dtype=torch.bool)}}, [8])
        >>> out = loss(add_bc_targets(batch, demo, keys=loss.tensor_keys))
        >>> sorted(k for k in out.keys() if k.startswith("bc_")), "bc_action" in batch.keys()
        (['bc_cross_entropy', 'bc_kl'], False)
    """
    _check_policy(policy)
    keys = _Keys(keys)
    states = batch.reshape(-1)
    pick = pick_states(states.numel(), max_states, states.device)
    action, log_prob = sample_bc_targets(policy, states if pick is None else states[pick])
    return write_bc_targets(batch, keys, action, log_prob, pick)
