"""Calibrated mixing values: each module's measured optimism, subtracted from its V_i in Eq. 2."""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

if TYPE_CHECKING:
    from crail_torchrl.learner.crail import CRAIL

__all__ = ["TAIL_TOLERANCE", "calibrate_values", "returns_to_go", "tail_horizon", "value_bias"]

# the weight gamma^H of the discounted sum that a return-to-go cut off H steps after t may miss
TAIL_TOLERANCE = 0.01


def returns_to_go(reward: torch.Tensor, gamma: float) -> torch.Tensor:
    """G_t = sum_{k >= t} gamma^(k - t) r_k of one episode's rewards (``[T]`` or ``[T, 1]``), shape ``[T]``, in
    float64; ``G_0`` is what V(x_0) estimates.

    Examples:
        >>> returns_to_go(torch.tensor([1.0, 2.0, 3.0]), 0.5)
        tensor([2.7500, 3.5000, 3.0000], dtype=torch.float64)
    """
    reward = reward.reshape(-1).double()
    out = torch.empty_like(reward)
    running = 0.0
    for t in range(reward.numel() - 1, -1, -1):
        running = float(reward[t]) + gamma * running
        out[t] = running
    return out


def tail_horizon(gamma: float, tolerance: float = TAIL_TOLERANCE) -> int:
    """The smallest H with gamma^H <= tolerance: a return-to-go cut off H steps after t misses at most that
    fraction of the discounted sum's weight (459 steps for gamma 0.99 and tolerance 0.01)."""
    if not 0.0 < tolerance < 1.0:
        raise ValueError(f"tolerance must be in (0, 1), got {tolerance!r}.")
    if gamma <= 0.0:
        return 1
    if gamma >= 1.0:
        raise ValueError(f"a calibration needs gamma < 1 (its return-to-go is cut off at the episode's end), got {gamma!r}.")
    return max(1, math.ceil(math.log(tolerance) / math.log(gamma)))


def _usable_steps(episode: TensorDictBase, horizon: int) -> int:
    """The steps t whose return-to-go the episode holds: all of them if it terminated (the rest of the return
    is 0), else those at least ``horizon`` steps before its cut-off."""
    steps = episode.shape[0]
    terminated = bool(episode["next", "terminated"].reshape(-1)[-1]) if ("next", "terminated") in episode.keys(True) else False
    return steps if terminated else max(0, steps - horizon + 1)


def value_bias(values: torch.Tensor, episodes: list[TensorDictBase], gamma: float, horizon: int) -> tuple[float, int]:
    """The mean of V(x_t) - G_t over every usable step of ``episodes`` (see :func:`tail_horizon`), and the number
    of steps it averages; ``values`` holds V(x_t) of the episodes' steps, concatenated."""
    diffs, start = [], 0
    for episode in episodes:
        steps = episode.shape[0]
        usable = _usable_steps(episode, horizon)
        g = returns_to_go(episode["next", "reward"], gamma)[:usable]
        diffs.append(values[start:start + usable].double() - g)
        start += steps
    diff = torch.cat(diffs) if diffs else torch.zeros(0, dtype=torch.float64)
    return (diff.mean().item() if diff.numel() else math.nan), diff.numel()


def _exploration(algorithm: str) -> ExplorationType:
    # DPG's V_i = Q(x, mu(x)) is the value of its deterministic actor; SAC's, REINFORCE's and the fixed
    # controllers' V_i are the values of the stochastic policies they learn from
    return ExplorationType.DETERMINISTIC if algorithm == "dpg" else ExplorationType.RANDOM


@torch.no_grad()
def calibrate_values(crail: "CRAIL", env, episodes: int = 1, max_steps: int = 1000, gamma: float = 0.99,
                     tolerance: float = TAIL_TOLERANCE) -> dict[str, dict[str, float]]:
    """Measures every module's optimism and sets it as its offset b_i of Eq. 2.

    Each module acts alone for ``episodes`` episodes of at most ``max_steps``
    steps on ``env``, with the policy its V_i is the value of (DPG: its
    deterministic actor; SAC, REINFORCE and fixed controllers: their
    stochastic policies). Its bias is the mean of ``V_i(x_t) - G_t`` over the
    steps of those episodes, ``G_t`` the discounted return-to-go it then
    collected, at the steps that hold it (all of them in an episode that
    terminated; in one cut off by ``max_steps``, those at least
    :func:`tail_horizon` steps before the cut). ``crail.mixture`` then weighs
    the modules by ``softmax(beta * (V_i(x) - b_i))``: every value on the
    scale of its own module's measured return. The offsets are kept in
    :meth:`CRAIL.state_dict`.

    Returns:
        name -> ``{"bias": b_i, "steps": the number of steps averaged, "env_steps": the env steps its episodes
        took}``. Those env steps inform the method: a training loop counts them as frames (the recipe does).

    Raises:
        ValueError: when no module's episodes hold a usable step (episodes cut
            off before ``tail_horizon`` steps): raise ``max_steps`` or lower
            ``gamma``; the offsets are then left as they were.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}.")
    if crail.mixture.scorer is not None:
        raise ValueError("calibrated offsets correct each module's own V_i; this mixture's values come from its arbiter "
                         "(mixing_source='arbiter'), which scores every module with one critic: calibrate only with "
                         "mixing_source='own'.")
    horizon = tail_horizon(gamma, tolerance)
    mixture = crail.mixture
    out: dict[str, dict[str, float]] = {}
    for i, (name, module) in enumerate(crail.modules.items()):
        with set_exploration_type(_exploration(module.algorithm)):
            rollouts = [env.rollout(max_steps, module.actor, break_when_any_done=True, auto_cast_to_device=True)
                        for _ in range(episodes)]
        states = torch.cat([td.select(*mixture.in_keys, strict=False) for td in rollouts])
        bias, steps = value_bias(mixture.state_values(states)[..., i].cpu(), rollouts, gamma, horizon)
        out[name] = {"bias": bias, "steps": float(steps), "env_steps": float(sum(td.numel() for td in rollouts))}
    if all(v["steps"] == 0 for v in out.values()):
        raise ValueError(
            f"no calibration step: every episode was cut off at max_steps={max_steps}, before the "
            f"{horizon} steps that gamma={gamma} needs (gamma^H <= {tolerance}); raise max_steps or lower gamma."
        )
    mixture.set_value_offsets({n: v["bias"] for n, v in out.items() if v["steps"] > 0})
    return out
