"""Actors: a stochastic Gaussian actor and a deterministic (DPG) actor.

Both act as ``u = tanh(z)`` and both expose :meth:`log_density`, the log of
their (exploration) density at any stored action, which the mixture and the
importance-sampling losses evaluate (see ``densities.py``).
"""
from __future__ import annotations

from typing import Any, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import NormalParamExtractor, ProbabilisticActor, TanhNormal

from crail_torchrl.modules.densities import squashed_normal_log_prob, squashed_normal_sample

__all__ = ["DeterministicActor", "GlobalLogStdGaussian", "StateDependentActor", "StochasticActor", "check_action_spec"]


def check_action_spec(action_spec: object) -> Bounded:
    """Checks that ``action_spec`` is bounded in [-1, 1], as ``make_env`` provides."""
    if not isinstance(action_spec, Bounded):
        raise ValueError(f"action_spec must be a Bounded spec in [-1, 1], got {type(action_spec).__name__}.")
    low, high = action_spec.space.low, action_spec.space.high
    if not (torch.all(low == -1) and torch.all(high == 1)):
        raise ValueError(
            f"action_spec must be bounded in [-1, 1] (use crail_torchrl.envs.make_env, which rescales), "
            f"got low={low.tolist()}, high={high.tolist()}."
        )
    return action_spec


class GlobalLogStdGaussian(nn.Module):
    """Wraps a mean network and adds a global, state-independent log-std (Fig. 3C).

    Returns ``(loc, scale)`` with ``scale = exp(clamp(log_std, min, max))``
    broadcast to ``loc``'s shape.

    Args:
        net (nn.Module): maps the inputs to the pre-tanh mean.
        action_dim (int): size of the action.
        init_log_std (float): initial log-std. Defaults to 0.
        log_std_bounds (tuple): clamp range. Defaults to ``(-5.0, 2.0)``.
    """

    def __init__(self, net: nn.Module, action_dim: int, init_log_std: float = 0.0,
                 log_std_bounds: tuple[float, float] = (-5.0, 2.0)) -> None:
        super().__init__()
        self.net = net
        self.log_std = nn.Parameter(torch.full((action_dim,), float(init_log_std)))
        self.log_std_bounds = tuple(log_std_bounds)

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc = self.net(*inputs)
        scale = self.log_std.clamp(*self.log_std_bounds).exp().expand_as(loc)
        return loc, scale


class StochasticActor(ProbabilisticActor):
    """A tanh-squashed Gaussian policy with a global log-std (paper Fig. 3C).

    A ``ProbabilisticActor`` (so torchrl's ``SACLoss`` takes it as it is) that
    writes ``"loc"``, ``"scale"``, ``"action"`` and ``"action_log_prob"``.

    Args:
        net (nn.Module): any approximator mapping the observation to ``action_dim`` outputs.
        action_spec (Bounded): the env's action spec, bounded in [-1, 1].

    Keyword Args:
        in_keys (sequence of str): observation keys. Defaults to ``["observation"]``.
        init_log_std (float): initial pre-tanh log-std. Defaults to 0.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded, Composite, Unbounded
        >>> from crail_torchrl.modules import StochasticActor
        >>> from crail_torchrl.networks import make_approximator
        >>> spec = Bounded(-1.0, 1.0, (6,))
        >>> actor = StochasticActor(make_approximator("RBF", "pi", 17, 6), spec)
        >>> td = actor(TensorDict({"observation": torch.randn(4, 17)}, [4]))
        >>> actor.log_density(td, td["action"]).shape
        torch.Size([4])
    """

    def __init__(
        self,
        net: nn.Module,
        action_spec: Bounded,
        *,
        in_keys: Sequence[str] = ("observation",),
        init_log_std: float = 0.0,
    ):
        check_action_spec(action_spec)
        head = GlobalLogStdGaussian(net, action_spec.shape[-1], init_log_std)
        module = TensorDictModule(head, in_keys=list(in_keys), out_keys=["loc", "scale"])
        super().__init__(
            module,
            in_keys=["loc", "scale"],
            spec=action_spec,
            distribution_class=TanhNormal,
            return_log_prob=True,
        )

    def dist_params(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """The pre-tanh ``(loc, scale)`` at the states of ``tensordict``."""
        head = self.module[0]
        loc, scale = head.module(*(tensordict.get(k) for k in head.in_keys))
        return loc, scale

    def log_density(self, tensordict: TensorDictBase, action: torch.Tensor | None = None) -> torch.Tensor:
        """``log pi(u|x)`` at ``action`` (default: ``tensordict["action"]``), shape ``batch``."""
        action = tensordict.get("action") if action is None else action
        loc, scale = self.dist_params(tensordict)
        return squashed_normal_log_prob(loc, scale, action)


class StateDependentActor(StochasticActor):
    """A tanh-squashed Gaussian whose std depends on the state: the modern SAC actor.

    The network outputs ``2 * action_dim`` numbers; torchrl's
    ``NormalParamExtractor`` splits them into ``loc`` and
    ``scale = biased_softplus(.) >= scale_lb``, as torchrl's SAC recipe does
    (``biased_softplus_1.0``, ``scale_lb=0.1``). Everything else is
    :class:`StochasticActor`'s: the same keys, densities and ``dist_params``.

    Args:
        net (nn.Module): maps the observation to ``2 * action_dim`` outputs.
        action_spec (Bounded): the env's action spec, bounded in [-1, 1].

    Keyword Args:
        in_keys (sequence of str): observation keys. Defaults to ``["observation"]``.
        default_scale (float): the scale at a zero network output. Defaults to 1.
        scale_lb (float): the smallest scale. Defaults to 0.1.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from crail_torchrl.modules import StateDependentActor
        >>> from crail_torchrl.networks import make_approximator
        >>> actor = StateDependentActor(make_approximator("NN", "pi", 17, 12), Bounded(-1.0, 1.0, (6,)))
        >>> loc, scale = actor.dist_params(TensorDict({"observation": torch.randn(4, 17)}, [4]))
        >>> loc.shape, bool((scale >= 0.1).all())
        (torch.Size([4, 6]), True)
    """

    def __init__(
        self,
        net: nn.Module,
        action_spec: Bounded,
        *,
        in_keys: Sequence[str] = ("observation",),
        default_scale: float = 1.0,
        scale_lb: float = 0.1,
    ):
        check_action_spec(action_spec)
        head = nn.Sequential(net, NormalParamExtractor(scale_mapping=f"biased_softplus_{default_scale}", scale_lb=scale_lb))
        module = TensorDictModule(head, in_keys=list(in_keys), out_keys=["loc", "scale"])
        ProbabilisticActor.__init__(
            self, module, in_keys=["loc", "scale"], spec=action_spec, distribution_class=TanhNormal, return_log_prob=True
        )


class _SquashedMean(nn.Module):
    """``(loc, tanh(loc), log density of the exploration law at tanh(loc))``."""

    def __init__(self, net: nn.Module, exploration_scale: float):
        super().__init__()
        self.net = net
        self.exploration_scale = exploration_scale

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        loc = self.net(*inputs)
        action = torch.tanh(loc)
        return loc, action, squashed_normal_log_prob(loc.detach(), self.exploration_scale, action.detach())


class DeterministicActor(TensorDictModule):
    """A deterministic policy ``u = tanh(mu(x))`` (DPG) with a declared exploration density.

    It acts deterministically, as torchrl's ``DDPGLoss`` expects, unless the
    exploration type is explicitly ``RANDOM`` (as inside a ``Collector``):
    then it samples ``tanh(mu(x) + exploration_scale * noise)``. In both
    modes it writes ``"action_log_prob"``, the exploration density at the
    action it took. :meth:`log_density` is that exploration density, the one
    the mixture and the BC term use for this module.

    Args:
        net (nn.Module): any approximator mapping the observation to ``action_dim`` outputs.
        action_spec (Bounded): the env's action spec, bounded in [-1, 1].

    Keyword Args:
        exploration_scale (float): pre-tanh standard deviation of the
            exploration density. Defaults to 0.3.
        in_keys (sequence of str): observation keys. Defaults to ``["observation"]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded, Composite, Unbounded
        >>> from crail_torchrl.modules import DeterministicActor
        >>> from crail_torchrl.networks import make_approximator
        >>> actor = DeterministicActor(make_approximator("NN", "pi", 17, 6), Bounded(-1.0, 1.0, (6,)))
        >>> td = actor(TensorDict({"observation": torch.randn(4, 17)}, [4]))
        >>> actor.log_density(td, td["action"]).shape
        torch.Size([4])
    """

    def __init__(
        self,
        net: nn.Module,
        action_spec: Bounded,
        *,
        exploration_scale: float = 0.3,
        in_keys: Sequence[str] = ("observation",),
    ):
        check_action_spec(action_spec)
        super().__init__(_SquashedMean(net, 1.0), in_keys=list(in_keys), out_keys=["loc", "action", "action_log_prob"])
        self.exploration_scale = exploration_scale  # checked by the setter
        # a Composite, as a ProbabilisticActor's: what a Collector reads
        self.spec = Composite(action=action_spec, action_log_prob=Unbounded(shape=action_spec.shape[:-1]))

    @property
    def exploration_scale(self) -> float:
        """Pre-tanh standard deviation of the exploration density."""
        return self.module.exploration_scale

    @exploration_scale.setter
    def exploration_scale(self, value: float) -> None:
        if not value > 0:
            raise ValueError(f"exploration_scale must be > 0, got {value!r}.")
        self.module.exploration_scale = float(value)

    def forward(self, tensordict: TensorDictBase, *args: Any, **kwargs: Any) -> TensorDictBase:
        tensordict = super().forward(tensordict, *args, **kwargs)
        # "action_log_prob" is written in every mode (as a ProbabilisticActor
        # does), so that a Collector keeps it
        if exploration_type() == ExplorationType.RANDOM:
            loc = tensordict.get("loc")
            action = squashed_normal_sample(loc, self.exploration_scale)
            tensordict.set("action", action)
            tensordict.set("action_log_prob", squashed_normal_log_prob(loc.detach(), self.exploration_scale, action.detach()))
        return tensordict

    def dist_params(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, float]:
        """The pre-tanh ``(loc, exploration_scale)`` at the states of ``tensordict``."""
        loc = self.module.net(*(tensordict.get(k) for k in self.in_keys))
        return loc, self.exploration_scale

    def log_density(self, tensordict: TensorDictBase, action: torch.Tensor | None = None) -> torch.Tensor:
        """``log pi(u|x)`` of the exploration density at ``action``, shape ``batch``."""
        action = tensordict.get("action") if action is None else action
        loc, scale = self.dist_params(tensordict)
        return squashed_normal_log_prob(loc, scale, action)
