"""The recipe's configuration: the typed schema of every key, and the checks across keys.

:data:`SCHEMA` gives every key of ``recipes/config/`` its type and its choices or bounds. :func:`validate`
checks all of them, whether the experiment uses the key or not (``agent.mixing_value`` with no SAC module
too), then the rules that tie keys together. It needs no env and writes nothing, so a bad override fails
when hydra has composed the config, before the run folder is made; the error names the key, the bad value
and the valid choices.
"""
from __future__ import annotations

import importlib.util
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, ListConfig, OmegaConf

from crail_torchrl.envs import BACKENDS as ENV_BACKENDS
from crail_torchrl.envs import resolve_task
from crail_torchrl.learner import FIXED_VALUES, MIXING_SOURCES, SEQUENCE_SAMPLERS, module_name, parse_module, tail_horizon
from crail_torchrl.learner.module_factory import META_PARAMETERS, check_meta_parameters
from crail_torchrl.learner.module_schedule import ModuleSchedule
from crail_torchrl.learner.async_learners import BACKENDS, check_placement, resolve_groups
from crail_torchrl.learner.crail import grad_clips, step_sizes
from crail_torchrl.modules.mixture import MODES
from crail_torchrl.networks import PRESETS
from crail_torchrl.objectives import ARBITER_BOOTSTRAPS, ARBITER_SCALES
from crail_torchrl.objectives.is_reinforce import VALUE_LOSSES, WEIGHTINGS
from crail_torchrl.objectives.sac_bc import MIXING_VALUES
from crail_torchrl.ray_local import keep_on_loopback

__all__ = [
    "CONFIG_DIR", "EXPERIMENTS", "EXPERIMENT_OWNED", "FIXED_CONTROLLERS", "LEARNER_MODES", "LOGGERS", "SCHEMA",
    "check_experiment_overrides", "check_schema", "episode_steps", "learner_groups", "learner_placement", "mass_change_frame",
    "module_approximators", "out_of_time", "validate", "validate_learner",
]

# recipes/config/ of the source tree, beside this package (the recipes run from a checkout)
CONFIG_DIR = Path(__file__).resolve().parents[2] / "recipes" / "config"
EXPERIMENTS = ("crail", "clis", "clis_original", "single", "mass_change", "cpg", "sac2_rbf")
FIXED_CONTROLLERS = ("cpg",)
LOGGERS = ("csv", "tensorboard", "wandb")
# learner.mode: sync, every module updated in the training loop; async, in workers on their own clocks (docs/scale.md)
LEARNER_MODES = ("sync", "async")
# experiment keys that follow an agent.* default unless the experiment fixes them (clis: bc_coef = 0)
EXPERIMENT_OWNED = ("bc_coef", "weighting", "value_loss")
DEVICES = "'cpu', 'cuda', 'cuda:<index>'"

Check = Callable[[str, Any], None]


# ----------------------------------------------------------------------------- key types
def _is_number(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)


def _is_int(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, int)


def positive_int() -> Check:
    def check(key: str, value: Any) -> None:
        if not _is_int(value) or value < 1:
            raise ValueError(f"{key} must be a positive integer, got {value!r}.")
    return check


def integer(least: int) -> Check:
    def check(key: str, value: Any) -> None:
        if not _is_int(value) or value < least:
            raise ValueError(f"{key} must be an integer >= {least}, got {value!r}.")
    return check


def even_int() -> Check:
    def check(key: str, value: Any) -> None:
        if not _is_int(value) or value < 2 or value % 2:
            raise ValueError(f"{key} must be an even integer >= 2 (H.264 needs even sizes), got {value!r}.")
    return check


def number(least: float = 0.0, strict: bool = False, below: float | None = None, closed: bool = False) -> Check:
    """A finite number >= ``least`` (> with ``strict``), and < ``below`` (<= with ``closed``) if given."""
    low = f"> {least:g}" if strict else f">= {least:g}"
    text = f"a finite number {low}" if below is None else f"in {'(' if strict else '['}{least:g}, {below:g}{']' if closed else ')'}"

    def check(key: str, value: Any) -> None:
        ok = _is_number(value) and (value > least if strict else value >= least)
        if ok and below is not None:
            ok = value <= below if closed else value < below
        if not ok:
            raise ValueError(f"{key} must be {text}, got {value!r}.")
    return check


def boolean() -> Check:
    def check(key: str, value: Any) -> None:
        if not isinstance(value, bool):
            raise ValueError(f"{key} must be true or false, got {value!r}.")
    return check


def string() -> Check:
    def check(key: str, value: Any) -> None:
        if not isinstance(value, str) or not value:
            raise ValueError(f"{key} must be a non-empty string, got {value!r}.")
    return check


def choice(choices: tuple[str, ...] | list[str], noun: str = "", label: str | None = None) -> Check:
    """One of ``choices``: ``Unknown <label> 'x'; valid <noun>: [...]``."""
    def check(key: str, value: Any) -> None:
        if not isinstance(value, str) or value not in choices:
            raise ValueError(f"Unknown {label or key} {value!r}; valid{' ' + noun if noun else ''}: {list(choices)}.")
    return check


def nullable(inner: Check, meaning: str, kind: str) -> Check:
    """``null`` (which means ``meaning``) or a value that ``inner`` accepts (``kind``)."""
    def check(key: str, value: Any) -> None:
        if value is None:
            return
        try:
            inner(key, value)
        except ValueError:
            raise ValueError(f"{key} must be null ({meaning}) or {kind}, got {value!r}.") from None
    return check


def module_list(empty: bool = False) -> Check:
    def check(key: str, value: Any) -> None:
        if not isinstance(value, list) or not (value or empty):
            kind = "a list" if empty else "a non-empty list"
            raise ValueError(f"{key} must be {kind} of modules (e.g. [sac-nn, dpg-rbf]), got {value!r}.")
        for description in value:
            parse_module(description)  # names the bad module and the valid ones
    return check


def fixed_list() -> Check:
    def check(key: str, value: Any) -> None:
        if not isinstance(value, list):
            raise ValueError(f"{key} must be a list of fixed controllers (valid: {list(FIXED_CONTROLLERS)}), got {value!r}.")
        for name in value:
            if name not in FIXED_CONTROLLERS:
                raise ValueError(f"Unknown fixed controller {name!r}; valid controllers: {list(FIXED_CONTROLLERS)}.")
    return check


def module(key: str, value: Any) -> None:
    parse_module(value)


def step_size_table(key: str, value: Any) -> None:
    if not isinstance(value, Mapping) or not all(_is_number(v) and v > 0 for v in value.values()):
        raise ValueError(f"{key} must map algorithms (sac, sac_rbf, ...) to step sizes > 0, got {value!r}.")
    try:
        step_sizes({k.replace("_", "-"): v for k, v in value.items()})
    except ValueError as err:
        raise ValueError(f"{key}: {err}") from None


def clip_table(key: str, value: Any) -> None:
    try:
        grad_clips({k.replace("_", "-"): v for k, v in value.items()} if isinstance(value, Mapping) else value)
    except (ValueError, TypeError, AttributeError) as err:
        raise ValueError(f"{key} must be null, a number > 0 or a table of them by algorithm, got {value!r}: {err}") from None


def groups(key: str, value: Any) -> None:
    if isinstance(value, str) or isinstance(value, list):
        return  # the names and their modules: validate_learner (resolve_groups)
    raise ValueError(f"{key} must be a grouping's name or a list of lists of module names, got {value!r}.")


def placement(key: str, value: Any) -> None:
    if value is None or (isinstance(value, list) and all(v is None or (isinstance(v, str) and v) for v in value)):
        return  # one entry per group: validate_learner (check_placement)
    raise ValueError(f"{key} must be null (every learner anywhere) or a list of one Ray resource name (or null: "
                     f"anywhere) per group, got {value!r}.")


def module_options_table(key: str, value: Any) -> None:
    if not isinstance(value, Mapping) or not all(isinstance(v, Mapping) for v in value.values()):
        raise ValueError(f"{key} must map module names to tables of meta-parameters "
                         f"({list(META_PARAMETERS)}), got {value!r}.")
    for name, options in value.items():
        try:
            check_meta_parameters(name, options)
        except ValueError as err:
            raise ValueError(f"{key}: {err}") from None


def mapping(key: str, value: Any) -> None:
    if not isinstance(value, Mapping):
        raise ValueError(f"{key} must be a table of keyword arguments, got {value!r}.")


def anything(key: str, value: Any) -> None:
    """Checked with its neighbours (``device``: validate; ``env.task``: with ``env.backend``)."""


# ----------------------------------------------------------------------------- the schema
# every key of recipes/config/ (config.yaml and experiment/*.yaml); OPTIONAL keys may be absent
SCHEMA: dict[str, Check] = {
    "seed": integer(0),
    "run_dir": string(),
    "threads": positive_int(),
    "device": string(),
    "compile": boolean(),
    "env.task": string(),
    "env.backend": choice(ENV_BACKENDS, "backends", label="backend"),
    "env.max_episode_steps": nullable(positive_int(), "the task's own limit", "a positive integer"),
    "experiment.name": string(),
    "experiment.module": module,
    "experiment.modules": module_list(),
    "experiment.fixed": fixed_list(),
    "experiment.mode": choice(MODES, "modes"),
    "experiment.bc_coef": number(),
    "experiment.weighting": choice(WEIGHTINGS, "weightings"),
    "experiment.value_loss": choice(VALUE_LOSSES, "value losses"),
    "experiment.mass_change_fraction": number(0.0, strict=True, below=1.0, closed=True),
    "agent.beta": number(),
    "agent.hold_steps": positive_int(),
    "agent.bc_coef": number(),
    "agent.bc_relative": boolean(),
    "agent.bc_states": nullable(positive_int(), "every state", "a positive integer"),
    "agent.gamma": number(0.0, below=1.0, closed=True),
    "agent.tau": number(0.0, strict=True, below=1.0, closed=True),
    "agent.seq_len": positive_int(),
    "agent.num_sequences": positive_int(),
    "agent.sequence_sampler": choice(SEQUENCE_SAMPLERS, "samplers"),
    "agent.exploration_scale": number(0.0, strict=True),
    "agent.fixed_exploration_scale": number(0.0, strict=True),
    "agent.lr": step_size_table,
    "agent.rbf_fit_frames": integer(0),
    "agent.num_qvalue_nets": positive_int(),
    "agent.mixing_value": choice(MIXING_VALUES, "mixing values"),
    "agent.mixing_source": choice(MIXING_SOURCES),
    "agent.fixed_values": choice(FIXED_VALUES),
    "agent.arbiter.preset": choice(tuple(PRESETS)),
    "agent.arbiter.num_qvalue_nets": integer(1),
    "agent.arbiter.samples": integer(0),
    "agent.arbiter.bootstrap": choice(ARBITER_BOOTSTRAPS),
    "agent.arbiter.scale": choice(ARBITER_SCALES),
    "agent.arbiter.gap_decay": number(0.0, below=1.0),
    "agent.arbiter.n_steps": integer(1),
    "agent.arbiter.acted_only": boolean(),
    "agent.arbiter.recent_frames": integer(0),
    "agent.arbiter.gamma": nullable(number(0.0, strict=True, below=1.0, closed=True), "agent.gamma", "a number in (0, 1]"),
    "agent.calibrate.every_frames": integer(0),
    "agent.calibrate.episodes": integer(1),
    "agent.weighting": choice(WEIGHTINGS, "weightings"),
    "agent.value_loss": choice(VALUE_LOSSES, "value losses"),
    "agent.truncation": number(0.0, strict=True),
    "agent.max_grad_norm": clip_table,
    "agent.module_options": module_options_table,
    "agent.schedule.retire_below": number(0.0, below=1.0),
    "agent.schedule.window_frames": positive_int(),
    "agent.schedule.queue": module_list(empty=True),
    "agent.schedule.min_modules": positive_int(),
    "collector.total_frames": positive_int(),
    "collector.num_envs": positive_int(),
    "collector.parallel": boolean(),
    "collector.workers": positive_int(),
    "collector.frames_per_batch": positive_int(),
    "collector.updates_per_frame": number(),
    "collector.init_random_frames": integer(0),
    "collector.max_seconds": nullable(number(0.0, strict=True), "no time budget", "a number > 0"),
    "learner.mode": choice(LEARNER_MODES, "modes"),
    "learner.backend": choice(BACKENDS, "backends"),
    "learner.groups": groups,
    "learner.sync_every": positive_int(),
    "learner.max_lag": nullable(integer(0), "no bound", "an integer >= learner.sync_every - 1"),
    "learner.ray_init": mapping,
    "learner.placement": placement,
    "buffer.capacity": positive_int(),
    "buffer.batch_size": positive_int(),
    "eval.every_frames": positive_int(),
    "eval.episodes": integer(0),
    "eval.max_episode_steps": positive_int(),
    "eval.same_initial_states": boolean(),
    "eval.batched": boolean(),
    "eval.stochastic_modules": boolean(),
    "eval.video": boolean(),
    "eval.video_modules": boolean(),
    "eval.video_width": even_int(),
    "eval.video_height": even_int(),
    "eval.video_frame_skip": positive_int(),
    "eval.video_fps": nullable(number(0.0, strict=True), "real time", "a number > 0"),
    "checkpoint.every_frames": positive_int(),
    "logger.backend": choice(LOGGERS, "loggers", label="logger"),
    "logger.progress": boolean(),
    "mass_change.frame": nullable(integer(0), "never", "an integer >= 0"),
    "mass_change.body": string(),
    "mass_change.scale": number(0.0, strict=True),
}
# keys that a configuration may leave out: the experiment's own, and those read with a default
OPTIONAL = ("experiment.module", "experiment.mass_change_fraction", "collector.num_envs", "collector.parallel",
            "collector.workers", "collector.max_seconds", "eval.same_initial_states", "eval.batched", "learner.max_lag")


def _leaves(tree: Any, prefix: str = "") -> list[str]:
    """The dotted keys of a config's values; a key of the schema holds its whole table (``agent.lr``)."""
    if isinstance(tree, dict) and prefix[:-1] not in SCHEMA:
        return [leaf for k, v in tree.items() for leaf in _leaves(v, f"{prefix}{k}.")] or [prefix[:-1]]
    return [prefix[:-1]]


def check_schema(cfg: DictConfig) -> None:
    """Every key's type and choices (:data:`SCHEMA`), and no key that the schema does not know."""
    run_keys = [str(k) for k in cfg.keys() if k != "hydra"]  # hydra's own node (return_hydra_config) is not the run's
    tree = OmegaConf.to_container(OmegaConf.masked_copy(cfg, run_keys), resolve=True)
    assert isinstance(tree, dict)
    unknown = [key for key in _leaves(tree) if key not in SCHEMA]
    if unknown:
        raise ValueError(f"Unknown config keys {unknown}: not in recipes/config/ (crail_torchrl.recipe.config.SCHEMA).")
    # experiment.* last: where it follows agent.<key> (${agent.weighting}), the error names the key that was set
    for key in sorted(SCHEMA, key=lambda k: k.startswith("experiment.")):
        check, node = SCHEMA[key], tree
        for part in key.split("."):
            node = node.get(part, KeyError) if isinstance(node, dict) else KeyError
        if node is KeyError:
            if key in OPTIONAL:
                continue
            raise ValueError(f"{key} is missing from the configuration (recipes/config/config.yaml defines it).")
        check(key, node)


# ----------------------------------------------------------------------------- checks across keys
def validate(cfg: DictConfig) -> None:
    """Fails at start-up, with the bad value and the valid choices, before anything is written."""
    resolve_task(cfg.env.task, cfg.env.backend)
    check_schema(cfg)
    if cfg.experiment.mode == "episodic" and cfg.agent.hold_steps != 1:
        raise ValueError(f"agent.hold_steps={cfg.agent.hold_steps} applies to experiment.mode=stepwise; the "
                         f"{cfg.experiment.name} experiment is episodic (one module per episode, Alg. 2): set "
                         "agent.hold_steps=1 or experiment.mode=stepwise.")
    device = check_device(cfg.device)
    num_envs, workers = cfg.collector.get("num_envs", 1), cfg.collector.get("workers", 1)
    if workers > 1 and num_envs > 1:
        raise ValueError(f"collector.workers={workers} and collector.num_envs={num_envs}: choose one way to collect "
                         "in parallel (several env processes in one collector, or several collector processes).")
    if workers > 1 and cfg.collector.frames_per_batch % workers:
        raise ValueError(f"collector.frames_per_batch={cfg.collector.frames_per_batch} must be a multiple of "
                         f"collector.workers={workers} (each worker collects frames_per_batch / workers steps a batch).")
    if workers > 1 and mass_change_frame(cfg) is not None:
        raise ValueError(f"mass_change needs collector.workers=1 (it scales the mass of one env), got {workers}.")
    if num_envs > 1 and cfg.collector.frames_per_batch % num_envs:
        raise ValueError(f"collector.frames_per_batch={cfg.collector.frames_per_batch} must be a multiple of "
                         f"collector.num_envs={num_envs} (each env steps frames_per_batch / num_envs times a batch).")
    if num_envs * workers > 1:  # envs whose steps each batch interleaves
        validate_interleaved(cfg, num_envs, workers)
    validate_calibration(cfg)
    validate_learner(cfg, device)
    validate_module_options(cfg)


def validate_module_options(cfg: DictConfig) -> None:
    """``agent.module_options`` names modules of the run (those of ``agent.schedule.queue`` included), and the
    schedule can change this run's set."""
    names = list(module_approximators(cfg))
    schedule = cfg.agent.get("schedule")
    if schedule is not None and schedule.retire_below > 0:
        if cfg.learner.mode == "async":
            raise ValueError("agent.schedule.retire_below > 0 changes the set of modules while training, which "
                             "learner.mode=async does not follow (each worker keeps its modules): set "
                             "learner.mode=sync or agent.schedule.retire_below=0.")
        if cfg.collector.get("workers", 1) > 1:
            raise ValueError(f"agent.schedule.retire_below > 0 changes the set of modules while training, which the "
                             f"collector.workers={cfg.collector.workers} processes would not see (their policy is a "
                             f"copy): set collector.workers=1 or agent.schedule.retire_below=0.")
        schedule_ = make_schedule(cfg)
        assert schedule_ is not None
        schedule_.check_against(names)  # the queue: valid descriptions, names of their own
        names += [module_name(d) for d in schedule.queue]
    unknown = sorted(set(cfg.agent.get("module_options") or {}) - set(names))
    if unknown:
        raise ValueError(f"agent.module_options names unknown modules {unknown}; this run's modules are {names} "
                         f"(a module of experiment.modules 'sac2-nn256:short' is named 'sac2_nn256_short').")


def check_device(name: str) -> torch.device:
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise ValueError(f"Unknown device {name!r}; valid devices: {DEVICES}.") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={name!r} but torch.cuda.is_available() is False here; use device=cpu.")
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"Unsupported device {name!r}; valid devices: {DEVICES}.")
    return device


def validate_interleaved(cfg: DictConfig, num_envs: int, workers: int) -> None:
    """Several envs or workers: their steps interleave in the one buffer, so sequences must follow one env."""
    setting = f"collector.num_envs={num_envs}" if num_envs > 1 else f"collector.workers={workers}"
    sequence_modules = [d for d in cfg.experiment.modules if parse_module(d)[0] == "reinforce"] + list(cfg.experiment.fixed)
    if sequence_modules and cfg.agent.sequence_sampler != "window":
        raise ValueError(
            f"{setting} interleaves the envs' steps in the one buffer, but modules "
            f"{sequence_modules} of experiment={cfg.experiment.name} train on sequences of T consecutive steps, "
            f"which agent.sequence_sampler={cfg.agent.sequence_sampler!r} reads as one trajectory; use "
            "agent.sequence_sampler=window (it follows one env per sequence) or collector.num_envs=1."
        )
    if sequence_modules:  # the window sampler finds each env's steps by the layout of whole batches
        fpb = cfg.collector.frames_per_batch
        for key in ("buffer.capacity", "collector.total_frames", "collector.init_random_frames"):
            value = OmegaConf.select(cfg, key)
            if value % fpb:
                raise ValueError(
                    f"with {setting} and modules {sequence_modules} that train on sequences, "
                    f"{key}={value} must be a multiple of collector.frames_per_batch={fpb}: every write to the "
                    "buffer must be a whole collector batch, so that each env's steps keep their place."
                )
    if num_envs > 1 and mass_change_frame(cfg) is not None:
        raise ValueError(f"mass_change needs collector.num_envs=1 (it scales the mass of one env), got {num_envs}.")


def validate_calibration(cfg: DictConfig) -> None:
    """``agent.calibrate`` against the evaluation's length, the mixing source and the learner's mode; the
    options that need the arbiter (``agent.fixed_values=skip``, ``agent.arbiter.*``) against its presence."""
    every = cfg.agent.calibrate.every_frames
    horizon = tail_horizon(cfg.agent.gamma) if every else 0  # the calibration's own cut-off
    if cfg.eval.max_episode_steps < horizon:
        raise ValueError(
            f"agent.calibrate.every_frames > 0 needs eval.max_episode_steps >= {horizon}, "
            f"got {cfg.eval.max_episode_steps}: a calibration episode cut off earlier holds no return-to-go that "
            f"gamma={cfg.agent.gamma} discounts to 1 %; raise eval.max_episode_steps or lower agent.gamma."
        )
    if cfg.agent.mixing_source == "arbiter" and every:
        raise ValueError("agent.calibrate.every_frames > 0 corrects each module's own V_i, but agent.mixing_source=arbiter "
                         "scores every module with one critic: set agent.calibrate.every_frames=0 or agent.mixing_source=own.")
    if cfg.agent.get("fixed_values", "train") == "skip" and cfg.agent.mixing_source != "arbiter":
        raise ValueError(f"agent.fixed_values=skip leaves the fixed controllers' own V untrained, but agent.mixing_source="
                         f"{cfg.agent.mixing_source} weighs every module by its own V_i (Eq. 2): set agent.fixed_values=train "
                         "or agent.mixing_source=arbiter.")
    arbiter = cfg.agent.arbiter
    if cfg.agent.mixing_source == "arbiter" and arbiter.n_steps > 1 and arbiter.bootstrap == "max":
        raise ValueError(f"agent.arbiter.n_steps={arbiter.n_steps} follows the policy that acted (agent.arbiter.bootstrap="
                         "module or mixture), but bootstrap=max evaluates a greedy policy no stored step followed: set "
                         "agent.arbiter.n_steps=1 or agent.arbiter.bootstrap=module.")
    if cfg.agent.mixing_source == "arbiter" and arbiter.acted_only and arbiter.bootstrap != "module":
        raise ValueError(f"agent.arbiter.acted_only=true fits each module's head at that module's own steps, so it needs "
                         f"agent.arbiter.bootstrap=module (one head per module), got {arbiter.bootstrap}.")
    if cfg.agent.mixing_source == "arbiter" and arbiter.get("recent_frames", 0):
        if arbiter.n_steps < 2:
            raise ValueError(f"agent.arbiter.recent_frames={arbiter.recent_frames} draws the arbiter's n-step windows from "
                             f"the newest steps, but agent.arbiter.n_steps={arbiter.n_steps} trains it on single "
                             "transitions; set agent.arbiter.n_steps > 1 or agent.arbiter.recent_frames=0.")
        if cfg.buffer.capacity < cfg.collector.total_frames:
            raise ValueError(f"agent.arbiter.recent_frames={arbiter.recent_frames} takes the newest steps as the last "
                             f"stored ones, which holds while the buffer does not wrap: buffer.capacity={cfg.buffer.capacity} "
                             f"< collector.total_frames={cfg.collector.total_frames}; raise buffer.capacity or set "
                             "agent.arbiter.recent_frames=0.")
    if cfg.agent.mixing_source == "arbiter" and cfg.learner.mode == "async":
        raise ValueError("agent.mixing_source=arbiter needs learner.mode=sync: the arbiter trains in the learner's loop, "
                         "beside every module; set learner.mode=sync or agent.mixing_source=own.")
    if every and cfg.learner.mode == "async":
        raise ValueError("agent.calibrate.every_frames > 0 needs learner.mode=sync: the async workers keep their own "
                         "copy of the mixture (their BC target), which would not see the offsets; set "
                         "agent.calibrate.every_frames=0 or learner.mode=sync.")


def validate_learner(cfg: DictConfig, device: torch.device) -> None:
    """The ``learner.*`` keys: the grouping of the modules, and where asynchronous learners may run."""
    learner = cfg.learner
    groups = resolve_groups(module_approximators(cfg), learner_groups(cfg), key="learner.groups")
    check_placement(groups, learner_placement(cfg), key="learner.placement")
    if learner.mode == "async" and learner.placement is not None and learner.backend != "ray":
        raise ValueError(f"learner.placement={learner_placement(cfg)!r} chooses Ray nodes; it needs learner.backend=ray, "
                         f"got learner.backend={learner.backend!r}.")
    max_lag = learner.get("max_lag")
    if max_lag is not None and max_lag < learner.sync_every - 1:
        raise ValueError(f"learner.max_lag={max_lag} must be null (no bound) or at least learner.sync_every - 1 = "
                         f"{learner.sync_every - 1}: a module publishes its parameters every learner.sync_every="
                         f"{learner.sync_every} updates.")
    if learner.mode == "async" and device.type != "cpu":
        raise ValueError(f"learner.mode=async runs on device=cpu only, got device={cfg.device!r}; use device=cpu.")
    if learner.mode == "async" and learner.backend == "ray":
        if importlib.util.find_spec("ray") is None:
            raise ValueError("learner.backend=ray needs ray, which is not installed: pip install -e '.[ray]', or use "
                             "learner.backend=processes.")
        try:
            keep_on_loopback(OmegaConf.to_container(learner.ray_init, resolve=True))  # type: ignore[arg-type]
        except (ValueError, RuntimeError) as err:
            raise ValueError(f"learner.ray_init: {err}") from None


def check_experiment_overrides(cfg: DictConfig) -> None:
    """An ``agent.*`` override that the experiment ignores (it fixes that key itself) is an error."""
    defaults = OmegaConf.load(CONFIG_DIR / "config.yaml").agent
    for key in EXPERIMENT_OWNED:
        if key not in cfg.experiment or OmegaConf.is_interpolation(cfg.experiment, key):
            continue  # the experiment follows agent.<key>
        fixed, asked = cfg.experiment[key], cfg.agent[key]
        if asked != defaults[key] and asked != fixed:
            raise ValueError(
                f"experiment={cfg.experiment.name} fixes experiment.{key}={fixed!r}, so agent.{key}={asked!r} "
                f"would be ignored. Set experiment.{key}={asked!r} to change it for this experiment (it then "
                f"differs from the experiment's definition), or leave agent.{key} at its default {defaults[key]!r}."
            )


# ----------------------------------------------------------------------------- derived values
def make_schedule(cfg: DictConfig) -> ModuleSchedule | None:
    """``agent.schedule`` as a :class:`~crail_torchrl.learner.ModuleSchedule`, or ``None`` (a fixed set)."""
    schedule = cfg.agent.get("schedule")
    if schedule is None or schedule.retire_below <= 0:
        return None
    return ModuleSchedule(list(schedule.queue), float(schedule.retire_below), int(schedule.window_frames),
                          int(schedule.min_modules))


def module_approximators(cfg: DictConfig) -> dict[str, str]:
    """Module name -> approximator, in mixture order (as ``CRAIL.build`` names them; fixed controllers: ``fixed``)."""
    out = {}
    for description in cfg.experiment.modules:
        out[module_name(description)] = parse_module(description)[1].lower()
    return out | {name: "fixed" for name in cfg.experiment.fixed}


def learner_groups(cfg: DictConfig) -> Any:
    """``learner.groups`` as plain Python (a grouping's name, or lists of module names)."""
    found = cfg.learner.groups
    return OmegaConf.to_container(found) if isinstance(found, ListConfig) else found


def learner_placement(cfg: DictConfig) -> list[str | None] | None:
    """``learner.placement`` as plain Python (``None``, or per group a Ray resource name or ``None``)."""
    found = cfg.learner.get("placement")
    return OmegaConf.to_container(found) if isinstance(found, ListConfig) else found  # type: ignore[return-value]


def episode_steps(cfg: DictConfig) -> int | None:
    """The training episodes' step limit: ``env.max_episode_steps``, or T in episodic experiments (Alg. 2, line 7)."""
    steps = cfg.env.max_episode_steps
    return cfg.agent.seq_len if steps is None and cfg.experiment.mode == "episodic" else steps


def mass_change_frame(cfg: DictConfig) -> int | None:
    """The frame at which the mass changes (section 4.2): ``mass_change.frame``, or the experiment's fraction of the budget."""
    if cfg.mass_change.frame is not None:
        return int(cfg.mass_change.frame)
    fraction = cfg.experiment.get("mass_change_fraction")
    return None if fraction is None else int(fraction * cfg.collector.total_frames)


def out_of_time(cfg: DictConfig, counters: dict) -> bool:
    """Whether the run has trained ``collector.max_seconds`` (collection and updates, over all its starts)."""
    budget = cfg.collector.get("max_seconds")
    return budget is not None and counters.get("seconds", 0.0) >= budget
