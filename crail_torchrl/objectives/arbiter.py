"""The arbiter: one critic that scores every module's action, so that Eq. 2 compares values of one estimator.

Eq. 2 of the paper weighs the modules by ``softmax(beta * V_i(x))``, each V_i estimated by module i
itself. Those estimates carry each estimator's own bias (DPG's Q(x, mu(x)) is optimistic, SAC's soft
V holds an entropy bonus, REINFORCE's Monte Carlo V sees its window), so the softmax follows
optimism. The arbiter replaces the V_i of Eq. 2 by one action-value critic's score of each module's
action, every module scored by the same Q:

    V_i(x) = E_{u ~ pi_i(.|x)} Q(x, u)            (here: Q at the mean action, or over fixed draws)

Q is trained off-policy on the shared buffer with a TD target that follows the mixture at x':

    y = r + gamma (1 - terminated) sum_i alpha_i(x') V_i'(x')     (bootstrap="mixture")
    y = r + gamma (1 - terminated) max_i V_i'(x')                 (bootstrap="max", as IBRL)
    y_i = r + gamma (1 - terminated) V_i'(x'), one head Q_i each  (bootstrap="module")

with V_i' scored by the target critic and alpha(x') the mixture's own weights. With ``n_steps = n > 1`` the
arbiter trains on windows of n stored steps and bootstraps after the steps its target policy took:

    y_i = sum_{k<m_i} gamma^k r_k + gamma^{m_i} (1 - terminated) V_i'(x_{m_i})                 (n-step)

with m_i the steps from the window's start up to (at most n) while module i acted (``"module"``: the
stored ``mixture_component``; step 0 counts whatever acted, since Q(x, u) conditions on it) and the
episode went on, and ``m = n`` up to the episode's end under ``"mixture"`` (every stored step is the
mixture's). A module held for many steps (``MixtureActor(hold_steps=k)``) is then valued from its
own returns over up to n steps instead of n bootstraps. Under "mixture",
Q(x, u) is the value of acting with u and following pi_bar after, and a softmax over it is an
improvement step on pi_bar; its gaps between modules are one step's advantages. Under "module",
the critic has one output per module and head i evaluates module i's own policy (TD(0) with module
i's action at x', as a deterministic-policy critic is trained off-policy): V_i(x) = Q_i(x, a_i(x))
is the return of following module i, every module evaluated by the same estimator on the same data.
The weights stay functions of the state alone, so the stored densities, the importance ratios and
the BC term keep their meaning (docs/learner.md, "The arbiter").
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey
from tensordict.nn import TensorDictParams
from torchrl.data import Composite
from torchrl.objectives import LossModule, ValueEstimators
from torchrl.objectives.utils import distance_loss
from torchrl.objectives.value.functional import td0_return_estimate

from crail_torchrl.compat import set_unregistered
from crail_torchrl.utils import check_coef

__all__ = ["ARBITER_BOOTSTRAPS", "ARBITER_SCALES", "ArbiterLoss"]

ARBITER_BOOTSTRAPS = ("mixture", "max", "module")
ARBITER_SCALES = ("none", "gap")


class ArbiterLoss(LossModule):
    r"""Trains one critic Q(x, u) whose scores of the modules' actions are the mixing values of Eq. 2.

    - **Scores.** ``module_values(td)`` is ``[*batch, M]``: ``Q(x, tanh(loc_i(x)))`` for every module
      ``i`` (``samples=0``, the mean action; a DPG actor's or a fixed controller's own action), or the
      mean over ``samples`` fixed standard-normal draws ``eps_k`` of ``Q(x, tanh(loc_i + scale_i eps_k))``
      (common random numbers: the score stays a function of the state). With ``num_qvalue_nets > 1``
      the nets' minimum (pessimism). Under ``bootstrap="module"`` module i is scored by output i.
    - **Mixing values** (what the softmax of Eq. 2 sees), ``mixing_values(td)``: the scores
      (``scale="none"``), or their gaps to the mean score over the modules divided by a running mean
      of the absolute gap (``scale="gap"``), so that ``beta`` is free of the reward scale.
    - **Training** (``forward``): the TD(0) error of Q at the stored ``(x, u)`` against the target of
      ``bootstrap`` (module docstring), the target critic's parameters updated by torchrl's
      ``SoftUpdate``; ``loss_arbiter`` is the mean squared error (``loss_function``). With ``n_steps > 1`` the
      batch is ``[B, n_steps]`` windows of consecutive stored steps (``EpisodeWindowSampler(n_steps)``), Q is
      fitted at each window's first step and the target is the n-step one of the module docstring.

    The loss reads its batch and writes nothing into it.

    Args:
        qvalue_network (TensorDictModule): ``Q(x, u)``, reading ``"observation"`` and ``"action"``
            (``make_critic(preset, "Q", obs_dim, act_dim)``); its network takes both tensors and has one
            output, or one per module under ``bootstrap="module"`` (``make_critic(..., outputs=M)``).
        actors (sequence): the M modules' actors, in mixture order, each with
            ``dist_params(td) -> (loc, scale)`` in pre-tanh space (learning modules and fixed controllers).

    Keyword Args:
        beta (float): the inverse temperature of the weights in the target (the mixture's). Defaults to 1.
        num_qvalue_nets (int): Q networks (vmapped); scores and targets take their minimum. Defaults to 1.
        samples (int): action draws per module (0: the mean action). Defaults to 0.
        bootstrap (str): ``"module"``, ``"mixture"`` or ``"max"``. Defaults to ``"module"``.
        scale (str): ``"none"`` or ``"gap"``. Defaults to ``"none"``.
        gap_decay (float): the running gap's smoothing per update, in [0, 1). Defaults to 0.99.
        n_steps (int): steps of the TD target (1: TD(0) on transitions; n > 1: the n-step target of the
            module docstring on ``[B, n]`` windows; ``"module"`` and ``"mixture"`` only). Defaults to 1.
        acted_only (bool): under ``"module"``, head i is fitted only at the steps (the windows' first steps)
            where module i acted (the stored ``component``), so that no head extrapolates to the other modules'
            actions; a head whose module acted nowhere in a batch is not moved by it. Defaults to ``False``
            (every head at every step, off-policy).
        loss_function (str): torchrl's ``distance_loss`` name. Defaults to ``"l2"``.
        names (sequence of str, optional): module names, for error messages.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from crail_torchrl.modules import make_actor, make_critic
        >>> from crail_torchrl.objectives import ArbiterLoss
        >>> spec = Bounded(-1.0, 1.0, (2,))
        >>> actors = [make_actor("NN", "stochastic", 3, spec), make_actor("RBF", "deterministic", 3, spec)]
        >>> arbiter = ArbiterLoss(make_critic("NN256", "Q", 3, 2, outputs=2), actors)
        >>> arbiter.make_value_estimator(gamma=0.99)
        >>> batch = TensorDict({"observation": torch.randn(8, 3), "action": torch.rand(8, 2) * 2 - 1,
        ...     "next": {"observation": torch.randn(8, 3), "reward": torch.randn(8, 1),
        ...              "done": torch.zeros(8, 1, dtype=torch.bool), "terminated": torch.zeros(8, 1, dtype=torch.bool)}}, [8])
        >>> sorted(arbiter(batch).keys())
        ['loss_arbiter', 'pred_value', 'target_value', 'value_gap']
        >>> arbiter.module_values(batch).shape
        torch.Size([8, 2])
    """

    @dataclass
    class _AcceptedKeys:
        """The keys the arbiter reads (``set_keys(reward=...)``).

        Attributes:
            action (NestedKey): the stored action u. Defaults to ``"action"``.
            reward (NestedKey): under ``"next"``. Defaults to ``"reward"``.
            terminated (NestedKey): under ``"next"``; no bootstrap where set. Defaults to ``"terminated"``.
            done (NestedKey): under ``"next"``; an n-step return stops at it. Defaults to ``"done"``.
            component (NestedKey): the index of the module that acted at a step (``MixtureActor``'s
                ``component_key``); read by n-step targets under ``"module"``. Defaults to ``"mixture_component"``.
        """

        action: NestedKey = "action"
        reward: NestedKey = "reward"
        terminated: NestedKey = "terminated"
        done: NestedKey = "done"
        component: NestedKey = "mixture_component"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0
    qvalue_network: TensorDictModule
    qvalue_network_params: TensorDictParams
    target_qvalue_network_params: TensorDictParams
    out_keys = ["loss_arbiter", "pred_value", "target_value", "value_gap"]

    def __init__(
        self,
        qvalue_network: TensorDictModule,
        actors: Sequence[TensorDictModuleBase],
        *,
        beta: float = 1.0,
        num_qvalue_nets: int = 1,
        samples: int = 0,
        bootstrap: str = "module",
        scale: str = "none",
        gap_decay: float = 0.99,
        n_steps: int = 1,
        acted_only: bool = False,
        loss_function: str = "l2",
        names: Sequence[str] | None = None,
    ) -> None:
        super().__init__()
        actors = list(actors)
        names = list(names) if names is not None else [f"module_{i}" for i in range(len(actors))]
        if not actors:
            raise ValueError("the arbiter scores at least one module's actor, got none.")
        if len(names) != len(actors):
            raise ValueError(f"got {len(actors)} actors and {len(names)} names {names}; give one name each.")
        for name, actor in zip(names, actors):
            if not hasattr(actor, "dist_params"):
                raise TypeError(f"module {name!r}: the arbiter scores actors with dist_params(td) -> (loc, scale); "
                                f"{type(actor).__name__} has none.")
        if bootstrap not in ARBITER_BOOTSTRAPS:
            raise ValueError(f"Unknown arbiter bootstrap {bootstrap!r}; valid: {list(ARBITER_BOOTSTRAPS)}.")
        if scale not in ARBITER_SCALES:
            raise ValueError(f"Unknown arbiter scale {scale!r}; valid: {list(ARBITER_SCALES)}.")
        for key, value, least in (("num_qvalue_nets", num_qvalue_nets, 1), ("samples", samples, 0), ("n_steps", n_steps, 1)):
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ValueError(f"arbiter {key} must be an integer >= {least}, got {value!r}.")
        if n_steps > 1 and bootstrap == "max":
            raise ValueError("arbiter n_steps > 1 follows the policy that acted (bootstrap='module': each module on its "
                             "own steps; 'mixture': every step), but bootstrap='max' evaluates a greedy policy no stored "
                             "step followed; use n_steps=1 with 'max'.")
        if acted_only and bootstrap != "module":
            raise ValueError(f"arbiter acted_only fits head i at module i's own steps, so it needs bootstrap='module' "
                             f"(one head per module), got bootstrap={bootstrap!r}.")
        if not (isinstance(gap_decay, (int, float)) and 0 <= gap_decay < 1):
            raise ValueError(f"arbiter gap_decay must be in [0, 1), got {gap_decay!r}.")
        self.beta = check_coef("beta", beta)
        self.num_qvalue_nets, self.samples, self.bootstrap, self.scale = num_qvalue_nets, samples, bootstrap, scale
        self.gap_decay, self.loss_function, self.names = float(gap_decay), loss_function, names
        self.n_steps, self.acted_only = n_steps, bool(acted_only)
        # the actors belong to their modules: registered here, their parameters would join this loss's
        # optimiser; a reference, not a submodule (compat.py)
        set_unregistered(self, "_actors", actors)
        outputs = self._outputs(qvalue_network)
        wanted = len(actors) if bootstrap == "module" else 1
        if outputs is not None and outputs != wanted:
            raise ValueError(f"bootstrap={bootstrap!r} needs a Q network with {wanted} output(s) (one per module "
                             f"under 'module', else one), got {outputs}: make_critic(..., outputs={wanted}).")
        self.convert_to_functional(
            qvalue_network, "qvalue_network", expand_dim=num_qvalue_nets if num_qvalue_nets > 1 else None,
            create_target_params=True,
        )
        act_dim = self._action_dim(actors[0], names[0])
        noise = torch.randn(samples, act_dim, generator=torch.Generator().manual_seed(0)) if samples else torch.zeros(0, act_dim)
        self.register_buffer("noise", noise)  # eps_k of the scores, fixed
        self.register_buffer("gap", torch.zeros(()))  # running mean |V_i - mean_j V_j| (scale="gap"); 0: not yet seen
        self.gamma: float | None = None

    @staticmethod
    def _outputs(qvalue_network: TensorDictModule) -> int | None:
        """The Q network's output size, read from its last linear layer (``None`` when it has none)."""
        linear = [m for m in qvalue_network.modules() if isinstance(m, torch.nn.Linear)]
        return linear[-1].out_features if linear else None

    @staticmethod
    def _action_dim(actor: TensorDictModuleBase, name: str) -> int:
        spec = getattr(actor, "spec", None)
        if isinstance(spec, Composite):
            spec = spec.get("action", None)
        if spec is None:
            raise ValueError(f"module {name!r}: {type(actor).__name__} declares no action spec; the arbiter needs one.")
        return int(spec.shape[-1])

    @property
    def actors(self) -> list[TensorDictModuleBase]:
        return list(self._actors)

    # ----------------------------------------------------------------- another set of modules
    def output_keys(self) -> list[str]:
        """The flat keys (as ``named_parameters`` after ``qvalue_network_params.``) of the Q network's last linear
        layer: one row per module under ``bootstrap="module"``."""
        last = [n for n, m in self.qvalue_network.module.named_modules() if isinstance(m, torch.nn.Linear)][-1]
        return [f"module.{last}.weight", f"module.{last}.bias"]

    def resize_like(self, key: str, tensor: torch.Tensor, keep: Sequence[int | None]) -> torch.Tensor:
        """``tensor`` (a parameter of this arbiter, or its optimiser state, under flat ``key``) for a set of modules
        in which module ``i`` was module ``keep[i]`` of this one (``None``: a new module). Under
        ``bootstrap="module"`` the output rows follow their modules, and a new module's row starts at the mean of
        the others (its score starts at the pooled estimate); every other tensor is kept as it is."""
        if self.bootstrap != "module" or key not in self.output_keys():
            return tensor.clone()
        dim = -2 if key.endswith("weight") else -1
        mean = tensor.mean(dim, keepdim=True)
        rows = [mean if k is None else tensor.narrow(dim, k, 1) for k in keep]
        return torch.cat(rows, dim)

    @torch.no_grad()
    def load_resized(self, source: "ArbiterLoss", keep: Sequence[int | None]) -> None:
        """Takes ``source``'s critic, target critic and running gap over this arbiter's modules (``keep``: as in
        :meth:`resize_like`, ``source``'s index of each of this arbiter's modules, ``None`` for a new one)."""
        if len(keep) != len(self.actors):
            raise ValueError(f"keep names {len(keep)} modules; this arbiter scores {len(self.actors)}.")
        for params, old in ((self.qvalue_network_params, source.qvalue_network_params),
                            (self.target_qvalue_network_params, source.target_qvalue_network_params)):
            for key, value in old.flatten_keys(".").items():
                params.get(tuple(key.split("."))).data.copy_(source.resize_like(key, value.data, keep))
        self.gap.copy_(source.gap)

    # ----------------------------------------------------------------- value estimator
    def make_value_estimator(self, value_type: ValueEstimators | None = None, **hyperparams: float) -> None:
        """The TD(0) target of the module docstring; ``gamma`` is its one hyperparameter."""
        value_type = self.default_value_estimator if value_type is None else value_type
        if value_type != ValueEstimators.TD0:
            raise NotImplementedError(f"the arbiter's target is TD(0) only, got {value_type}.")
        unknown = sorted(set(hyperparams) - {"gamma"})
        if unknown:
            raise TypeError(f"unknown value-estimator arguments {unknown}; the arbiter takes gamma.")
        gamma = hyperparams.get("gamma", 0.99)
        if not 0 <= gamma <= 1:
            raise ValueError(f"gamma must be in [0, 1], got {gamma!r}.")
        self.gamma = float(gamma)

    # ------------------------------------------------------------------------- scores
    def _q(self, params: TensorDictBase, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q of every net at (x, u), ``[H, *batch, K]`` (K outputs); ``action`` may carry leading dims over
        ``observation``'s."""
        observation = observation.expand(*action.shape[:-1], observation.shape[-1])

        def one(p: TensorDictBase) -> torch.Tensor:
            # a functional call, not p.to_module: to_module turns the target's plain tensors into
            # parameters that require grad (tensordict 0.14), and the target must stay a constant
            flat = dict(p.get("module").flatten_keys(".").items())
            return torch.func.functional_call(self.qvalue_network.module, flat, (observation, action))

        if self.num_qvalue_nets == 1:
            return one(params).unsqueeze(0)
        return torch.vmap(one)(params)

    def actions(self, tensordict: TensorDictBase, locs: torch.Tensor | None = None,
                scales: torch.Tensor | None = None) -> torch.Tensor:
        """The scored actions ``[M, S, *batch, d]`` (S = max(samples, 1)), from the modules' ``(loc, scale)``
        (``[M, *batch, d]``, computed when not given)."""
        if locs is None or scales is None:
            locs, scales = self._dist_params([tensordict] * len(self.actors))
        if not self.samples:
            return torch.tanh(locs).unsqueeze(1)
        eps = self.noise.reshape(1, self.samples, *([1] * (locs.ndim - 2)), -1)
        return torch.tanh(locs.unsqueeze(1) + scales.unsqueeze(1) * eps)

    def _dist_params(self, states: Sequence[TensorDictBase]) -> tuple[torch.Tensor, torch.Tensor]:
        """Module i's ``(loc, scale)`` at ``states[i]``, stacked: ``[M, *batch, d]`` each."""
        params = [a.dist_params(td) for a, td in zip(self.actors, states)]
        locs = torch.stack([p[0] for p in params])
        scales = torch.stack([torch.as_tensor(p[1], dtype=p[0].dtype, device=p[0].device).expand_as(p[0])
                              for p in params])
        return locs, scales

    def _by_module(self, q: torch.Tensor) -> torch.Tensor:
        """``[M, S, *B, K]`` Q values of the modules' actions -> their scores ``[*B, M]`` (module i by output i
        under ``bootstrap="module"``; the mean over the S draws)."""
        if self.bootstrap == "module":
            index = torch.arange(q.shape[0], device=q.device).reshape(-1, *([1] * (q.ndim - 1)))
            q = q.gather(-1, index.expand(*q.shape[:-1], 1))
        return q.squeeze(-1).mean(1).movedim(0, -1)

    def _scores(self, params: TensorDictBase, tensordict: TensorDictBase, locs: torch.Tensor | None,
                scales: torch.Tensor | None) -> torch.Tensor:
        actions = self.actions(tensordict, locs, scales)  # [M, S, *B, d]
        return self._by_module(self._q(params, tensordict.get("observation"), actions).min(0).values)  # [*B, M]

    def _scores_each(self, params: TensorDictBase, states: Sequence[TensorDictBase]) -> torch.Tensor:
        """Module i scored at its own ``states[i]`` (each of batch ``[B]``): ``[B, M]``."""
        locs, scales = self._dist_params(states)
        observation = torch.stack([td.get("observation") for td in states]).unsqueeze(1)  # [M, 1, B, o]
        q = self._q(params, observation, self.actions(states[0], locs, scales)).min(0).values  # [M, S, B, K]
        return self._by_module(q)

    @torch.no_grad()
    def module_values(self, tensordict: TensorDictBase, locs: torch.Tensor | None = None,
                      scales: torch.Tensor | None = None) -> torch.Tensor:
        """V_i(x) = Q(x, a_i(x)) for every module, ``[*batch, M]``, with the online critic."""
        return self._scores(self.qvalue_network_params, tensordict, locs, scales)

    def normalize(self, values: torch.Tensor) -> torch.Tensor:
        """Scores -> mixing values: unchanged (``scale="none"``) or gaps over the running gap (``"gap"``)."""
        if self.scale == "none":
            return values
        gaps = values - values.mean(-1, keepdim=True)
        return gaps / self.gap.clamp_min(1e-6) if self.gap > 0 else gaps

    @torch.no_grad()
    def mixing_values(self, tensordict: TensorDictBase, locs: torch.Tensor | None = None,
                      scales: torch.Tensor | None = None) -> torch.Tensor:
        """What Eq. 2's softmax sees, ``[*batch, M]``: ``alpha = softmax(beta * mixing_values)``."""
        return self.normalize(self.module_values(tensordict, locs, scales))

    # ----------------------------------------------------------------------- training
    def _bootstrap(self, nxt: TensorDictBase) -> torch.Tensor:
        """The value followed after x' = ``nxt``: ``[*B, M]`` (``"module"``: V_i'(x') each) or ``[*B, 1]``."""
        target = self._scores(self.target_qvalue_network_params, nxt, None, None)  # V_i'(x'), [*B, M]
        if self.bootstrap == "module":  # each head follows its own module
            return target
        if self.bootstrap == "max":
            return target.max(-1, keepdim=True).values
        # the mixture's own weights at x' (online critic, as the mixture acts)
        weights = torch.softmax(self.beta * self.mixing_values(nxt), -1)
        return (weights * target).sum(-1, keepdim=True)

    @torch.no_grad()
    def target_value(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``y`` of the module docstring at every transition of ``tensordict`` (at every window's first step with
        ``n_steps > 1``): ``[*batch, 1]``, or ``[*batch, M]`` (one per module) under ``bootstrap="module"``."""
        if self.gamma is None:
            raise RuntimeError("call arbiter.make_value_estimator(gamma=...) before training it.")
        if self.n_steps > 1:
            return self._n_step_target(self._check_windows(tensordict))
        nxt = tensordict.get("next")
        next_value = self._bootstrap(nxt)
        keys = self.tensor_keys
        shape = (*next_value.shape[:-1], 1)
        reward = nxt.get(keys.reward).reshape(shape).to(next_value.dtype).expand_as(next_value)
        terminated = nxt.get(keys.terminated).reshape(shape).expand_as(next_value)
        return td0_return_estimate(self.gamma, next_value, reward, terminated)

    def _check_windows(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims != 2 or tensordict.shape[-1] != self.n_steps:
            raise ValueError(f"n_steps={self.n_steps}: the arbiter trains on windows of shape [B, {self.n_steps}] of "
                             f"consecutive steps (EpisodeWindowSampler({self.n_steps}), reshaped), got a batch of shape "
                             f"{list(tensordict.shape)}.")
        return tensordict

    def _n_step_target(self, windows: TensorDictBase) -> torch.Tensor:
        """The n-step target of the module docstring at each window's first step, ``[B, M]`` or ``[B, 1]``."""
        keys, gamma = self.tensor_keys, float(self.gamma)  # type: ignore[arg-type]
        nxt = windows.get("next")
        (batch, n), device = windows.shape, windows.device
        reward = nxt.get(keys.reward).reshape(batch, n).float()
        terminated = nxt.get(keys.terminated).reshape(batch, n).float()
        went_on = ~nxt.get(keys.done).reshape(batch, n)[:, :-1, None]  # step k >= 1 is in the episode of step 0
        if self.bootstrap == "module":  # step k >= 1 is module i's return while module i acted
            acted = windows.get(keys.component).reshape(batch, n)[:, 1:, None]
            went_on = went_on & (acted == torch.arange(len(self.actors), device=device))
        steps = 1 + went_on.long().cumprod(1).sum(1)  # m_i in 1..n, [B, K]
        discount = gamma ** torch.arange(n, device=device, dtype=reward.dtype)
        returns = (reward * discount).cumsum(1).gather(1, steps - 1)  # sum_{k<m} gamma^k r_k
        live = 1.0 - terminated.gather(1, steps - 1)
        rows = torch.arange(batch, device=device)
        if self.bootstrap == "module":  # head i after module i's own steps
            after = self._scores_each(self.target_qvalue_network_params,
                                      [nxt[rows, steps[:, i] - 1] for i in range(len(self.actors))])
        else:
            after = self._bootstrap(nxt[rows, steps[:, 0] - 1])
        return returns + gamma ** steps.to(reward.dtype) * live * after

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        target = self.target_value(tensordict)
        if self.n_steps > 1:  # Q is fitted at each window's first step
            tensordict = tensordict[:, 0]
        pred = self._q(self.qvalue_network_params, tensordict.get("observation"), tensordict.get(self.tensor_keys.action))
        error = distance_loss(pred, target.expand_as(pred), self.loss_function)  # [H, *B, K]: every net, every output
        if self.acted_only:  # head i where module i acted
            acted = tensordict.get(self.tensor_keys.component).reshape(*pred.shape[1:-1], 1)
            mask = (acted == torch.arange(pred.shape[-1], device=pred.device)).to(error.dtype).expand_as(error)
            loss = (error * mask).sum() / mask.sum().clamp_min(1.0)
        else:
            loss = error.mean()
        with torch.no_grad():
            if self.scale == "gap":  # the running scale of the gaps at replay states
                scores = self.module_values(tensordict)
                gap = (scores - scores.mean(-1, keepdim=True)).abs().mean()
                self.gap.copy_(torch.where(self.gap > 0, self.gap_decay * self.gap + (1 - self.gap_decay) * gap, gap))
        return TensorDict(
            {"loss_arbiter": loss, "pred_value": pred.detach().mean(), "target_value": target.mean(),
             "value_gap": self.gap.clone()}, [],
        )

