"""One density rule for every module: a Gaussian squashed by tanh.

Every module of a CRAIL agent must give a finite density pi_i(u|x) at every
action any module may store (Eq. 4 and Eq. 5 need it). All our actors act as
``u = tanh(z)`` with ``z ~ N(loc(x), scale^2 I)``; deterministic actors and
fixed controllers declare an exploration ``scale``. The density is computed in
pre-tanh space, with the action clamped strictly inside (-1, 1), so it is
finite even at stored actions of exactly +-1. See ``docs/approximators.md``.
"""
from __future__ import annotations

import math

import torch

__all__ = ["ACTION_EPS", "squashed_normal_log_prob", "squashed_normal_sample"]

# Stored actions are clamped to [-1 + ACTION_EPS, 1 - ACTION_EPS] before
# atanh. 1e-6 is 16 float32 ulps below 1.
ACTION_EPS = 1e-6
_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


def squashed_normal_log_prob(
    loc: torch.Tensor, scale: torch.Tensor | float, action: torch.Tensor, eps: float = ACTION_EPS
) -> torch.Tensor:
    r"""``log p(u)`` for ``u = tanh(z)``, ``z ~ N(loc, scale^2 I)``, summed over the last dim.

    .. math::

        \log p(u) = \sum_k \log \mathcal{N}(\operatorname{atanh} u_k; \mu_k, \sigma_k^2)
                    - \log(1 - u_k^2)

    Args:
        loc (Tensor): pre-tanh mean, shape ``[..., d]``.
        scale (Tensor or float): pre-tanh standard deviation, broadcastable.
        action (Tensor): actions in [-1, 1], shape ``[..., d]``.
        eps (float): actions are clamped to ``[-1 + eps, 1 - eps]``.

    Returns:
        a tensor of shape ``[...]``.

    Examples:
        >>> import torch
        >>> from crail_torchrl.modules import squashed_normal_log_prob
        >>> lp = squashed_normal_log_prob(torch.zeros(2), 1.0, torch.tensor([1.0, -1.0]))
        >>> bool(torch.isfinite(lp))
        True
    """
    u = action.clamp(-1 + eps, 1 - eps)
    z = torch.atanh(u)
    scale = torch.as_tensor(scale, dtype=loc.dtype, device=loc.device)
    normal = -0.5 * ((z - loc) / scale).pow(2) - scale.log() - _LOG_SQRT_2PI
    log_det = torch.log1p(-u) + torch.log1p(u)
    return (normal - log_det).sum(-1)


def squashed_normal_sample(loc: torch.Tensor, scale: torch.Tensor | float, generator: torch.Generator | None = None) -> torch.Tensor:
    """Draws ``tanh(loc + scale * noise)`` (differentiable in ``loc`` and ``scale``)."""
    if generator is None:
        noise = torch.randn_like(loc)  # the same draws; torch.compile cannot trace generator=None
    else:
        noise = torch.randn(loc.shape, dtype=loc.dtype, device=loc.device, generator=generator)
    return torch.tanh(loc + scale * noise)
