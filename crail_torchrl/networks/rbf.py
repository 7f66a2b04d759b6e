"""The normalized radial-basis-function network of the paper (section 4.1)."""
from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["NormalizedRBF"]


class NormalizedRBF(nn.Module):
    r"""A linear function of normalized Gaussian bases.

    .. math::

        a_j(x) = \exp(-\|s_j \odot (x - c_j)\|^2), \qquad
        b_j(x) = a_j(x) / \textstyle\sum_{j'} a_{j'}(x), \qquad
        y = W b(x)

    The normalization is computed as a softmax of the log-activations, so the
    bases stay finite and sum to 1 even far from every centre (where the raw
    ``a_j`` underflow to 0).

    Centres and scales follow a grid heuristic in the spirit of Morimoto and
    Doya (2001), who place the centres on a grid over the state range and set
    each width to the grid spacing. A full grid is out of reach in 17 or more
    dimensions, so we draw the ``N`` centres uniformly in the box
    ``[low, high]`` and give each dimension the spacing of a virtual grid with
    ``N ** (1 / d)`` points per axis: ``s_k = N ** (1 / d) / (high_k - low_k)``.
    :meth:`reset_from_data` instead places the centres on observed inputs and
    sets the widths from the median distance to the nearest other centre.
    See ``docs/approximators.md``.

    Args:
        in_features (int): input size ``d``. Several inputs are concatenated
            along the last dimension, as torchrl's ``MLP`` does.
        out_features (int): output size.
        num_bases (int): number of bases ``N``. Defaults to 64 (Table 2).

    Keyword Args:
        low (float or Tensor): lower corner of the centre box. Defaults to -1.
        high (float or Tensor): upper corner of the centre box. Defaults to 1.
        learn_centers (bool): train the centres and scales too. Defaults to
            ``False``: the paper fixes them by the heuristic.
        generator (torch.Generator, optional): for drawing the centres.

    Examples:
        >>> import torch
        >>> from crail_torchrl.networks import NormalizedRBF
        >>> net = NormalizedRBF(17, 6, num_bases=64)
        >>> net(torch.randn(5, 17)).shape
        torch.Size([5, 6])
        >>> torch.allclose(net.bases(torch.randn(5, 17)).sum(-1), torch.ones(5))
        True
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        num_bases: int = 64,
        *,
        low: float | torch.Tensor = -1.0,
        high: float | torch.Tensor = 1.0,
        learn_centers: bool = False,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        if in_features < 1 or out_features < 1 or num_bases < 1:
            raise ValueError(
                f"in_features, out_features and num_bases must be >= 1, got "
                f"{in_features}, {out_features}, {num_bases}."
            )
        low = torch.as_tensor(low, dtype=torch.float32).expand(in_features)
        high = torch.as_tensor(high, dtype=torch.float32).expand(in_features)
        if not torch.all(high > low):
            raise ValueError(f"high must exceed low in every dimension, got low={low}, high={high}.")
        self.in_features = in_features
        self.out_features = out_features
        self.num_bases = num_bases
        u = torch.rand(num_bases, in_features, generator=generator)
        centers = low + u * (high - low)
        per_axis = num_bases ** (1.0 / in_features)
        scales = (per_axis / (high - low)).expand(num_bases, in_features).clone()
        if learn_centers:
            self.centers = nn.Parameter(centers)
            self.scales = nn.Parameter(scales)
        else:
            # Buffers, not frozen parameters: torchrl's losses resample the
            # parameters of expanded Q networks (num_qvalue_nets > 1), which
            # would scramble fixed centres; buffers are copied as they are.
            self.register_buffer("centers", centers)
            self.register_buffer("scales", scales)
        self.linear = nn.Linear(num_bases, out_features, bias=False)
        # Outputs start at zero, like the paper's linear value functions.
        nn.init.zeros_(self.linear.weight)

    def log_activations(self, x: torch.Tensor) -> torch.Tensor:
        """``log a_j(x) = -||s_j * (x - c_j)||^2``, shape ``[..., N]``.

        Expanded as ``sum_k s_jk^2 x_k^2 - 2 sum_k s_jk^2 c_jk x_k + sum_k s_jk^2 c_jk^2``:
        two matrix products instead of a ``[..., N, d]`` difference tensor
        (6.5x faster forward and backward at batch 256, d = 23, N = 64; the
        same values to float32 rounding, see ``docs/approximators.md``).
        """
        s2 = self.scales.square()  # [N, d]
        s2c = s2 * self.centers
        sq_dist = (x * x) @ s2.T - 2 * (x @ s2c.T) + (s2c * self.centers).sum(-1)
        return -sq_dist.clamp_min(0.0)  # rounding can make a distance of ~0 slightly negative

    def bases(self, *inputs: torch.Tensor) -> torch.Tensor:
        """The normalized bases ``b(x)``, shape ``[..., N]``; they sum to 1."""
        x = inputs[0] if len(inputs) == 1 else torch.cat(inputs, -1)
        return torch.softmax(self.log_activations(x), dim=-1)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.linear(self.bases(*inputs))

    @torch.no_grad()
    def reset_from_data(self, x: torch.Tensor, generator: torch.Generator | None = None) -> None:
        """Places the centres on ``num_bases`` rows of ``x`` and sets the widths.

        Every scale becomes ``1 / m``, with ``m`` the median over centres of
        the distance to the nearest other centre, measured per dimension after
        dividing by the data's standard deviation.

        Args:
            x (Tensor): inputs of shape ``[n, in_features]``, ``n >= num_bases``.
        """
        x = x.reshape(-1, self.in_features).float()
        if x.shape[0] < self.num_bases:
            raise ValueError(f"need at least num_bases={self.num_bases} rows, got {x.shape[0]}.")
        idx = torch.randperm(x.shape[0], generator=generator)[: self.num_bases]
        centers = x[idx]
        std = x.std(0).clamp_min(1e-6)
        z = centers / std
        dist = torch.cdist(z, z).fill_diagonal_(math.inf)
        spacing = dist.min(-1).values.median().clamp_min(1e-6)
        self.centers.copy_(centers)
        self.scales.copy_((1.0 / (spacing * std)).expand_as(self.scales))

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}, num_bases={self.num_bases}"
