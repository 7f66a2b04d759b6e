"""The CRAIL learner: M heterogeneous modules, one mixture behaviour policy, one buffer."""
from __future__ import annotations

import warnings
from typing import Any, Mapping, Sequence, overload

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded

from crail_torchrl.learner.acting import ActingPolicy
from crail_torchrl.learner.buffers import sample_sequences
from crail_torchrl.learner.module import LearningModule, compile_per_instance
from crail_torchrl.learner.module_factory import (
    DEFAULT_LR, SAC2_DEFAULTS, ModuleFactory, check_meta_parameters, grad_clips, module_name, parse_module, step_size,
    step_sizes,
)
from crail_torchrl.modules import MixtureActor, StochasticActor
from crail_torchrl.networks import PRESETS, NormalizedRBF, fit_rbf_inputs
from crail_torchrl.objectives.bc_targets import pick_states, sample_bc_targets, write_bc_targets
from crail_torchrl.utils import check_coef

__all__ = ["ARBITER_DEFAULTS", "CRAIL", "DEFAULT_LR", "FIXED_VALUES", "MIXING_SOURCES", "PAPER_MODULES",
           "grad_clips", "module_name", "parse_module", "step_size", "step_sizes"]

# section 4.1: {SAC, DPG, REINFORCE} x {NN, RBF}
PAPER_MODULES = ("sac-nn", "sac-rbf", "dpg-nn", "dpg-rbf", "reinforce-nn", "reinforce-rbf")
# where Eq. 2's values come from: each module's own V_i (the paper's) or one critic scoring every module
MIXING_SOURCES = ("own", "arbiter")
FIXED_VALUES = ("train", "skip")  # a fixed controller's own V (Eq. 7): trained, or left out where Eq. 2 does not read it
# the arbiter's defaults (ArbiterLoss): one (256, 256) Q head scoring each module's mean action
ARBITER_DEFAULTS = {"preset": "NN256", "num_qvalue_nets": 1, "samples": 0, "bootstrap": "module", "scale": "none",
                    "gap_decay": 0.99, "n_steps": 1, "acted_only": False, "recent_frames": 0, "gamma": None}
def warn_without_explorer(modules: Any, when: str = "") -> None:
    """Warns when every module is deterministic (DPG or fixed controllers): section 3.2.3 needs one to explore."""
    if not any(isinstance(m.actor, StochasticActor) for m in modules):
        warnings.warn(f"every module of this mixture{when} is deterministic (DPG or fixed controllers): the paper "
                      "(section 3.2.3) needs at least one stochastic module (SAC or REINFORCE) for exploration.",
                      UserWarning, stacklevel=3)


class CRAIL:
    """Trains every module off-policy from shared replay data; acts through their mixture.

    Build it with :meth:`build`. ``crail.mixture`` is the behaviour policy
    (a :class:`~crail_torchrl.modules.MixtureActor`) to give a ``Collector``;
    :meth:`update` trains every module once: SAC and DPG modules on a batch
    of random transitions, REINFORCE modules and the value functions of the
    fixed controllers on a batch of sequences ``[K, T]``. The BC target of
    every loss is the current mixture (in stepwise form).

    Modules never advance in lockstep by assumption: :meth:`update_module`
    trains one module alone, and each keeps its own update count.

    Args:
        modules (sequence of LearningModule): the modules, in mixture order.
        mixture (MixtureActor): their behaviour policy.
        seq_len (int): T, the sequence length of the REINFORCE data.
        compile (bool): ``torch.compile`` the mixture's BC sampling. Defaults to ``False``.
        bc_states (int, optional): at most this many states of each batch carry BC
            targets, drawn uniformly without replacement (the others are masked out
            of the BC term). ``None``: every state, as in the paper. Defaults to ``None``.
        arbiter (LearningModule, optional): the critic that scores every module for the
            mixture (``algorithm="arbiter"``, an :class:`~crail_torchrl.objectives.ArbiterLoss`);
            :meth:`update` trains it on the transitions. Defaults to ``None`` (the paper's Eq. 2).
        factory (ModuleFactory, optional): builds modules from descriptions for :meth:`add_module`
            (:meth:`build` gives one). arbiter_kwargs (mapping, optional): the arbiter's options
            (``ARBITER_DEFAULTS``), to rebuild it over a new set of modules.
        fixed_values (str): ``"train"`` (every fixed controller's own V by Eq. 7, the paper's) or ``"skip"``
            (with an arbiter only, whose scores replace them in Eq. 2: :meth:`update` leaves the fixed
            controllers out, and no sequence batch is drawn for them). Defaults to ``"train"``.
    """

    def __init__(
        self, modules: Sequence[LearningModule], mixture: MixtureActor, seq_len: int, compile: bool = False,
        bc_states: int | None = None, arbiter: LearningModule | None = None, factory: ModuleFactory | None = None,
        arbiter_kwargs: Mapping[str, Any] | None = None, fixed_values: str = "train",
    ) -> None:
        if fixed_values not in FIXED_VALUES:
            raise ValueError(f"Unknown fixed_values {fixed_values!r}; valid: {list(FIXED_VALUES)}.")
        if fixed_values == "skip" and arbiter is None:
            raise ValueError("fixed_values='skip' leaves the fixed controllers' own V untrained, but without an arbiter "
                             "(mixing_source='own') Eq. 2 weighs every module by its own V_i: use fixed_values='train' or "
                             "mixing_source='arbiter'.")
        if bc_states is not None and (isinstance(bc_states, bool) or not isinstance(bc_states, int) or bc_states < 1):
            raise ValueError(f"bc_states must be None (every state) or an integer >= 1, got {bc_states!r}.")
        self.modules = {m.name: m for m in modules}
        self.arbiter = arbiter  # the critic behind Eq. 2's values (mixing_source="arbiter"), trained on transitions
        self.mixture = mixture
        self.factory = factory  # builds the modules added later (add_module) as the first ones were
        self.arbiter_kwargs = None if arbiter_kwargs is None else dict(arbiter_kwargs)
        self.fixed_values = fixed_values  # "skip": update() leaves out the fixed controllers (their V is unread)
        self.descriptions: dict[str, str] = {}  # name -> description of the modules built from one
        self.retired: dict[str, LearningModule] = {}  # retired modules, kept (and checkpointed) for their history
        self.initial = list(self.modules)  # the set it was built with: a checkpoint's changes start from it
        for m in modules:
            self._wire_behaviour_density(m)
        # pi_bar sampled afresh at replay states for every loss's BC term (Eq. 5, 16): the learner owns the targets
        self.bc_policy = mixture.as_stepwise()
        self.seq_len = int(seq_len)
        self.bc_states = bc_states
        self.compile = compile
        self._sample_bc = compile_per_instance(self._sample_behaviour) if compile else self._sample_behaviour

    def __getstate__(self) -> dict[str, Any]:
        """Pickles without the compiled BC sampling (a compiled function does not pickle); unpickling compiles it again."""
        return {k: v for k, v in self.__dict__.items() if k != "_sample_bc"}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._sample_bc = compile_per_instance(self._sample_behaviour) if self.compile else self._sample_behaviour

    @classmethod
    def build(
        cls,
        modules: Sequence[str] = PAPER_MODULES,
        obs_dim: int | None = None,
        action_spec: Bounded | None = None,
        *,
        fixed: Mapping[str, torch.nn.Module] | None = None,
        beta: float = 1.0,
        bc_coef: float = 1.0,
        mode: str = "stepwise",
        hold_steps: int = 1,
        gamma: float = 0.99,
        tau: float = 0.005,
        seq_len: int = 300,
        lr: Mapping[str, float] | None = None,
        exploration_scale: float = 0.3,
        sac_kwargs: Mapping | None = None,
        sac2_kwargs: Mapping | None = None,
        mixing_value: str = "soft",
        mixing_source: str = "own",
        arbiter_kwargs: Mapping | None = None,
        reinforce_kwargs: Mapping | None = None,
        fixed_value_preset: str = "NN",
        max_grad_norm: float | Mapping[str, float | None] | None = None,
        compile: bool = False,
        device: torch.device | str | None = None,
        bc_states: int | None = None,
        module_options: Mapping[str, Mapping[str, Any]] | None = None,
        fixed_values: str = "train",
    ) -> "CRAIL":
        """Builds the modules from a short description.

        Args:
            modules (sequence of str): ``"<algorithm>-<approximator>"`` with
                algorithm in ``sac`` (the paper's: global log-std, one Q, a V
                network), ``sac2`` (modern SAC: state-dependent std, two Q
                networks, no V), ``dpg``, ``reinforce`` and approximator in
                ``nn``, ``rbf``, ``base``, ``wide``, ``deep``, ``nn256``.
                Defaults to the paper's six (section 4.1).
            obs_dim (int): observation size.
            action_spec (Bounded): the env's action spec in [-1, 1].

        Keyword Args:
            fixed (mapping): name -> fixed controller (a ``FixedPolicy``);
                each gets a V network (``fixed_value_preset``) trained by
                Monte Carlo with importance weights (Eq. 7).
            beta (float): inverse temperature of Eq. 2, >= 0.
            bc_coef (float): eta of Eq. 6 and 17, >= 0 (0 gives CLIS).
            mode (str): ``"stepwise"`` (Alg. 1) or ``"episodic"`` (Alg. 2).
            hold_steps (int): stepwise only: a selected module acts for this many steps before the
                next selection (1, Alg. 1: every step; see ``MixtureActor``).
            gamma (float): discount. tau (float): target smoothing,
                ``theta_bar <- (1 - tau) theta_bar + tau theta``.
            seq_len (int): T of the sequences (300 in the paper).
            lr (mapping): Adam step sizes by algorithm or by ``"<algorithm>-<approximator>"``,
                over ``DEFAULT_LR`` (see :func:`step_sizes`).
            exploration_scale (float): pre-tanh std of DPG's exploration density.
            sac_kwargs (mapping): extra ``SACBCLoss`` arguments of the ``sac`` modules
                (default: one Q network and the paper's V network).
            sac2_kwargs (mapping): extra ``SACBCLoss`` arguments of the ``sac2`` modules
                (default: ``SAC2_DEFAULTS``, torchrl's SAC recipe).
            mixing_value (str): the V_i of SAC modules in Eq. 2: ``"soft"`` (with
                the entropy bonus) or ``"no_entropy"`` (see ``SACBCLoss``); under
                ``mixing_source="own"`` only.
            mixing_source (str): where Eq. 2's values come from: ``"own"`` (each module's
                own V_i, the paper's) or ``"arbiter"`` (one critic scores every module's
                action, :class:`~crail_torchrl.objectives.ArbiterLoss`; docs/learner.md).
            arbiter_kwargs (mapping): the arbiter's options over ``ARBITER_DEFAULTS``:
                ``preset`` (its Q network), ``num_qvalue_nets``, ``samples``, ``bootstrap``,
                ``scale``, ``gap_decay``, ``n_steps`` (> 1: it trains on windows of that many
                steps, :meth:`update`'s ``windows``), ``acted_only`` (each head fitted at its
                own module's steps only), ``recent_frames`` (> 0, with ``n_steps > 1``: its windows start
                among the last that many stored steps, :attr:`arbiter_recent`; 0: anywhere), ``gamma`` (its
                own discount, the horizon over which it ranks the modules; ``None``: ``gamma``); its step
                size is ``lr["arbiter"]``.
            reinforce_kwargs (mapping): extra ``ISReinforceLoss`` arguments
                (``weighting``, ``truncation``, ``baseline``).
            max_grad_norm (float or mapping, optional): gradient-norm clipping: one
                number for every module, or by algorithm or ``"<algorithm>-<approximator>"``
                (most specific wins; modules of no key are not clipped), e.g.
                ``{"reinforce": 10.0}``. Defaults to ``None`` (no clipping).
            compile (bool): ``torch.compile`` every module's loss and the
                mixture's BC sampling (see ``LearningModule``). Defaults to ``False``.
            device (torch.device or str, optional): where every network, its
                optimiser state and its targets live (``"cuda"``); the
                mixture then acts on that device too. Defaults to the CPU.
            bc_states (int, optional): estimate the BC term (Eq. 5, 16) at most at
                this many states of each batch, drawn uniformly (``None``: at every
                state, the paper's). ``256`` cuts the mixture's BC sample of a
                K x T = 1,200-step sequence batch to 256 states (docs/losses.md).
            module_options (mapping, optional): module name -> its own meta-parameters over the
                shared ones: ``gamma`` (its discount: its TD targets, or its Monte Carlo returns),
                ``lr``, ``tau`` and ``max_grad_norm`` (docs/learner.md, "Meta-parameters per module").
                Two modules of one kind need labels: ``["sac2-nn256:short", "sac2-nn256:long"]``
                are ``sac2_nn256_short`` and ``sac2_nn256_long``.
            fixed_values (str): ``"train"`` (default, the paper's: every fixed controller's own V, Eq. 7) or
                ``"skip"`` (with ``mixing_source="arbiter"`` only: Eq. 2 reads the arbiter's scores, so the
                fixed controllers' own V are left untrained, as is the sequence batch drawn for them).

        Examples:
            >>> from torchrl.data import Bounded
            >>> from crail_torchrl.learner import CRAIL
            >>> crail = CRAIL.build(["sac-rbf", "dpg-rbf", "reinforce-rbf"], 17, Bounded(-1.0, 1.0, (6,)))
            >>> list(crail.modules)
            ['sac_rbf', 'dpg_rbf', 'reinforce_rbf']
            >>> crail.mixture.num_components
            3
        """
        if obs_dim is None or action_spec is None:
            raise ValueError("build() needs obs_dim and action_spec (e.g. from make_env).")
        device = torch.device("cpu") if device is None else torch.device(device)
        bc_coef = check_coef("bc_coef", bc_coef)
        check_coef("beta", beta)
        if seq_len < 1:
            raise ValueError(f"seq_len must be >= 1, got {seq_len!r}.")
        if mixing_source not in MIXING_SOURCES:
            raise ValueError(f"Unknown mixing_source {mixing_source!r}; valid: {list(MIXING_SOURCES)}.")
        unknown = sorted(set(arbiter_kwargs or {}) - set(ARBITER_DEFAULTS))
        if unknown:
            raise ValueError(f"Unknown arbiter options {unknown}; valid: {sorted(ARBITER_DEFAULTS)}.")
        arbiter_kwargs = {**ARBITER_DEFAULTS, **(arbiter_kwargs or {})}
        recent = arbiter_kwargs["recent_frames"]
        if isinstance(recent, bool) or not isinstance(recent, int) or recent < 0:
            raise ValueError(f"arbiter recent_frames must be an integer >= 0 (0: windows from the whole buffer), got {recent!r}.")
        if recent and int(arbiter_kwargs["n_steps"]) < 2:
            raise ValueError(f"arbiter recent_frames={recent} draws the n-step windows from the newest steps, but n_steps="
                             f"{arbiter_kwargs['n_steps']} trains on single transitions, whose TD(0) target bootstraps with "
                             "each module's current action; set n_steps > 1 or recent_frames=0.")
        own_gamma = arbiter_kwargs["gamma"]
        if own_gamma is not None and (isinstance(own_gamma, bool) or not isinstance(own_gamma, (int, float))
                                      or not 0.0 < own_gamma <= 1.0):
            raise ValueError(f"arbiter gamma must be None (the learner's gamma={gamma}) or a number in (0, 1], "
                             f"got {own_gamma!r}.")
        if str(arbiter_kwargs["preset"]).upper() not in PRESETS:
            raise ValueError(f"Unknown arbiter preset {arbiter_kwargs['preset']!r}; valid: {sorted(PRESETS)}.")
        lrs = step_sizes(lr)
        clips = grad_clips(max_grad_norm)
        names = [module_name(d) for d in modules] + list(fixed or {})
        for name in names:
            if names.count(name) > 1:
                raise ValueError(f"module {name!r} is listed twice; give two modules of one kind labels of their "
                                 f"own, 'sac2-nn256:a' and 'sac2-nn256:b' (modules {list(modules)}).")
        unknown = sorted(set(module_options or {}) - set(names))
        if unknown:
            raise ValueError(f"module_options for unknown modules {unknown}; the modules are {names}.")
        factory = ModuleFactory(
            obs_dim, action_spec, bc_coef, gamma, tau, lrs, clips, exploration_scale,
            sac_kwargs={"num_qvalue_nets": 1, "mixing_value": mixing_value, **(sac_kwargs or {})},
            sac2_kwargs={**SAC2_DEFAULTS, "mixing_value": mixing_value, **(sac2_kwargs or {})},
            reinforce_kwargs=dict(reinforce_kwargs or {}), fixed_value_preset=fixed_value_preset, compile=compile,
            device=device,
            module_options={n: check_meta_parameters(n, o) for n, o in (module_options or {}).items()},
        )
        learning = [factory.learning(d) for d in modules] + [factory.fixed(n, p) for n, p in (fixed or {}).items()]
        if not learning:
            raise ValueError("CRAIL needs at least one module.")
        warn_without_explorer(learning)
        arbiter = None
        if mixing_source == "arbiter":
            arbiter = factory.arbiter(arbiter_kwargs, [m.actor for m in learning], [m.name for m in learning], beta)
        mixture = MixtureActor(
            [m.actor for m in learning],
            [m.value_network for m in learning],
            beta=beta,
            mode=mode,
            names=[m.name for m in learning],
            scorer=None if arbiter is None else arbiter.loss,
            hold_steps=hold_steps,
        ).to(device)  # its own state is the offsets b of Eq. 2; the components were moved with their losses
        crail = cls(learning, mixture, seq_len, compile, bc_states, arbiter, factory,
                    arbiter_kwargs if mixing_source == "arbiter" else None, fixed_values)
        crail.descriptions = {module_name(d): d for d in modules}
        return crail

    # ------------------------------------------------------------------ training
    @property
    def bc_coef(self) -> float:
        return next((m.loss.bc_coef.item() for m in self.modules.values() if m.algorithm != "fixed"), 0.0)

    @bc_coef.setter
    def bc_coef(self, value: float) -> None:
        value = check_coef("bc_coef", value)
        for m in self.modules.values():
            if m.algorithm != "fixed":
                m.loss.bc_coef = value

    def needs(self, data: str) -> bool:
        """Whether any module (or the arbiter) trains on ``"transitions"``, ``"sequences"`` or ``"windows"`` (the
        arbiter's n-step windows, :meth:`arbiter_window`)."""
        return (any(m.data == data for m in self.modules.values() if self.trains(m))
                or (self.arbiter is not None and data == self.arbiter_data))

    def trains(self, module: LearningModule) -> bool:
        """Whether :meth:`update` trains ``module``: every module, but a fixed controller under ``fixed_values="skip"``."""
        return not (module.algorithm == "fixed" and self.fixed_values == "skip")

    def sample_batches(
        self, transitions: Any, sequences: Any, windows: Any = None,
    ) -> tuple[TensorDictBase | None, TensorDictBase | None, TensorDictBase | None]:
        """The batches one :meth:`update` takes from the replay views: ``(transitions, sequences, windows)``,
        each ``None`` where no module (nor the arbiter) trains on it, or no view is given (windows), or the
        storage cannot serve one yet (sequences, :func:`sample_sequences`). Drawn in the order sequences,
        windows, transitions."""
        seq = sample_sequences(sequences) if self.needs("sequences") else None
        win = sample_sequences(windows) if windows is not None else None
        return transitions.sample() if self.needs("transitions") else None, seq, win

    @property
    def arbiter_data(self) -> str | None:
        """What the arbiter trains on: ``"transitions"`` (TD(0)), ``"windows"`` (``n_steps > 1``), or ``None``."""
        if self.arbiter is None:
            return None
        return "windows" if self.arbiter_window > 1 else "transitions"

    @property
    def arbiter_window(self) -> int:
        """Steps per window of the arbiter's batches (its ``n_steps``; 1 without an arbiter): sample them with
        ``EpisodeWindowSampler(crail.arbiter_window)`` (``make_window_buffer``)."""
        return 1 if self.arbiter is None else int(self.arbiter.loss.n_steps)

    @property
    def arbiter_recent(self) -> int:
        """The arbiter's ``recent_frames``: sample its windows from the last that many stored steps
        (``make_window_buffer(recent=...)``); 0 (or without an arbiter): from the whole buffer."""
        return 0 if self.arbiter is None or self.arbiter_kwargs is None else int(self.arbiter_kwargs.get("recent_frames", 0))

    @property
    def has_rbf(self) -> bool:
        """Whether any module holds a normalized-RBF network (whose inputs :meth:`fit_rbf_inputs` fits)."""
        networks = [net for m in self.modules.values()
                    for net in (m.actor, getattr(m.loss, "value_network", None), getattr(m.loss, "qvalue_network", None))]
        return any(isinstance(sub, NormalizedRBF) for net in networks if net is not None for sub in net.modules())

    @torch.no_grad()
    def fit_rbf_inputs(self, batch: TensorDictBase, names: Sequence[str] | None = None, **kwargs: Any) -> list[str]:
        """Fits the input standardisation of every RBF network of every module (of ``names``) from replay data.

        Call it once, after a warm-up and before the first update: the RBF
        bases are placed over the observed range of ``"observation"`` (and
        Q's inputs over ``"action"``), see :func:`~crail_torchrl.networks.fit_rbf_inputs`.
        The statistics are buffers, saved by :meth:`state_dict`.

        Returns:
            the fitted networks, as ``"<module>/<network>"``.
        """
        obs, action = batch.get("observation"), batch.get("action")
        modules = {n: m for n, m in self.modules.items() if names is None or n in names}
        return [f"{n}/{net}" for n, m in modules.items() for net in fit_rbf_inputs(m.loss, obs, action, **kwargs)]

    def update_module(self, name: str, batch: TensorDictBase) -> TensorDictBase:
        """Trains module ``name`` alone, one step on ``batch`` (its BC targets drawn from the mixture first when
        the batch holds none: :meth:`update` draws them once for every module)."""
        if name not in self.modules:
            raise ValueError(f"Unknown module {name!r}; modules: {list(self.modules)}.")
        module = self.modules[name]
        if (module.algorithm != "fixed" and module.loss.bc_active
                and module.loss.tensor_keys.bc_action not in batch.keys(True)):
            batch = self.add_bc_targets(batch, module.data)
        if module.data == "sequences":
            batch = self._as_sequences(batch)
        return module.update(batch)

    def update(
        self, transitions: TensorDictBase | None = None, sequences: TensorDictBase | None = None,
        windows: TensorDictBase | None = None,
    ) -> dict[str, TensorDictBase]:
        """Trains every module once: transitions for SAC/DPG, sequences for REINFORCE and fixed V (unless
        ``fixed_values="skip"``), and the arbiter
        on transitions, or on ``windows`` (``[B, n]`` or a flat batch of B * n steps) when its ``n_steps`` is n > 1.

        A module whose data is not given is left out (for example REINFORCE
        before the buffer holds a sequence of length T).

        Returns:
            name -> the module's loss terms and diagnostics.
        """
        transitions, sequences = self.add_bc_targets([transitions, sequences], ["transitions", "sequences"])
        out = {}
        for name, module in self.modules.items():
            batch = transitions if module.data == "transitions" else sequences
            if batch is not None and self.trains(module):
                out[name] = self.update_module(name, batch)
        arbiter_batch = self.arbiter_batch(transitions, windows)
        if self.arbiter is not None and arbiter_batch is not None:  # after the modules: it scores their new actions
            out["arbiter"] = self.arbiter.update(arbiter_batch)
        return out

    def arbiter_batch(self, transitions: TensorDictBase | None, windows: TensorDictBase | None) -> TensorDictBase | None:
        """What the arbiter trains on in :meth:`update`: the transitions (``n_steps`` 1), the windows as ``[B, n]``
        (``n_steps`` n > 1), or ``None`` (no arbiter, or that data not given)."""
        if self.arbiter is None:
            return None
        if self.arbiter_data == "transitions":
            return transitions
        return None if windows is None else self._as_windows(windows)

    @overload
    def add_bc_targets(self, batch: TensorDictBase | None, data: str) -> TensorDictBase | None: ...

    @overload
    def add_bc_targets(
        self, batch: list[TensorDictBase | None] | tuple[TensorDictBase | None, ...], data: Sequence[str]
    ) -> list[TensorDictBase | None]: ...

    @torch.no_grad()
    def add_bc_targets(
        self,
        batch: TensorDictBase | None | list[TensorDictBase | None] | tuple[TensorDictBase | None, ...],
        data: Any,
    ) -> TensorDictBase | None | list[TensorDictBase | None]:
        """Samples u ~ pi_bar once at the states of ``batch``, for every loss that trains on it.

        One sample serves all the modules that share the batch (each BC
        estimate stays unbiased), instead of one mixture pass per module.
        ``batch`` and ``data`` may also be lists (transitions and sequences,
        say): the states of all the batches then go through the mixture in
        one call, and a list of batches comes back.

        Args:
            batch (TensorDictBase, None, or a list of them): replay batches.
            data (str or list of str): what each one is, ``"transitions"`` or
                ``"sequences"``; it decides which losses use it.

        Returns:
            copies of the batches (shallow) holding ``bc_action`` and
            ``bc_action_log_prob`` under each user's keys, or the batch as it
            was when no loss needs BC targets from it.
        """
        if not isinstance(batch, (list, tuple)):
            return self.add_bc_targets([batch], [data])[0]
        out, todo = list(batch), []
        for i, (b, kind) in enumerate(zip(batch, data)):
            users = [m for m in self.modules.values() if m.data == kind and m.algorithm != "fixed" and m.loss.bc_active]
            if b is not None and users:
                todo.append((i, users[0].loss.tensor_keys))
        if not todo:
            return out
        policy = self.bc_policy
        states = [out[i].select(*policy.in_keys, strict=False).reshape(-1) for i, _ in todo]  # the batches stay as they are
        picks = [pick_states(s.numel(), self.bc_states, s.device) for s in states]
        chosen = [s if p is None else s[p] for s, p in zip(states, picks)]
        action, log_prob = self._sample_bc(policy, torch.cat(chosen) if len(chosen) > 1 else chosen[0])
        sizes = [s.numel() for s in chosen]
        for (i, keys), a, lp, p in zip(todo, action.split(sizes), log_prob.split(sizes), picks):
            out[i] = write_bc_targets(out[i], keys, a, lp, p)
        return out

    def _sample_behaviour(self, policy: TensorDictModuleBase, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        action, log_prob = sample_bc_targets(policy, td)
        if log_prob is None:
            raise KeyError(f"the BC policy {type(policy).__name__} wrote no 'action_log_prob'.")
        return action, log_prob

    def _as_windows(self, batch: TensorDictBase) -> TensorDictBase:
        n = self.arbiter_window
        if batch.ndim == 2 and batch.shape[-1] == n:
            return batch
        if batch.ndim != 1 or batch.numel() % n:
            raise ValueError(f"the arbiter's windows must be [B, {n}] or a flat batch of B * {n} steps (its n_steps), "
                             f"got {tuple(batch.shape)}.")
        return batch.reshape(-1, n)

    def _as_sequences(self, batch: TensorDictBase) -> TensorDictBase:
        if batch.ndim == 2:
            return batch
        if batch.ndim != 1 or batch.numel() % self.seq_len:
            raise ValueError(
                f"sequences must be [K, T] or a flat batch of K * T={self.seq_len} steps, got {tuple(batch.shape)}."
            )
        return batch.reshape(-1, self.seq_len)

    def acting_policy(self) -> ActingPolicy:
        """The mixture, wrapped with every module's loss so that its parameters and buffers are all that
        pi_bar reads (the V_i of Eq. 2 included): the policy to give collectors that act in other processes."""
        losses = {name: m.loss for name, m in self.modules.items()}
        if self.arbiter is not None:
            losses["arbiter"] = self.arbiter.loss
        return ActingPolicy(self.mixture, losses)

    # ------------------------------------------------------------ a changing set of modules
    def _wire_behaviour_density(self, module: LearningModule) -> None:
        """The behaviour density in a sequence module's ratios (Eq. 4). An episodic mixture (Alg. 2) acts with the
        module it chose at x_0 for the whole episode (a held one, with hold_steps), so the density of the window's
        actions, given those choices, is pi_selected, not the per-step mixture; CLIS's truncated ratio is
        pi_i / pi_selected (docs/losses.md). Every stored density stays the one that acted."""
        held = self.mixture.mode == "episodic" or self.mixture.hold_steps > 1
        if module.data == "sequences" and (held or module.loss.weighting.endswith("truncated")):
            module.loss.set_keys(behaviour_log_prob="selected_log_prob")

    def add_module(self, module: str | LearningModule, **options: Any) -> LearningModule:
        """Adds a module while training, last in mixture order, and returns it.

        ``module`` is a description (``"sac2-nn256"``, ``"dpg-rbf:b"``), built as :meth:`build` built the first
        modules (``options``: its own ``gamma``, ``lr``, ``tau``, ``max_grad_norm``), or a
        :class:`LearningModule` built by you. The mixture, the BC target, the arbiter (rebuilt over the new set:
        its critic, target and optimiser state kept, a new module's head starting at the others' mean) and the
        checkpoint follow. The stored densities stay valid: each is the density that acted.
        """
        if isinstance(module, str):
            if self.factory is None:
                raise ValueError(f"this learner has no ModuleFactory to build {module!r} (it was not made by "
                                 "CRAIL.build): pass a LearningModule.")
            name = module_name(module)
            self._check_new_name(name)
            if options:
                self.factory.module_options[name] = check_meta_parameters(name, options)
            description: str | None = module
            learning = any(m.algorithm != "fixed" for m in self.modules.values())
            module = self.factory.learning(module, bc_coef=self.bc_coef if learning else None)  # eta as it is now
        else:
            if options:
                raise TypeError(f"options {sorted(options)} apply to a module built from a description; "
                                f"{module.name!r} is built already.")
            if module.algorithm == "arbiter":
                raise ValueError("the arbiter scores the modules; it is not one of them.")
            description = None
            self._check_new_name(module.name)
        names = [*self.modules, module.name]
        arbiter = self._arbiter_over([*(m.actor for m in self.modules.values()), module.actor], names,
                                     [*range(len(self.modules)), None])
        self.mixture.add_component(module.actor, module.value_network, module.name,
                                   scorer=None if arbiter is None else arbiter.loss)
        self._wire_behaviour_density(module)
        self.modules[module.name] = module
        if description is not None:
            self.descriptions[module.name] = description
        self.arbiter = arbiter if arbiter is not None else self.arbiter
        self.bc_policy = self.mixture.as_stepwise()
        return module

    def retire_module(self, name: str) -> LearningModule:
        """Takes module ``name`` out of the mixture and out of training, and keeps it in :attr:`retired` (and in
        the checkpoint) for its history. At least one module stays. Returns it."""
        if name not in self.modules:
            raise ValueError(f"no module named {name!r} to retire; the modules are {list(self.modules)}.")
        if len(self.modules) == 1:
            raise ValueError(f"{name!r} is the last module; CRAIL needs at least one.")
        keep = [i for i, n in enumerate(self.modules) if n != name]
        rest = [m for n, m in self.modules.items() if n != name]
        arbiter = self._arbiter_over([m.actor for m in rest], [m.name for m in rest], keep)
        self.mixture.remove_component(name, scorer=None if arbiter is None else arbiter.loss)
        module = self.retired[name] = self.modules.pop(name)
        self.arbiter = arbiter if arbiter is not None else self.arbiter
        self.bc_policy = self.mixture.as_stepwise()
        warn_without_explorer(self.modules.values(), f" after retiring {name!r}")
        return module

    def _check_new_name(self, name: str) -> None:
        if name in self.modules:
            raise ValueError(f"a module named {name!r} is already in the learner {list(self.modules)}; give the new "
                             f"one a label of its own ('<algorithm>-<approximator>:<label>').")
        if name in self.retired:
            raise ValueError(f"{name!r} is a retired module, kept with its history; give the new one a label of "
                             f"its own ('<algorithm>-<approximator>:<label>').")

    def _arbiter_over(self, actors: list, names: list[str], keep: Sequence[int | None]) -> LearningModule | None:
        """The arbiter over a new set of modules, its critic, target, gap and Adam moments carried over."""
        if self.arbiter is None:
            return None
        if self.factory is None or self.arbiter_kwargs is None:
            raise ValueError("this learner's arbiter was not made by CRAIL.build, so it cannot be rebuilt over a new "
                             "set of modules.")
        old = self.arbiter
        new = self.factory.arbiter(self.arbiter_kwargs, actors, names, self.mixture.beta)
        new.loss.load_resized(old.loss, keep)
        moments = dict(old.loss.named_parameters())
        for key, param in new.loss.named_parameters():
            state = old.optimizer.state.get(moments[key])
            if state:
                flat = key.split(".", 1)[1]  # after "qvalue_network_params."
                new.optimizer.state[param] = {k: old.loss.resize_like(flat, v, keep) if k != "step" else v.clone()
                                              for k, v in state.items()}
        new.num_updates = old.num_updates
        return new

    # --------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        """Every module's state (the retired ones' too), the mixture's order, beta and offsets, the arbiter's, and
        what :meth:`load_state_dict` needs to rebuild a set that changed (descriptions, module options)."""
        state = {"modules": {n: m.state_dict() for n, m in self.modules.items()}, "beta": self.mixture.beta,
                 "value_offsets": self.mixture.value_offsets_by_name(), "order": list(self.modules),
                 "initial": list(self.initial),
                 "retired": {n: m.state_dict() for n, m in self.retired.items()},
                 "descriptions": dict(self.descriptions),
                 "module_options": {} if self.factory is None else dict(self.factory.module_options)}
        if self.arbiter is not None:
            state["arbiter"] = self.arbiter.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        """Restores :meth:`state_dict`. A checkpoint taken after :meth:`add_module` or :meth:`retire_module` is
        loaded into a learner built with the first set: the set is changed to the saved one first."""
        if "order" in state and state.get("initial") == list(self.modules) and not self.retired:
            self._follow_set(state)  # built as the run started: its changes are replayed
        names = sorted(state.get("modules", {}))
        if names != sorted(self.modules):
            raise ValueError(f"checkpoint holds modules {names}, this learner has {sorted(self.modules)}.")
        if ("arbiter" in state) != (self.arbiter is not None):
            raise ValueError(f"checkpoint {'holds' if 'arbiter' in state else 'holds no'} arbiter, this learner has "
                             f"{'one' if self.arbiter is not None else 'none'} (mixing_source): build it as the run was.")
        for n, m in self.modules.items():
            m.load_state_dict(state["modules"][n])
        for n, m in self.retired.items():
            m.load_state_dict(state["retired"][n])
        if self.arbiter is not None:
            self.arbiter.load_state_dict(state["arbiter"])
        self.mixture.beta = state["beta"]
        # b of Eq. 2; a checkpoint written before the offsets existed holds none: the paper's zeros
        self.mixture.set_value_offsets(state.get("value_offsets", [0.0] * self.mixture.num_components))

    def _follow_set(self, state: dict) -> None:
        """Retires and adds modules until this learner's set, order and retired modules are the checkpoint's."""
        order, retired = list(state["order"]), dict(state.get("retired", {}))
        descriptions, options = state.get("descriptions", {}), state.get("module_options", {})

        def build(name: str) -> LearningModule | str:
            if name not in descriptions:
                raise ValueError(f"checkpoint holds module {name!r}, which was added as a LearningModule: add it to "
                                 f"this learner with add_module before loading.")
            return descriptions[name]

        for name in [n for n in self.modules if n not in order]:
            if name not in retired:
                raise ValueError(f"checkpoint holds modules {sorted(order)}, this learner has {sorted(self.modules)}.")
            self.retire_module(name)
        for name in [n for n in order if n not in self.modules]:
            self.add_module(build(name), **options.get(name, {}))
        for name in [n for n in retired if n not in self.retired]:  # added, then retired: kept for their history
            self.add_module(build(name), **options.get(name, {}))
            self.retire_module(name)
        if list(self.modules) != order:
            raise ValueError(f"checkpoint's mixture order is {order}, this learner's {list(self.modules)}.")
