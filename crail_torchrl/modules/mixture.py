"""The CRAIL behaviour policy: a mixture of the modules' policies (Eq. 1 and Eq. 2)."""
from __future__ import annotations

import copy
import math
from typing import Any, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import TensorDictPrimer
from torchrl.envs.utils import ExplorationType, exploration_type

from crail_torchrl.compat import set_unregistered
from crail_torchrl.modules.densities import squashed_normal_log_prob, squashed_normal_sample
from crail_torchrl.utils import check_coef, check_finite

__all__ = ["MODES", "MixtureActor"]

MODES = ("stepwise", "episodic")


def _action_spec(actor: TensorDictModuleBase) -> Bounded:
    spec = getattr(actor, "spec", None)
    if isinstance(spec, Composite):
        spec = spec.get("action", None)
    if spec is None:
        raise ValueError(f"{type(actor).__name__} declares no action spec; every mixture component needs one.")
    return spec


def _describe(spec: TensorSpec) -> str:
    low, high = getattr(getattr(spec, "space", None), "low", None), getattr(getattr(spec, "space", None), "high", None)
    bounds = "" if low is None or high is None else f" in [{low.min().item()}, {high.max().item()}]"
    return f"{type(spec).__name__}(shape={tuple(spec.shape)}{bounds}, dtype={spec.dtype}, device={spec.device})"


class MixtureActor(TensorDictModuleBase):
    r"""Acts with pi_bar(u|x) = sum_i alpha(i|x) pi_i(u|x), alpha = softmax(beta V_i(x)).

    - **Weights** (Eq. 2): ``alpha(.|x) = softmax(beta * (V(x) - b))`` over
      the M components, ``V_i`` read from each component's value module and
      ``b_i`` its entry of the buffer ``value_offsets`` (zeros, the paper's
      Eq. 2, unless set: :meth:`set_value_offsets`, for example by
      :func:`~crail_torchrl.learner.calibrate_values` with each module's
      measured optimism). With a ``scorer`` (an
      :class:`~crail_torchrl.objectives.ArbiterLoss`), ``V(x)`` is instead the
      scorer's ``mixing_values``: one critic's score of every component's
      action, every component scored by the same estimator.
    - **Acting.** Under ``ExplorationType.RANDOM`` (a ``Collector``'s
      default) it samples a component ``i ~ alpha(.|x)`` and then
      ``u ~ pi_i(.|x)``. Otherwise it takes the most probable component and
      its deterministic action ``tanh(loc_i(x))``, or, for a component with a
      ``greedy_action(td)`` method (a :class:`~crail_torchrl.modules.FixedPolicy`),
      that action exactly: a greedy mixture that selects a fixed controller
      acts as the controller alone does, bit for bit.
    - **Modes.** ``"stepwise"`` (Alg. 1) reselects at every step.
      ``"episodic"`` (Alg. 2) selects from ``alpha(.|x_0)`` where an episode
      starts (``"is_init"``) and keeps that component for the whole episode,
      across collector batches: the choice is carried in the tensordict
      under ``component_key``; add :meth:`make_tensordict_primer` to the env.
      ``"stepwise"`` with ``hold_steps=k > 1`` (our addition, for stateful
      controllers such as a CPG, whose gait does not survive being
      interleaved with another policy's actions) reselects from
      ``alpha(.|x_t)`` where an episode starts and then every ``k`` steps,
      keeping the component in between; the steps held are carried under
      ``held_steps_key``. The greedy policy follows the same rule.
    - **Writes** ``"action"``; ``"action_log_prob"`` = log pi_bar(u|x) =
      ``logsumexp_i(log alpha_i + log pi_i(u|x))`` (Eq. 1, in log space);
      ``weights_key`` (alpha, ``[*batch, M]``); ``values_key`` (the
      V_i(x) - b_i behind those weights, ``[*batch, M]``); ``component_key`` (the chosen
      index); ``"selected_log_prob"`` = log pi_selected(u|x), for CLIS's
      truncated ratio.

    Stateful components (fixed controllers with an internal state, such as
    the CPG) advance their state at every step, selected or not.

    **Checks.** Components whose action specs differ in any way (class, shape,
    bounds, dtype, device) are a ``ValueError`` at construction. ``forward``
    raises :class:`~crail_torchrl.utils.NonFiniteInputError` naming the input
    (``"observation"``, say) when it holds a NaN or an inf, before anything is
    sampled (``mixture.check_inputs = False`` turns this off; it is skipped
    inside ``torch.compile``).

    Args:
        actors (sequence): M >= 1 actors with ``dist_params(td) -> (loc, scale)``
            (our ``StochasticActor``, ``DeterministicActor``, ``FixedPolicy``).
        values (sequence): M TensorDict modules writing ``value_key`` (V_i(x));
            for a learning module, its loss's ``state_value_network()``. With a
            ``scorer`` they are each component's own value, kept for diagnostics
            (:meth:`state_values`), and Eq. 2 reads the scorer.

    Keyword Args:
        beta (float): the inverse temperature, >= 0. Defaults to 1.
        mode (str): ``"stepwise"`` or ``"episodic"``. Defaults to ``"stepwise"``.
        names (sequence of str, optional): component names, for logs.
        value_key (str): what the value modules write. Defaults to ``"state_value"``.
        component_key (str): defaults to ``"mixture_component"``.
        weights_key (str): defaults to ``"mixture_weights"``.
        values_key (str): defaults to ``"mixture_values"``.
        hold_steps (int): in ``"stepwise"`` mode, the number of steps a selected component keeps
            acting before the next selection (1: every step, Alg. 1). Defaults to 1.
        held_steps_key (str): with ``hold_steps > 1``, how many steps the current component has
            acted. Defaults to ``"mixture_held_steps"``.
        scorer (optional): the source of Eq. 2's values instead of ``values``: an object with
            ``mixing_values(td, locs, scales) -> [*batch, M]`` (from the components' pre-tanh
            ``(loc, scale)``, ``[M, *batch, d]``) and a ``beta`` that follows this mixture's.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from crail_torchrl.modules import MixtureActor, make_actor, make_critic
        >>> spec = Bounded(-1.0, 1.0, (2,))
        >>> actors = [make_actor("RBF", "stochastic", 3, spec), make_actor("NN", "deterministic", 3, spec)]
        >>> values = [make_critic("RBF", "V", 3), make_critic("NN", "V", 3)]
        >>> mixture = MixtureActor(actors, values, beta=0.0)
        >>> td = mixture(TensorDict({"observation": torch.randn(4, 3)}, [4]))
        >>> td["mixture_weights"][0]
        tensor([0.5000, 0.5000])
        >>> td["action_log_prob"].shape
        torch.Size([4])
    """

    value_offsets: torch.Tensor  # b of Eq. 2, a buffer

    def __init__(
        self,
        actors: Sequence[TensorDictModuleBase],
        values: Sequence[TensorDictModuleBase],
        *,
        beta: float = 1.0,
        mode: str = "stepwise",
        names: Sequence[str] | None = None,
        value_key: str = "state_value",
        component_key: str = "mixture_component",
        weights_key: str = "mixture_weights",
        values_key: str = "mixture_values",
        scorer: Any = None,
        hold_steps: int = 1,
        held_steps_key: str = "mixture_held_steps",
    ):
        super().__init__()
        actors, values = list(actors), list(values)
        if len(actors) < 1:
            raise ValueError("a mixture needs at least one component (M >= 1), got none.")
        if len(values) != len(actors):
            raise ValueError(f"got {len(actors)} actors but {len(values)} value modules; each component needs both.")
        if mode not in MODES:
            raise ValueError(f"Unknown mode {mode!r}; valid modes: {list(MODES)}.")
        if isinstance(hold_steps, bool) or not isinstance(hold_steps, int) or hold_steps < 1:
            raise ValueError(f"hold_steps must be an integer >= 1 (1: reselect at every step), got {hold_steps!r}.")
        if mode == "episodic" and hold_steps != 1:
            raise ValueError(f"hold_steps={hold_steps} applies to mode='stepwise'; mode='episodic' holds its choice for "
                             f"the whole episode (Alg. 2): use one or the other.")
        names = list(names) if names is not None else [f"module_{i}" for i in range(len(actors))]
        if len(names) != len(actors) or len(set(names)) != len(names):
            raise ValueError(f"names must be {len(actors)} distinct strings, got {names}.")
        specs = [_action_spec(a) for a in actors]
        for name, spec in zip(names[1:], specs[1:]):
            if spec != specs[0]:  # class, shape, bounds, dtype and device: every component acts in one space
                raise ValueError(
                    f"action specs disagree: every component of a mixture must act in the same space, but "
                    f"{names[0]!r} has {_describe(specs[0])} and {name!r} has {_describe(spec)}."
                )
        # beta lives in a one-element list that as_stepwise() views share
        set_unregistered(self, "_beta", [check_coef("beta", beta)])
        # Kept out of the module registry: the components belong to their
        # learning modules (and losses), not to the behaviour policy.
        set_unregistered(self, "actors", actors)
        set_unregistered(self, "values", values)
        self.names = names
        self.mode = mode
        self.check_inputs = True  # forward checks that its inputs are finite (one device sync a call)
        self.spec = Composite(action=specs[0])  # a Collector reads the policy's spec as a Composite
        self.value_key = value_key
        self.component_key = component_key
        self.weights_key = weights_key
        self.values_key = values_key
        self.hold_steps = hold_steps
        self.held_steps_key = held_steps_key
        # the scorer is trained by its owner (the learner): a reference, not a submodule (compat.py)
        set_unregistered(self, "_scorer", scorer)
        if scorer is not None:
            scorer.beta = self.beta
        self.register_buffer("value_offsets", torch.zeros(len(actors)))  # b_i, subtracted from V_i in Eq. 2
        self._set_keys()

    def _set_keys(self) -> None:
        """``in_keys`` and ``out_keys`` from the components (again after :meth:`add_component`)."""
        in_keys: list = []
        for m in self.actors + self.values:
            in_keys += [k for k in m.in_keys if k not in in_keys]
        self.in_keys = in_keys + [k for k in self._carried_keys() if k not in in_keys]
        state_keys = [k for a in self.actors for k in getattr(a, "state_out_keys", [])]
        self.out_keys = ["action", "action_log_prob", "selected_log_prob", self.weights_key, self.values_key,
                         self.component_key, *([self.held_steps_key] if self.hold_steps > 1 else []), *state_keys]

    def _carried_keys(self) -> list[str]:
        """What the selection rule reads back from the previous step."""
        if self.mode == "episodic":
            return ["is_init", self.component_key]
        if self.hold_steps > 1:
            return ["is_init", self.component_key, self.held_steps_key]
        return []

    @property
    def num_components(self) -> int:
        return len(self.actors)

    # ------------------------------------------------------------------ a changing set of components
    def add_component(self, actor: TensorDictModuleBase, value: TensorDictModuleBase, name: str, offset: float = 0.0,
                      scorer: Any = None) -> None:
        """Appends a component (its actor, its value module, its name, its offset b of Eq. 2), last in order.
        ``scorer``: the scorer over the new set of components, when the mixture has one."""
        if name in self.names:
            raise ValueError(f"a component named {name!r} is already in the mixture {self.names}.")
        spec = _action_spec(actor)
        if spec != self.spec["action"]:
            raise ValueError(f"action specs disagree: every component of a mixture must act in the same space, but "
                             f"the mixture acts in {_describe(self.spec['action'])} and {name!r} in {_describe(spec)}.")
        self._check_scorer(scorer, len(self.actors) + 1)
        self.actors.append(actor)
        self.values.append(value)
        self.names.append(name)
        self.value_offsets = torch.cat([self.value_offsets, self.value_offsets.new_tensor([float(offset)])])
        self._replace_scorer(scorer)
        self._set_keys()

    def remove_component(self, name: str, scorer: Any = None) -> None:
        """Removes component ``name`` (its actor and value module are left as they are). At least one stays.
        ``scorer``: the scorer over the remaining components, when the mixture has one."""
        if name not in self.names:
            raise ValueError(f"no component named {name!r}; the components are {self.names}.")
        if len(self.names) == 1:
            raise ValueError(f"{name!r} is the mixture's last component; a mixture needs at least one (M >= 1).")
        self._check_scorer(scorer, len(self.actors) - 1)
        i = self.names.index(name)
        del self.actors[i], self.values[i], self.names[i]
        self.value_offsets = torch.cat([self.value_offsets[:i], self.value_offsets[i + 1:]])
        self._replace_scorer(scorer)
        self._set_keys()

    def _check_scorer(self, scorer: Any, count: int) -> None:
        if (scorer is None) != (self.scorer is None):
            raise ValueError("a mixture with a scorer needs the scorer over its new set of components, and one "
                             "without a scorer takes none.")
        if scorer is not None and len(scorer.actors) != count:
            raise ValueError(f"the new scorer scores {len(scorer.actors)} actors; the mixture will have {count}.")

    def _replace_scorer(self, scorer: Any) -> None:
        if scorer is not None:
            set_unregistered(self, "_scorer", scorer)
            scorer.beta = self.beta

    @property
    def beta(self) -> float:
        """The inverse temperature of Eq. 2, >= 0."""
        return self._beta[0]

    @beta.setter
    def beta(self, value: float) -> None:
        self._beta[0] = check_coef("beta", value)
        if self.scorer is not None:  # its TD target follows the mixture's weights
            self.scorer.beta = self._beta[0]

    @property
    def scorer(self) -> Any:
        """The source of Eq. 2's values when it is not each component's own V_i (``None``: the paper's)."""
        return self._scorer

    def as_stepwise(self) -> "MixtureActor":
        """The same mixture (shared components and beta) in stepwise mode, reselecting at every step.

        This is the BC target pi_bar(.|x) for the losses: sampling it at a
        replay state must not reuse the component an episodic or held rollout stored.
        """
        if self.mode == "stepwise" and self.hold_steps == 1:
            return self
        carried = set(self._carried_keys()) - {"is_init"}
        view = copy.copy(self)
        view.mode, view.hold_steps = "stepwise", 1
        view.in_keys = [k for k in self.in_keys if k not in carried]
        view.out_keys = [k for k in self.out_keys if k != self.held_steps_key]
        return view

    @torch.no_grad()
    def state_values(self, tensordict: TensorDictBase) -> torch.Tensor:
        """V_i(x) for every component, as its value module computes it, shape ``[*batch, M]``."""
        out = []
        for value in self.values:
            td = value(tensordict.select(*value.in_keys, strict=False))
            out.append(td.get(self.value_key).reshape(tensordict.batch_size))
        return torch.stack(out, -1)

    def mixing_values(
        self, tensordict: TensorDictBase, params: tuple[torch.Tensor, torch.Tensor] | None = None
    ) -> torch.Tensor:
        """V_i(x) - b_i, what Eq. 2 compares, shape ``[*batch, M]`` (``b = value_offsets``).

        With a scorer, V_i(x) is its score of component i's action; ``params``, the components'
        ``(locs, scales)`` of :meth:`components_params`, saves computing them again."""
        if self.scorer is not None:
            locs, scales = self.components_params(tensordict) if params is None else params
            values = self.scorer.mixing_values(tensordict, locs, scales)
        else:
            values = self.state_values(tensordict)
        return values - self.value_offsets.to(values)

    def value_offsets_by_name(self) -> dict[str, float]:
        """b of Eq. 2 as a mapping component name -> offset (what :meth:`set_value_offsets` takes back)."""
        return dict(zip(self.names, self.value_offsets.tolist()))

    def set_value_offsets(self, offsets: "dict[str, float] | Sequence[float] | torch.Tensor") -> None:
        """Sets b of Eq. 2, ``alpha = softmax(beta * (V(x) - b))``: one finite number per component, a sequence in
        component order or a mapping name -> offset (components it leaves out keep theirs). Zeros are the
        paper's Eq. 2."""
        new = self.value_offsets.detach().clone()
        if isinstance(offsets, dict):
            unknown = sorted(set(offsets) - set(self.names))
            if unknown:
                raise ValueError(f"value offsets for unknown components {unknown}; the components are {self.names}.")
            for name, b in offsets.items():
                new[self.names.index(name)] = float(b)
        else:
            given = torch.as_tensor(offsets, dtype=new.dtype).reshape(-1)
            if given.numel() != new.numel():
                raise ValueError(
                    f"got {given.numel()} value offsets for {new.numel()} components {self.names}; give one each."
                )
            new = given.to(new.device)
        bad = [(name, b) for name, b in zip(self.names, new.tolist()) if not math.isfinite(b)]
        if bad:
            raise ValueError(f"value offsets must be finite numbers, got {dict(bad)}.")
        self.value_offsets.copy_(new)

    def log_weights(
        self, tensordict: TensorDictBase, params: tuple[torch.Tensor, torch.Tensor] | None = None
    ) -> torch.Tensor:
        """log alpha(i|x) = log_softmax(beta * (V(x) - b)) (Eq. 2), shape ``[*batch, M]``."""
        return torch.log_softmax(self.beta * self.mixing_values(tensordict, params), dim=-1)

    @torch.no_grad()
    def components_params(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Every component's pre-tanh ``(loc, scale)``, each ``[M, *batch, d]``."""
        locs, scales = [], []
        for actor in self.actors:
            loc, scale = actor.dist_params(tensordict)
            locs.append(loc)
            scales.append(torch.as_tensor(scale, dtype=loc.dtype, device=loc.device).expand_as(loc))
        return torch.stack(locs), torch.stack(scales)

    def log_prob(self, tensordict: TensorDictBase, action: torch.Tensor) -> torch.Tensor:
        """log pi_bar(u|x) = logsumexp_i(log alpha_i(x) + log pi_i(u|x)) (Eq. 1), shape ``[*batch]``."""
        locs, scales = self.components_params(tensordict)
        log_alpha = self.log_weights(tensordict, (locs, scales))
        return torch.logsumexp(log_alpha.movedim(-1, 0) + squashed_normal_log_prob(locs, scales, action), dim=0)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.check_inputs and not torch.compiler.is_compiling():  # a NaN state: named here, not in Categorical
            check_finite({k: tensordict.get(k, None) for k in self.in_keys}, type(self).__name__)
        explore = exploration_type() == ExplorationType.RANDOM
        locs, scales = self.components_params(tensordict)  # [M, *B, d]
        values = self.mixing_values(tensordict, (locs, scales))  # [*B, M]
        log_alpha = torch.log_softmax(self.beta * values, dim=-1)  # Eq. 2, as log_weights
        if explore:
            choice = torch.distributions.Categorical(logits=log_alpha).sample()
        else:
            choice = log_alpha.argmax(-1)
        if self.mode == "episodic":
            choice = self._keep_episode_choice(tensordict, choice)
        elif self.hold_steps > 1:
            choice = self._keep_held_choice(tensordict, choice)
        index = choice.unsqueeze(0).unsqueeze(-1).expand(1, *locs.shape[1:])
        loc, scale = locs.gather(0, index).squeeze(0), scales.gather(0, index).squeeze(0)
        if explore:
            action = squashed_normal_sample(loc, scale)
        else:
            action = self._greedy_action(tensordict, choice, torch.tanh(loc))
        log_probs = squashed_normal_log_prob(locs, scales, action)  # [M, *B]
        for actor in self.actors:
            advance = getattr(actor, "advance_state", None)
            if advance is not None:
                advance(tensordict)
        tensordict.set("action", action)
        tensordict.set("action_log_prob", torch.logsumexp(log_alpha.movedim(-1, 0) + log_probs, dim=0))
        tensordict.set("selected_log_prob", log_probs.gather(0, choice.unsqueeze(0)).squeeze(0))
        tensordict.set(self.weights_key, log_alpha.exp())
        tensordict.set(self.values_key, values)
        tensordict.set(self.component_key, choice)
        return tensordict

    def _greedy_action(self, tensordict: TensorDictBase, choice: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``action`` (the selected ``tanh(loc)``) with each fixed controller's own action where it is selected."""
        for i, actor in enumerate(self.actors):
            greedy = getattr(actor, "greedy_action", None)
            if greedy is not None:  # no tanh(atanh(a)) round trip (docs/cpg.md)
                action = torch.where((choice == i).unsqueeze(-1), greedy(tensordict), action)
        return action

    def _previous_choice(self, tensordict: TensorDictBase, fresh: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(starts, previous)``: where a choice must be made afresh (an episode starts, or nothing is carried),
        and the component carried from the previous step (``fresh`` where none is)."""
        rule = "episodic mode" if self.mode == "episodic" else f"hold_steps={self.hold_steps}"
        is_init = tensordict.get("is_init", None)
        if is_init is None:
            raise KeyError(f"{rule} needs 'is_init' in the tensordict: add torchrl's InitTracker to the env.")
        is_init = is_init.reshape(fresh.shape)
        previous = tensordict.get(self.component_key, None)
        if previous is None:
            if not is_init.all():
                raise KeyError(
                    f"{rule} carries the chosen component under {self.component_key!r}, which is missing "
                    f"from a step that does not start an episode: add mixture.make_tensordict_primer() to the env."
                )
            return is_init, fresh
        previous = previous.reshape(fresh.shape).to(fresh.dtype)
        return is_init | (previous < 0), previous

    def _keep_episode_choice(self, tensordict: TensorDictBase, fresh: torch.Tensor) -> torch.Tensor:
        starts, previous = self._previous_choice(tensordict, fresh)  # Alg. 2: one choice per episode
        return torch.where(starts, fresh, previous)

    def _keep_held_choice(self, tensordict: TensorDictBase, fresh: torch.Tensor) -> torch.Tensor:
        starts, previous = self._previous_choice(tensordict, fresh)
        held = tensordict.get(self.held_steps_key, None)
        held = torch.zeros_like(fresh) if held is None else held.reshape(fresh.shape).to(fresh.dtype)
        reselect = starts | (held >= self.hold_steps)  # a new choice every hold_steps steps, and at each episode start
        tensordict.set(self.held_steps_key, torch.where(reselect, torch.ones_like(held), held + 1))
        return torch.where(reselect, fresh, previous)

    def make_tensordict_primer(self) -> TensorDictPrimer | None:
        """The env transforms that carry the mixture's state across steps, or ``None``.

        In episodic mode, or with ``hold_steps > 1``: the chosen component (reset
        to -1), and the steps it has been held (reset to 0). For stateful
        components (the CPG): their own primers. torchrl's
        ``get_primers_from_module`` finds this method, so a ``Collector``
        with ``auto_register_policy_transforms=True`` adds them itself.
        (``env.rollout`` and ``Collector`` keep the policy's root outputs from
        one step to the next, so the episodic choice survives without the
        primer too; the primer declares it in the env's specs.)
        """
        from torchrl.envs.transforms import Compose

        primers = []
        if self.mode == "episodic" or self.hold_steps > 1:
            spec = Composite({self.component_key: Unbounded(shape=(), dtype=torch.long)})
            primers.append(TensorDictPrimer(spec, default_value=-1))
        if self.hold_steps > 1:
            spec = Composite({self.held_steps_key: Unbounded(shape=(), dtype=torch.long)})
            primers.append(TensorDictPrimer(spec, default_value=0))
        for actor in self.actors:
            for sub in actor.modules():
                if hasattr(sub, "make_tensordict_primer"):
                    primers.append(sub.make_tensordict_primer())
        if not primers:
            return None
        return primers[0] if len(primers) == 1 else Compose(*primers)
