"""How one CRAIL module is built from a short description: its actor, critics, loss, optimiser and
target updater, with its meta-parameters (discount, step size, target rate, gradient clip)."""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence, TypeVar

import torch
from torchrl.data import Bounded
from torchrl.objectives import SoftUpdate

from crail_torchrl.learner.module import ALGORITHMS, LearningModule
from crail_torchrl.modules import make_actor, make_critic
from crail_torchrl.networks import PRESETS, RBF_LR
from crail_torchrl.objectives import ArbiterLoss, DDPGBCLoss, ISReinforceLoss, SACBCLoss

__all__ = ["DEFAULT_LR", "META_PARAMETERS", "ModuleFactory", "SAC2_DEFAULTS", "grad_clips", "module_name",
           "parse_module", "step_size", "step_sizes"]

_LEARNING = tuple(a for a in ALGORITHMS if a not in ("fixed", "arbiter"))
LABEL = re.compile(r"[a-z0-9]+")
# what a module may set for itself (module_options), over the learner's values
META_PARAMETERS = ("gamma", "lr", "tau", "max_grad_norm")

# Adam step sizes (the paper gives none), by algorithm and, more specific, by
# algorithm-approximator: a zero-initialised RBF readout moves by about lr per
# update, so it needs a larger step than a network (docs/approximators.md).
DEFAULT_LR = {
    "sac": 3e-4, "sac2": 3e-4, "dpg": 1e-3, "reinforce": 1e-4, "fixed": 3e-3, "arbiter": 3e-4,
    **{f"{algorithm}-rbf": lr for algorithm, lr in RBF_LR.items()},
}
# the modern SAC module: torchrl's SAC recipe (two Q networks, squared TD error)
SAC2_DEFAULTS = {"num_qvalue_nets": 2, "loss_function": "l2"}


def parse_module(description: str) -> tuple[str, str]:
    """``"sac-nn"`` -> ``("sac", "NN")`` (a ``":<label>"`` suffix is allowed, see :func:`module_name`);
    raises a ``ValueError`` listing the valid names."""
    valid = [f"{a}-{p.lower()}" for a in _LEARNING for p in PRESETS]
    try:
        kind, _, label = description.lower().partition(":")
        algorithm, preset = kind.split("-", 1)
    except (AttributeError, ValueError):
        raise ValueError(f"Unknown module {description!r}; valid modules: {valid}, each with an optional "
                         f"':<label>' (letters, digits).") from None
    if algorithm not in _LEARNING or preset.upper() not in PRESETS or (":" in description and not LABEL.fullmatch(label)):
        raise ValueError(f"Unknown module {description!r}; valid modules: {valid}, each with an optional "
                         f"':<label>' (letters, digits).")
    return algorithm, preset.upper()


def module_name(description: str) -> str:
    """The module's name: ``"sac2-nn256"`` -> ``"sac2_nn256"``; ``"sac2-nn256:fast"`` -> ``"sac2_nn256_fast"``
    (a label tells two modules of one kind apart, for example two discounts)."""
    algorithm, preset = parse_module(description)
    label = description.lower().partition(":")[2]
    return f"{algorithm}_{preset.lower()}" + (f"_{label}" if label else "")


def step_sizes(lr: Mapping[str, float] | None = None) -> dict[str, float]:
    """:data:`DEFAULT_LR` updated by ``lr``; a key of ``lr`` replaces every default it covers.

    Keys are an algorithm (``"sac"``: every SAC module) or ``"<algorithm>-<approximator>"``
    (``"sac-rbf"``); the most specific key wins (:func:`step_size`).

    Examples:
        >>> from crail_torchrl.learner.crail import step_size, step_sizes
        >>> lrs = step_sizes({"sac": 1e-3})
        >>> step_size(lrs, "sac", "RBF"), step_size(lrs, "dpg", "RBF")
        (0.001, 0.001)
    """
    lr = dict(lr or {})
    _check_module_keys("lr", lr)
    for key, value in lr.items():
        if not (isinstance(value, (int, float)) and value > 0):
            raise ValueError(f"lr[{key!r}] must be a number > 0, got {value!r}.")
    merged = {k: v for k, v in DEFAULT_LR.items() if k.split("-")[0] not in lr or k in lr}
    return {**merged, **lr}


_Entry = TypeVar("_Entry")


def step_size(lrs: Mapping[str, _Entry], algorithm: str, preset: str) -> _Entry:
    """The entry of module ``algorithm-preset`` in a table keyed like ``lr`` (step sizes,
    gradient clips): its own entry, else its algorithm's."""
    return lrs.get(f"{algorithm}-{preset.lower()}", lrs[algorithm])


def grad_clips(max_grad_norm: float | Mapping[str, float | None] | None) -> dict[str, float | None]:
    """Gradient-norm bounds keyed like :func:`step_sizes`: one number bounds every module, a mapping
    bounds the modules of its keys (algorithm or ``"<algorithm>-<approximator>"``) and no other."""
    if max_grad_norm is None or isinstance(max_grad_norm, (int, float)):
        return {a: _check_clip("max_grad_norm", max_grad_norm) for a in ALGORITHMS}
    _check_module_keys("max_grad_norm", max_grad_norm)
    return {a: None for a in ALGORITHMS} | {k: _check_clip(f"max_grad_norm[{k!r}]", v) for k, v in max_grad_norm.items()}


def _check_module_keys(name: str, table: Mapping) -> None:
    """The keys of a per-module table (``lr``, ``max_grad_norm``): an algorithm or ``"<algorithm>-<approximator>"``."""
    specific = {f"{a}-{p.lower()}" for a in ALGORITHMS for p in PRESETS}
    unknown = set(table) - set(ALGORITHMS) - specific
    if unknown:
        raise ValueError(
            f"Unknown keys in {name}: {sorted(unknown)}; valid: an algorithm {sorted(ALGORITHMS)} "
            f"or '<algorithm>-<approximator>' with approximator in {[p.lower() for p in PRESETS]}."
        )


def _check_clip(name: str, value: float | None) -> float | None:
    if value is not None and not (isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0):
        raise ValueError(f"{name} must be a number > 0 or None (no clipping), got {value!r}.")
    return None if value is None else float(value)


def check_meta_parameters(name: str, options: Mapping[str, Any]) -> dict[str, Any]:
    """One module's meta-parameters: keys among :data:`META_PARAMETERS`, each value in its range."""
    unknown = sorted(set(options) - set(META_PARAMETERS))
    if unknown:
        raise ValueError(f"module {name!r}: unknown meta-parameters {unknown}; valid: {list(META_PARAMETERS)}.")
    ranges = {"gamma": (0.0, 1.0, "in (0, 1]"), "lr": (0.0, math.inf, "> 0"), "tau": (0.0, 1.0, "in (0, 1]"),
              "max_grad_norm": (0.0, math.inf, "> 0 or None")}
    for key, value in options.items():
        low, high, text = ranges[key]
        if key == "max_grad_norm" and value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (low < value <= high):
            raise ValueError(f"module {name!r}: {key} must be a number {text}, got {value!r}.")
    return dict(options)


@dataclass
class ModuleFactory:
    """Builds :class:`LearningModule` s from descriptions (``"sac-nn"``, ``"sac2-nn256:fast"``) with the
    learner's shared settings; ``module_options[name]`` sets that module's own ``gamma``, ``lr``, ``tau``
    and ``max_grad_norm`` over them. :class:`~crail_torchrl.learner.CRAIL` keeps one, so that a module
    added while training (``CRAIL.add_module``) is built as the first ones were."""

    obs_dim: int
    action_spec: Bounded
    bc_coef: float
    gamma: float
    tau: float
    lrs: dict[str, float]
    clips: dict[str, float | None]
    exploration_scale: float = 0.3
    sac_kwargs: dict[str, Any] = field(default_factory=dict)
    sac2_kwargs: dict[str, Any] = field(default_factory=dict)
    reinforce_kwargs: dict[str, Any] = field(default_factory=dict)
    fixed_value_preset: str = "NN"
    compile: bool = False
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    module_options: dict[str, dict[str, Any]] = field(default_factory=dict)

    def meta(self, name: str, algorithm: str, preset: str | None) -> dict[str, Any]:
        """``gamma``, ``lr``, ``tau``, ``max_grad_norm`` of module ``name``: its own options, else the learner's."""
        shared = {"gamma": self.gamma, "tau": self.tau,
                  "lr": self.lrs["fixed"] if preset is None else step_size(self.lrs, algorithm, preset),
                  "max_grad_norm": self.clips[algorithm] if preset is None else step_size(self.clips, algorithm, preset)}
        return {**shared, **self.module_options.get(name, {})}

    def learning(self, description: str, bc_coef: float | None = None) -> LearningModule:
        """A learning module from its description (``"<algorithm>-<approximator>[:<label>]"``)."""
        algorithm, preset = parse_module(description)
        name = module_name(description)
        meta = self.meta(name, algorithm, preset)
        obs_dim, spec, act_dim = self.obs_dim, self.action_spec, self.action_spec.shape[-1]
        bc_coef = self.bc_coef if bc_coef is None else bc_coef
        if algorithm == "sac":
            actor = make_actor(preset, "stochastic", obs_dim, spec)
            loss = SACBCLoss(actor, make_critic(preset, "Q", obs_dim, act_dim), make_critic(preset, "V", obs_dim),
                             bc_coef=bc_coef, **self.sac_kwargs)
        elif algorithm == "sac2":
            actor = make_actor(preset, "state_dependent", obs_dim, spec)
            loss = SACBCLoss(actor, make_critic(preset, "Q", obs_dim, act_dim), bc_coef=bc_coef, **self.sac2_kwargs)
        elif algorithm == "dpg":
            actor = make_actor(preset, "deterministic", obs_dim, spec, exploration_scale=self.exploration_scale)
            loss = DDPGBCLoss(actor, make_critic(preset, "Q", obs_dim, act_dim), bc_coef=bc_coef)
        else:
            actor = make_actor(preset, "stochastic", obs_dim, spec)
            loss = ISReinforceLoss(actor, make_critic(preset, "V", obs_dim), gamma=meta["gamma"], bc_coef=bc_coef,
                                   **self.reinforce_kwargs)
        loss.to(self.device)  # before the optimiser: Adam's state follows its parameters' device
        loss.check_inputs = False  # the replay buffer checks every frame it stores (make_replay_buffers)
        updater = None
        if algorithm in ("sac", "sac2", "dpg"):
            loss.make_value_estimator(gamma=meta["gamma"])
            updater = SoftUpdate(loss, tau=meta["tau"])
        return LearningModule(name, algorithm, actor, loss, torch.optim.Adam(loss.parameters(), lr=meta["lr"], fused=True),
                              updater, meta["max_grad_norm"], self.compile)

    def fixed(self, name: str, policy: torch.nn.Module) -> LearningModule:
        """A fixed controller's module: its V trained by Monte Carlo with importance weights (Eq. 7)."""
        meta = self.meta(name, "fixed", None)
        loss = ISReinforceLoss(policy, make_critic(self.fixed_value_preset, "V", self.obs_dim), gamma=meta["gamma"],
                               bc_coef=0.0, **self.reinforce_kwargs).to(self.device)
        policy.to(self.device)  # a controller's own buffers (the CPG's amplitudes, phases)
        loss.check_inputs = False  # the replay buffer checks every frame it stores
        return LearningModule(name, "fixed", policy, loss, torch.optim.Adam(loss.parameters(), lr=meta["lr"], fused=True),
                              None, meta["max_grad_norm"], self.compile)

    def arbiter(self, options: Mapping[str, Any], actors: Sequence[torch.nn.Module], names: Sequence[str],
                beta: float) -> LearningModule:
        """The arbiter (``mixing_source="arbiter"``): one critic over ``actors``, with ``options`` as
        ``ARBITER_DEFAULTS`` (its ``preset``, ``bootstrap``, ...), trained at the learner's rate and at its own
        ``gamma`` (``None``: the learner's discount)."""
        options = dict(options)
        preset = str(options.pop("preset")).upper()
        options.pop("recent_frames", None)  # how its windows are sampled (CRAIL.arbiter_recent), not the loss's
        gamma = options.pop("gamma", None)  # its value estimator's, below
        outputs = len(actors) if options["bootstrap"] == "module" else 1
        critic = make_critic(preset, "Q", self.obs_dim, self.action_spec.shape[-1], outputs=outputs)
        loss = ArbiterLoss(critic, list(actors), beta=beta, names=list(names), **options).to(self.device)
        loss.make_value_estimator(gamma=self.gamma if gamma is None else float(gamma))
        return LearningModule(
            "arbiter", "arbiter", loss.qvalue_network, loss,
            torch.optim.Adam(loss.parameters(), lr=step_size(self.lrs, "arbiter", preset), fused=True),
            SoftUpdate(loss, tau=self.tau), step_size(self.clips, "arbiter", preset), self.compile,
        )
