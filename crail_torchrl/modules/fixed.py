"""A fixed (non-learning) controller with the same interface as the learning actors.

The paper adds a hand-coded CPG controller as one of CRAIL's modules
(section 4.3). Its deterministic action has no density, so the importance
ratios pi_i / pi_bar and the BC term would be infinite or undefined. We give
every fixed controller a declared exploration density, the same rule as
``DeterministicActor`` (see ``densities.py`` and ``docs/cpg.md``):

    u = tanh(z),  z ~ N(atanh(clamp(a(x), -1 + eps, 1 - eps)), sigma^2 I),

where ``a(x)`` is the controller's action in [-1, 1].
"""
from __future__ import annotations

from typing import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.utils import ExplorationType, exploration_type

from crail_torchrl.modules.actors import check_action_spec
from crail_torchrl.modules.densities import squashed_normal_log_prob, squashed_normal_sample

__all__ = ["FixedPolicy"]


class FixedPolicy(TensorDictModuleBase):
    """A fixed controller ``a(x)`` in [-1, 1] acting as a CRAIL module.

    It wraps either

    - a plain callable ``f(*inputs) -> action`` (for example a hand-coded
      feedback law), called with the entries ``in_keys`` of the tensordict
      (default: the observation); or
    - a stateful controller, a ``TensorDictModuleBase`` such as
      :class:`~crail_torchrl.modules.cpg.HopfCPG` that reads its state from
      the tensordict and writes its action to ``controller.out_keys[0]`` and
      its next state under ``"next"``. Its state keys must be carried by the
      env: add ``policy.controller.make_tensordict_primer()`` (or torchrl's
      ``get_primers_from_module(policy)``) to the env as a transform.

    Like :class:`~crail_torchrl.modules.DeterministicActor`, it acts
    deterministically (``"action" = clamp(a, -1 + eps, 1 - eps)``) unless the
    exploration type is explicitly ``RANDOM`` (as inside a ``Collector``):
    then it samples ``tanh(atanh(clamp(a)) + exploration_scale * noise)``.
    It writes ``"loc"`` (the pre-tanh mean) and ``"action_log_prob"``, the
    exploration density at the written action, in every mode (as torchrl's
    ``ProbabilisticActor`` does with ``return_log_prob=True``): under
    ``RANDOM`` it is the log-probability of the sampled action; in
    deterministic mode it is the density's value at its peak, not the
    probability of a sample. ``"action_log_prob"`` is declared in
    ``policy.spec``, so a ``Collector`` keeps it.

    :meth:`log_density` is a pure function of the tensordict: for a stateful
    controller the state is read from the tensordict (the stored oscillator
    state), never from the module, so it can be evaluated at replay states.
    :meth:`dist_params` and :meth:`log_density` write nothing into the
    tensordict they are given.

    The module has no trainable parameters: a callable that is an
    ``nn.Module`` is frozen (``requires_grad_(False)``), and the controller's
    output is computed without gradient. A CRAIL module also needs a state
    value V_i(x) for the mixing weights (Eq. 2); it is not part of this
    module: pair it with a :class:`~crail_torchrl.modules.StateValueCritic`
    trained on the fixed policy's returns.

    Args:
        controller (callable or TensorDictModuleBase): the fixed controller.
        action_spec (Bounded): the env's action spec, bounded in [-1, 1].

    Keyword Args:
        exploration_scale (float): pre-tanh standard deviation of the
            exploration density. Defaults to 0.3. Must be > 0.
        in_keys (sequence of NestedKey): the inputs of a plain callable.
            Defaults to ``["observation"]``. Ignored for a ``TensorDictModuleBase``
            controller, whose own ``in_keys`` are used.
        eps (float): the controller's action is clamped to
            ``[-1 + eps, 1 - eps]`` before ``atanh``, so ``loc`` stays
            moderate (``|loc| <= atanh(1 - eps)``, 3.8 for the default) even
            where the controller saturates at +-1. Defaults to 1e-3; must be
            in (0, 1).

    Examples:
        >>> import math, torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded, Composite, Unbounded
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from crail_torchrl.modules.cpg import HopfCPG
        >>> from crail_torchrl.modules.fixed import FixedPolicy
        >>> spec = Bounded(-1.0, 1.0, (2,))
        >>> # a plain callable: a proportional controller on the first two observations
        >>> p = FixedPolicy(lambda obs: (-0.5 * obs[..., :2]).clamp(-1, 1), spec)
        >>> td = p(TensorDict({"observation": torch.randn(4, 5)}, [4]))
        >>> p.log_density(td, torch.ones(4, 2)).shape
        torch.Size([4])
        >>> # a stateful controller
        >>> cpg = FixedPolicy(HopfCPG([0.8, 0.8], [0.0, math.pi], frequency=2.0, dt=0.05), spec)
        >>> td = TensorDict({"cpg_state": torch.zeros(4, 2), "is_init": torch.ones(4, 1, dtype=torch.bool)}, [4])
        >>> with set_exploration_type(ExplorationType.RANDOM):
        ...     td = cpg(td)
        >>> torch.allclose(cpg.log_density(td, td["action"]), td["action_log_prob"])
        True
        >>> td["next", "cpg_state"].shape
        torch.Size([4, 2])
        >>> len(list(cpg.parameters()))
        0
    """

    def __init__(
        self,
        controller: Callable | TensorDictModuleBase,
        action_spec: Bounded,
        *,
        exploration_scale: float = 0.3,
        in_keys: Sequence[NestedKey] = ("observation",),
        eps: float = 1e-3,
    ):
        super().__init__()
        check_action_spec(action_spec)
        if not callable(controller):
            raise ValueError(f"controller must be a callable or a TensorDictModuleBase, got {type(controller).__name__}.")
        if not (isinstance(exploration_scale, (int, float)) and exploration_scale > 0):
            raise ValueError(f"exploration_scale must be > 0, got {exploration_scale!r}.")
        if not (isinstance(eps, (int, float)) and 0 < eps < 1):
            raise ValueError(f"eps must be in (0, 1), got {eps!r}.")
        action_dim = action_spec.shape[-1]
        ctrl_dim = getattr(controller, "action_dim", None)
        if ctrl_dim is not None and ctrl_dim != action_dim:
            raise ValueError(f"the controller drives {ctrl_dim} joints but action_spec has {action_dim}.")
        self.stateful = isinstance(controller, TensorDictModuleBase)
        if isinstance(controller, nn.Module):
            controller.requires_grad_(False)
        self.controller = controller
        self.action_spec = action_spec
        # a Composite like TensorDictModule's, which is what Collector expects; declaring
        # "action_log_prob" there makes a Collector keep it (it drops undeclared keys)
        self.spec = Composite(action=action_spec, action_log_prob=Unbounded(shape=(), dtype=torch.float32))
        self.action_dim = action_dim
        self.exploration_scale = float(exploration_scale)
        self.eps = float(eps)
        if isinstance(controller, TensorDictModuleBase):  # self.stateful
            self.controller_in_keys = list(controller.in_keys)
            self.controller_out_key = controller.out_keys[0]
            self.state_out_keys = [k for k in controller.out_keys[1:]]
        else:
            if isinstance(in_keys, (str, tuple)):
                in_keys = [in_keys]
            self.controller_in_keys = list(in_keys)
            self.controller_out_key = None
            self.state_out_keys = []
        self.in_keys = list(self.controller_in_keys)
        self.out_keys = ["loc", "action", "action_log_prob", *self.state_out_keys]

    def _controller_action(self, tensordict: TensorDictBase, write_state: bool) -> torch.Tensor:
        with torch.no_grad():
            if self.stateful:
                if write_state:
                    out = self.controller(tensordict)
                else:
                    out = self._run_on_inputs(tensordict)
                action = out.get(self.controller_out_key)
            else:
                action = self.controller(*(tensordict.get(k) for k in self.controller_in_keys))
        action = torch.as_tensor(action)
        if action.shape[-1:] != (self.action_dim,):
            raise ValueError(
                f"the controller returned an action of shape {tuple(action.shape)}; expected a last dim of {self.action_dim}."
            )
        return action

    def _clamp(self, action: torch.Tensor) -> torch.Tensor:
        return action.clamp(-1 + self.eps, 1 - self.eps)  # the deterministic action, and atanh's domain

    def _loc(self, action: torch.Tensor) -> torch.Tensor:
        return torch.atanh(self._clamp(action))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # a stateful controller writes its next state (and its raw action, overwritten below)
        action = self._controller_action(tensordict, write_state=True)
        loc = self._loc(action)
        tensordict.set("loc", loc)
        if exploration_type() == ExplorationType.RANDOM:
            action = squashed_normal_sample(loc, self.exploration_scale)
        else:
            action = self._clamp(action)
        tensordict.set("action", action)
        tensordict.set("action_log_prob", squashed_normal_log_prob(loc, self.exploration_scale, action))
        return tensordict

    def advance_state(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes only the controller's next state (``("next", state_key)``) into ``tensordict``.

        For a mixture that acts with another module's action: the oscillator
        must still advance at every step. A no-op for a plain callable.
        """
        if self.stateful:
            out = self._run_on_inputs(tensordict)
            for key in self.state_out_keys:
                tensordict.set(key, out.get(key))
        return tensordict

    def _run_on_inputs(self, tensordict: TensorDictBase) -> TensorDictBase:
        # a fresh tensordict holding only the inputs: nothing is written into ``tensordict``
        with torch.no_grad():
            return self.controller(tensordict.select(*self.controller_in_keys, strict=False))

    def greedy_action(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The deterministic action ``clamp(a(x), -1 + eps, 1 - eps)`` at the states of ``tensordict`` (writes nothing).

        What :meth:`forward` writes outside ``RANDOM``. A mixture that acts greedily with this
        controller takes this action, not ``tanh(loc)``: the round trip ``tanh(atanh(a))`` moves
        it by up to one float32 ulp, enough to change an open-loop gait's episode by thousands.
        """
        return self._clamp(self._controller_action(tensordict, write_state=False))

    def dist_params(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, float]:
        """The pre-tanh ``(loc, exploration_scale)`` at the states of ``tensordict`` (writes nothing)."""
        return self._loc(self._controller_action(tensordict, write_state=False)), self.exploration_scale

    def log_density(self, tensordict: TensorDictBase, action: torch.Tensor | None = None) -> torch.Tensor:
        """``log pi(u|x)`` of the exploration density at ``action`` (default: ``tensordict["action"]``), shape ``batch``."""
        action = tensordict.get("action") if action is None else action
        loc, scale = self.dist_params(tensordict)
        return squashed_normal_log_prob(loc, scale, action)
