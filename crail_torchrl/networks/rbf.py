"""The normalized radial-basis-function network of the paper (section 4.1)."""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn

from crail_torchrl.compat import functional_networks

__all__ = [
    "DEFAULT_INPUT_QUANTILE",
    "INPUT_FIT_METHODS",
    "RBF_LR",
    "NormalizedRBF",
    "fit_rbf_inputs",
    "input_statistics",
]

INPUT_FIT_METHODS = ("quantile", "std")
# The 1 % and 99 % quantiles go to the edges of the centres' box: on HalfCheetah-v5
# this beat mean/std and the 5-95 % range on every measure (docs/approximators.md).
DEFAULT_INPUT_QUANTILE = 0.01

# Adam step sizes for RBF modules, by algorithm (one per module: actor and critics).
# The readout starts at zero and the bases sum to 1, so an output moves by at most
# about lr per update: SAC's network step size, 3e-4, leaves an RBF policy at zero for
# thousands of updates. DPG's 1e-3 already moves its actor (larger steps saturate it);
# REINFORCE's noisy gradient moves it slowly at any step. sac2 follows sac (not measured
# separately). Measured with bench/rbf_sweep.py, see docs/approximators.md.
RBF_LR = {"sac": 1e-2, "sac2": 1e-2, "dpg": 1e-3, "reinforce": 1e-3}


def input_statistics(
    x: torch.Tensor, method: str = "quantile", *, quantile: float = DEFAULT_INPUT_QUANTILE,
    low: float | torch.Tensor = -1.0, high: float | torch.Tensor = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-dimension ``(loc, scale)`` such that ``(x - loc) / scale`` lies on the box ``[low, high]``.

    Args:
        x (Tensor): inputs, ``[..., d]`` (all leading dimensions are samples).
        method (str): ``"quantile"`` (default) maps the ``quantile`` and
            ``1 - quantile`` quantiles of every dimension to ``low`` and
            ``high``; ``"std"`` maps the mean to the box's middle and one
            standard deviation to half its side (``mean / std`` on ``[-1, 1]``).

    Keyword Args:
        quantile (float): the lower quantile of ``"quantile"``, in ``[0, 0.5)``.
            Defaults to 0.01 (the 1-99 % range).
        low, high (float or Tensor): the box. Defaults to ``[-1, 1]``.

    A dimension that does not vary (spread below ``1e-6``) gets scale 1 and
    is only shifted.

    Examples:
        >>> import torch
        >>> loc, scale = input_statistics(torch.tensor([[0.0], [10.0], [20.0]]), quantile=0.0)
        >>> loc.item(), scale.item()
        (10.0, 10.0)
    """
    if method not in INPUT_FIT_METHODS:
        raise ValueError(f"Unknown input fit method {method!r}; valid methods: {list(INPUT_FIT_METHODS)}.")
    if not 0.0 <= quantile < 0.5:
        raise ValueError(f"quantile must be in [0, 0.5), got {quantile!r}.")
    x = x.detach().reshape(-1, x.shape[-1]).float()
    if x.shape[0] < 2:
        raise ValueError(f"need at least 2 samples to fit input statistics, got {x.shape[0]}.")
    low = torch.as_tensor(low, dtype=x.dtype, device=x.device).expand(x.shape[-1])
    high = torch.as_tensor(high, dtype=x.dtype, device=x.device).expand(x.shape[-1])
    half = (high - low) / 2
    if method == "quantile":
        q = torch.tensor([quantile, 1.0 - quantile], dtype=x.dtype, device=x.device)
        lo, hi = torch.quantile(x, q, dim=0)
        spread = (hi - lo) / 2  # maps [lo, hi] to [low, high]
        centre = (lo + hi) / 2
    else:
        spread, centre = x.std(0), x.mean(0)
    varies = spread > 1e-6
    scale = torch.where(varies, spread / half, torch.ones_like(spread))
    loc = centre - (low + half) * scale  # the centre of the data goes to the centre of the box
    return loc, scale


class NormalizedRBF(nn.Module):
    r"""A linear function of normalized Gaussian bases.

    .. math::

        z = (x - \mu) / \sigma, \qquad
        a_j(x) = \exp(-\|s_j \odot (z - c_j)\|^2), \qquad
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

    Inputs are standardised before the distances are taken,
    ``z = (x - input_loc) / input_scale`` (``mu`` and ``sigma`` above), with
    two buffers that default to 0 and 1 (no change). :meth:`fit_inputs` sets
    them from observed inputs so that their range lies on the centres' box;
    without it, inputs far wider than the box (HalfCheetah's joint velocities
    have std 5 to 7) excite only about 3 of 64 bases per state. Being buffers, they are saved in ``state_dict()``. To fit every RBF
    network of an actor, a critic or a loss at once, use :func:`fit_rbf_inputs`.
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
        >>> x = 7 * torch.randn(1000, 17)  # far wider than the centres' box [-1, 1]
        >>> before = net.active_bases(x).mean()
        >>> _ = net.fit_inputs(x)  # its 1-99 % range onto [-1, 1]
        >>> bool(net.active_bases(x).mean() > 3 * before)
        True
    """

    # parameters or buffers, registered in __init__
    centers: torch.Tensor
    scales: torch.Tensor
    input_loc: torch.Tensor
    input_scale: torch.Tensor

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
        # The box the centres were drawn in: fit_inputs maps the data onto it.
        self._box = (low.clone(), high.clone())
        self.register_buffer("input_loc", torch.zeros(in_features))
        self.register_buffer("input_scale", torch.ones(in_features))
        self.linear = nn.Linear(num_bases, out_features, bias=False)
        # Outputs start at zero, like the paper's linear value functions.
        nn.init.zeros_(self.linear.weight)

    def standardize(self, x: torch.Tensor) -> torch.Tensor:
        """``z = (x - input_loc) / input_scale``, the input the bases see."""
        return (x - self.input_loc) / self.input_scale

    def log_activations(self, x: torch.Tensor) -> torch.Tensor:
        """``log a_j(x) = -||s_j * (z - c_j)||^2`` with ``z`` = :meth:`standardize` ``(x)``, shape ``[..., N]``.

        Expanded as ``sum_k s_jk^2 x_k^2 - 2 sum_k s_jk^2 c_jk x_k + sum_k s_jk^2 c_jk^2``:
        two matrix products instead of a ``[..., N, d]`` difference tensor
        (6.5x faster forward and backward at batch 256, d = 23, N = 64; the
        same values to float32 rounding, see ``docs/approximators.md``).
        """
        x = self.standardize(x)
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

    def active_bases(self, *inputs: torch.Tensor) -> torch.Tensor:
        """How many bases a state uses: ``exp(entropy(b(x)))``, shape ``[...]``.

        1 when a single basis carries the state, ``N`` when all share it equally.
        """
        log_b = torch.log_softmax(self.log_activations(inputs[0] if len(inputs) == 1 else torch.cat(inputs, -1)), -1)
        return torch.exp(-(log_b.exp() * log_b).sum(-1))

    @torch.no_grad()
    def set_input_stats(self, loc: torch.Tensor, scale: torch.Tensor) -> None:
        """Sets ``input_loc`` and ``input_scale`` (in place, so views of the buffers see it)."""
        loc = torch.as_tensor(loc, dtype=self.input_loc.dtype).expand(self.in_features)
        scale = torch.as_tensor(scale, dtype=self.input_scale.dtype).expand(self.in_features)
        if not torch.all(scale > 0):
            raise ValueError(f"input_scale must be positive, got {scale.tolist()}.")
        self.input_loc.copy_(loc)
        self.input_scale.copy_(scale)

    @torch.no_grad()
    def fit_inputs(
        self, x: torch.Tensor, *, method: str = "quantile", quantile: float = DEFAULT_INPUT_QUANTILE,
        dims: slice | Sequence[int] | torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Standardises the inputs from observed data ``x``: their range goes onto the centres' box.

        With ``method="quantile"`` (default) the 1 % and 99 % quantiles of every
        dimension go to the box's ``low`` and ``high`` (``[-1, 1]`` by default);
        with ``"std"``, mean and one standard deviation go to the box's middle
        and half its side. See :func:`input_statistics`. Call it once, after a
        warm-up, and keep the statistics fixed: the value a readout weight
        means changes with them.

        Args:
            x (Tensor): inputs, ``[..., in_features]``.

        Keyword Args:
            method (str): ``"quantile"`` or ``"std"``.
            quantile (float): the lower quantile for ``"quantile"``. Defaults to 0.01.
            dims (sequence of int or slice, optional): the dimensions to fit;
                the others are passed through as they are (loc 0, scale 1).
                Defaults to all. A Q network leaves its action dimensions,
                already in [-1, 1], unfitted (see :func:`fit_rbf_inputs`).

        Returns:
            the new ``(input_loc, input_scale)``.
        """
        if x.shape[-1] != self.in_features:
            raise ValueError(f"expected inputs of width in_features={self.in_features}, got {x.shape[-1]}.")
        idx = torch.arange(self.in_features)[dims if dims is not None else slice(None)]
        low, high = self._box
        loc, scale = torch.zeros(self.in_features), torch.ones(self.in_features)
        loc[idx], scale[idx] = (
            s.cpu() for s in input_statistics(x[..., idx], method, quantile=quantile, low=low[idx], high=high[idx])
        )
        self.set_input_stats(loc, scale)
        return self.input_loc.clone(), self.input_scale.clone()

    @torch.no_grad()
    def reset_from_data(self, x: torch.Tensor, generator: torch.Generator | None = None) -> None:
        """Places the centres on ``num_bases`` rows of ``x`` and sets the widths.

        Every scale becomes ``1 / m``, with ``m`` the median over centres of
        the distance to the nearest other centre, measured per dimension after
        dividing by the data's standard deviation. Rows are standardised by
        the current ``input_loc`` and ``input_scale`` first (call
        :meth:`fit_inputs` before, if at all).

        Args:
            x (Tensor): inputs of shape ``[n, in_features]``, ``n >= num_bases``.
        """
        x = self.standardize(x.reshape(-1, self.in_features).float())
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


@torch.no_grad()
def fit_rbf_inputs(
    module: nn.Module,
    observation: torch.Tensor,
    action: torch.Tensor | None = None,
    *,
    method: str = "quantile",
    quantile: float = DEFAULT_INPUT_QUANTILE,
    fit_action_dims: bool = False,
) -> list[str]:
    """Fits the input standardisation of every :class:`NormalizedRBF` inside ``module``.

    Each network is fitted from the data of its width: ``observation`` for a
    network of ``obs_dim`` inputs (V, pi), ``cat(observation, action)`` for
    one of ``obs_dim + action_dim`` inputs (Q). The action dimensions of a Q
    network stay as they are, in [-1, 1] like the centres, unless
    ``fit_action_dims``.

    ``module`` may be an actor, a critic, a torchrl ``LossModule``, or any
    module holding them. A loss keeps its own copies of its networks' buffers
    (cloned for Q networks, even for a single one, and for target networks);
    given a loss, those copies are fitted too. Fitting a network *after* a
    loss was built from it does not reach the loss's copies: either fit the
    networks before building the loss, or call this on the loss.

    Args:
        module (nn.Module): where to look for ``NormalizedRBF`` networks.
        observation (Tensor): observed inputs, ``[..., obs_dim]``, e.g. from a warm-up.
        action (Tensor, optional): the actions taken there, ``[..., action_dim]``,
            for Q networks.

    Keyword Args:
        method, quantile: see :meth:`NormalizedRBF.fit_inputs`.
        fit_action_dims (bool): standardise a Q network's action dimensions
            too. Defaults to ``False``.

    Returns:
        the names of the fitted networks (empty if there are none).

    Raises:
        ValueError: if a network's width matches neither input.

    Examples:
        >>> import torch
        >>> from torchrl.data import Bounded
        >>> from crail_torchrl.modules import make_actor, make_critic
        >>> actor = make_actor("RBF", "stochastic", 17, Bounded(-1.0, 1.0, (6,)))
        >>> fit_rbf_inputs(actor, 5 * torch.randn(1000, 17))
        ['module.0.module.net']
        >>> q = make_critic("RBF", "Q", 17, 6)
        >>> fit_rbf_inputs(q, 5 * torch.randn(1000, 17), torch.rand(1000, 6) * 2 - 1)
        ['module']
    """
    obs_dim = observation.shape[-1]
    widths: dict[int, tuple[torch.Tensor, slice | None]] = {obs_dim: (observation, None)}
    if action is not None:
        if action.shape[:-1] != observation.shape[:-1]:
            raise ValueError(
                f"observation and action must have the same leading shape, got {tuple(observation.shape)} "
                f"and {tuple(action.shape)}."
            )
        joint = torch.cat([observation, action.to(observation.dtype)], -1)
        widths[joint.shape[-1]] = (joint, None if fit_action_dims else slice(0, obs_dim))

    def data_for(name: str, rbf: NormalizedRBF) -> tuple[torch.Tensor, slice | None]:
        if rbf.in_features not in widths:
            given = f"observation={obs_dim}"
            if action is not None:
                given += f", observation+action={obs_dim + action.shape[-1]}"
            hint = "" if action is not None else " (pass the actions for Q networks)"
            raise ValueError(
                f"NormalizedRBF {name!r} takes inputs of width {rbf.in_features}, but the given inputs have "
                f"widths {given}{hint}."
            )
        return widths[rbf.in_features]

    fitted, seen = [], set()

    def fit(name: str, rbf: NormalizedRBF) -> tuple[torch.Tensor, torch.Tensor]:
        x, dims = data_for(name, rbf)
        loc, scale = rbf.fit_inputs(x, method=method, quantile=quantile, dims=dims)
        if id(rbf) not in seen:
            seen.add(id(rbf))
            fitted.append(name)
        return loc, scale

    for owner, loss in module.named_modules():  # losses, at the root or inside
        for name, net, tds in functional_networks(loss):
            name = f"{owner}.{name}" if owner else name
            for path, sub in net.named_modules():
                if not isinstance(sub, NormalizedRBF):
                    continue
                loc, scale = fit(f"{name}.{path}" if path else name, sub)
                prefix = tuple(path.split(".")) if path else ()
                for td in tds:
                    for key, value in (("input_loc", loc), ("input_scale", scale)):
                        stored = td.get(prefix + (key,), None)
                        if stored is not None:  # [in_features], or [num_nets, in_features] for an ensemble
                            stored.data.copy_(value.to(stored.device).expand_as(stored))
    for path, sub in module.named_modules():
        if isinstance(sub, NormalizedRBF) and id(sub) not in seen:
            fit(path, sub)
    return fitted
