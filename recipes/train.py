"""CRAIL / CLIS recipe: every experiment of the paper's section 4 from one script.

    python recipes/train.py                                   # the README's main job
    python recipes/train.py experiment=clis env.task=walker2d env.backend=dm_control
    python recipes/train.py experiment=single experiment.module=sac-rbf
    python recipes/train.py experiment=mass_change mass_change.frame=5000000
    python recipes/train.py experiment=cpg

Every hyperparameter is named once, with its meaning, in recipes/config/.
A torchrl ``Collector`` runs the mixture behaviour policy (Alg. 1 or 2), one
``LazyTensorStorage`` holds the data D, viewed as random transitions (SAC,
DPG) and as sequences of length T (REINFORCE, fixed controllers' V), and
every module is updated from it. Rerunning the same command resumes from
the run folder's checkpoint, with every CSV log row written exactly once
(docs/reliability.md).
"""
from __future__ import annotations

import contextlib
import copy
import functools
import importlib.util
import json
import math
import os
import time
import warnings
from pathlib import Path
from typing import NamedTuple

# a sweep on hydra's Ray launcher (docs/scale.md) sends no usage statistics
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
# a local Ray instance (learner.backend=ray, hydra/launcher=ray_local) listens on 127.0.0.1 only. Ray reads this
# when it is imported, and torchrl imports it below; to join a cluster, start with it at 1 (docs/scale.md)
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")

import hydra  # noqa: E402
import torch  # noqa: E402
import tqdm  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from hydra.experimental.callback import Callback  # noqa: E402
from hydra.types import RunMode  # noqa: E402
from omegaconf import DictConfig, ListConfig, OmegaConf, open_dict, read_write  # noqa: E402
from tensordict import TensorDictBase  # noqa: E402
from torchrl.collectors import Collector, MultiSyncCollector  # noqa: E402
from torchrl.envs import ParallelEnv, SerialEnv  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402
from torchrl.record.loggers import CSVLogger, get_logger  # noqa: E402

from crail_torchrl.envs import make_env, resolve_task, scale_body_mass  # noqa: E402
from crail_torchrl.learner import (  # noqa: E402
    MIXING_SOURCES, SEQUENCE_SAMPLERS, CRAIL, calibrate_values, make_replay_buffers, parse_module, returns_to_go, sample_sequences,
    tail_horizon,
)
from crail_torchrl.learner.async_learners import BACKENDS, VERSION_KEY, AsyncLearners, resolve_groups  # noqa: E402
from crail_torchrl.learner.checkpoint import (  # noqa: E402
    CheckpointError, buffer_state, checkpoint_info, find_checkpoint, load_buffer_state, load_checkpoint_files,
    recover_checkpoint,
)
from crail_torchrl.learner.checkpoint import save_checkpoint as save_checkpoint_folder  # noqa: E402
from crail_torchrl.learner.run_lock import check_run_folder_free, hold_run_folder  # noqa: E402
from crail_torchrl.modules import FixedPolicy, UniformRandomPolicy  # noqa: E402
from crail_torchrl.networks import PRESETS  # noqa: E402
from crail_torchrl.objectives import ARBITER_BOOTSTRAPS, ARBITER_SCALES  # noqa: E402
from crail_torchrl.modules.cpg_params import cpg_policy_from_params, env_control_dt, halfcheetah_cpg  # noqa: E402
from crail_torchrl.ray_local import init_ray, keep_on_loopback  # noqa: E402
from crail_torchrl.record import (  # noqa: E402
    MujocoRenderer, NoGLBackendError, annotate_modules, log_video, record_episode, video_fps, write_video,
)

EXPERIMENTS = ("crail", "clis", "clis_original", "single", "mass_change", "cpg", "sac2_rbf")
FIXED_CONTROLLERS = ("cpg",)
LOGGERS = ("csv", "tensorboard", "wandb")
CHECKPOINT = "checkpoint"
CONFIG_DIR = Path(__file__).resolve().with_name("config")
# keys that may differ when a run is resumed (a prefix ending in "." covers its group); any other
# difference is refused. hydra.* (launcher, sweeper, output folders) is not part of the run's config.
RESUMABLE_KEYS = ("collector.total_frames", "collector.max_seconds", "eval.", "logger.", "checkpoint.", "threads", "compile",
                  "device", "run_dir", "learner.backend", "learner.groups", "learner.ray_init.")
# experiment keys that follow an agent.* default unless the experiment fixes them (clis: bc_coef = 0)
EXPERIMENT_OWNED = ("bc_coef", "weighting", "value_loss")
# learner.mode: sync, every module updated in the training loop; async, in workers on their own clocks (docs/scale.md)
LEARNER_MODES = ("sync", "async")
# baselines.json: the return of each baseline policy, and the number of episodes they were scored on
BASELINES = ("zero action", "uniform random")
BASELINE_EPISODES = "episodes"


# ----------------------------------------------------------------------------- set-up
def validate(cfg: DictConfig) -> None:
    """Fails at start-up, with the bad value and the valid choices, before anything is written."""
    resolve_task(cfg.env.task, cfg.env.backend)
    for description in cfg.experiment.modules:
        parse_module(description)
    for name in cfg.experiment.fixed:
        if name not in FIXED_CONTROLLERS:
            raise ValueError(f"Unknown fixed controller {name!r}; valid controllers: {list(FIXED_CONTROLLERS)}.")
    if cfg.logger.backend not in LOGGERS:
        raise ValueError(f"Unknown logger {cfg.logger.backend!r}; valid loggers: {list(LOGGERS)}.")
    for key in ("collector.total_frames", "collector.frames_per_batch", "buffer.capacity", "buffer.batch_size",
                "eval.every_frames", "eval.max_episode_steps", "checkpoint.every_frames", "agent.seq_len",
                "agent.num_sequences"):
        value = OmegaConf.select(cfg, key)
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{key} must be a positive integer, got {value!r}.")
    if cfg.agent.sequence_sampler not in SEQUENCE_SAMPLERS:
        raise ValueError(
            f"Unknown agent.sequence_sampler {cfg.agent.sequence_sampler!r}; valid samplers: {list(SEQUENCE_SAMPLERS)}."
        )
    try:
        device = torch.device(cfg.device)
    except (RuntimeError, TypeError):
        raise ValueError(f"Unknown device {cfg.device!r}; valid devices: 'cpu', 'cuda', 'cuda:<index>'.") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={cfg.device!r} but torch.cuda.is_available() is False here; use device=cpu.")
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"Unsupported device {cfg.device!r}; valid devices: 'cpu', 'cuda', 'cuda:<index>'.")
    if not isinstance(cfg.compile, bool):
        raise ValueError(f"compile must be true or false, got {cfg.compile!r}.")
    if cfg.eval.episodes < 0:
        raise ValueError(f"eval.episodes must be >= 0, got {cfg.eval.episodes!r}.")
    for key in ("eval.stochastic_modules", "eval.same_initial_states", "eval.video", "eval.video_modules"):
        if not isinstance(OmegaConf.select(cfg, key), bool):
            raise ValueError(f"{key} must be true or false, got {OmegaConf.select(cfg, key)!r}.")
    for key in ("eval.video_width", "eval.video_height"):
        value = OmegaConf.select(cfg, key)
        if not isinstance(value, int) or value < 2 or value % 2:
            raise ValueError(f"{key} must be an even integer >= 2 (H.264 needs even sizes), got {value!r}.")
    if not isinstance(cfg.eval.video_frame_skip, int) or cfg.eval.video_frame_skip < 1:
        raise ValueError(f"eval.video_frame_skip must be a positive integer, got {cfg.eval.video_frame_skip!r}.")
    fps = cfg.eval.video_fps
    if fps is not None and (isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0):
        raise ValueError(f"eval.video_fps must be null (real time) or a number > 0, got {fps!r}.")
    bc_states = cfg.agent.bc_states
    if bc_states is not None and (isinstance(bc_states, bool) or not isinstance(bc_states, int) or bc_states < 1):
        raise ValueError(f"agent.bc_states must be null (every state) or a positive integer, got {bc_states!r}.")
    if not isinstance(cfg.agent.rbf_fit_frames, int) or cfg.agent.rbf_fit_frames < 0:
        raise ValueError(f"agent.rbf_fit_frames must be an integer >= 0, got {cfg.agent.rbf_fit_frames!r}.")
    if not isinstance(cfg.collector.init_random_frames, int) or cfg.collector.init_random_frames < 0:
        raise ValueError(f"collector.init_random_frames must be an integer >= 0, got {cfg.collector.init_random_frames!r}.")
    if not cfg.collector.updates_per_frame >= 0:
        raise ValueError(f"collector.updates_per_frame must be >= 0, got {cfg.collector.updates_per_frame!r}.")
    num_envs = cfg.collector.get("num_envs", 1)
    if not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"collector.num_envs must be a positive integer, got {num_envs!r}.")
    workers = cfg.collector.get("workers", 1)
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"collector.workers must be a positive integer, got {workers!r}.")
    if workers > 1 and num_envs > 1:
        raise ValueError(f"collector.workers={workers} and collector.num_envs={num_envs}: choose one way to collect "
                         "in parallel (several env processes in one collector, or several collector processes).")
    if workers > 1 and cfg.collector.frames_per_batch % workers:
        raise ValueError(f"collector.frames_per_batch={cfg.collector.frames_per_batch} must be a multiple of "
                         f"collector.workers={workers} (each worker collects frames_per_batch / workers steps a batch).")
    if workers > 1 and mass_change_frame(cfg) is not None:
        raise ValueError(f"mass_change needs collector.workers=1 (it scales the mass of one env), got {workers}.")
    streams = num_envs * workers  # envs whose steps each batch interleaves
    if num_envs > 1:
        if cfg.collector.frames_per_batch % num_envs:
            raise ValueError(f"collector.frames_per_batch={cfg.collector.frames_per_batch} must be a multiple of "
                             f"collector.num_envs={num_envs} (each env steps frames_per_batch / num_envs times a batch).")
        if not isinstance(cfg.collector.get("parallel", True), bool):
            raise ValueError(f"collector.parallel must be true or false, got {cfg.collector.parallel!r}.")
    if streams > 1:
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
    seconds = cfg.collector.get("max_seconds")
    if seconds is not None and (isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or not seconds > 0):
        raise ValueError(f"collector.max_seconds must be null (no time budget) or a number > 0, got {seconds!r}.")
    calibrate = cfg.agent.calibrate
    for key in ("every_frames", "episodes"):
        value, least = calibrate.get(key), 0 if key == "every_frames" else 1
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            raise ValueError(f"agent.calibrate.{key} must be an integer >= {least}, got {value!r}.")
    horizon = tail_horizon(cfg.agent.gamma) if calibrate["every_frames"] else 0  # the calibration's own cut-off
    if cfg.eval.max_episode_steps < horizon:
        raise ValueError(
            f"agent.calibrate.every_frames > 0 needs eval.max_episode_steps >= {horizon}, "
            f"got {cfg.eval.max_episode_steps}: a calibration episode cut off earlier holds no return-to-go that "
            f"gamma={cfg.agent.gamma} discounts to 1 %; raise eval.max_episode_steps or lower agent.gamma."
        )
    if cfg.agent.mixing_source not in MIXING_SOURCES:
        raise ValueError(f"Unknown agent.mixing_source {cfg.agent.mixing_source!r}; valid: {list(MIXING_SOURCES)}.")
    arbiter = cfg.agent.arbiter
    for key, choices in (("bootstrap", ARBITER_BOOTSTRAPS), ("scale", ARBITER_SCALES), ("preset", tuple(PRESETS))):
        if arbiter[key] not in choices:
            raise ValueError(f"Unknown agent.arbiter.{key} {arbiter[key]!r}; valid: {list(choices)}.")
    for key, least in (("num_qvalue_nets", 1), ("samples", 0)):
        if isinstance(arbiter[key], bool) or not isinstance(arbiter[key], int) or arbiter[key] < least:
            raise ValueError(f"agent.arbiter.{key} must be an integer >= {least}, got {arbiter[key]!r}.")
    if not (isinstance(arbiter.gap_decay, (int, float)) and 0 <= arbiter.gap_decay < 1):
        raise ValueError(f"agent.arbiter.gap_decay must be in [0, 1), got {arbiter.gap_decay!r}.")
    if cfg.agent.mixing_source == "arbiter" and calibrate["every_frames"]:
        raise ValueError("agent.calibrate.every_frames > 0 corrects each module's own V_i, but agent.mixing_source=arbiter "
                         "scores every module with one critic: set agent.calibrate.every_frames=0 or agent.mixing_source=own.")
    if cfg.agent.mixing_source == "arbiter" and cfg.learner.mode == "async":
        raise ValueError("agent.mixing_source=arbiter needs learner.mode=sync: the arbiter trains in the learner's loop, "
                         "beside every module; set learner.mode=sync or agent.mixing_source=own.")
    if calibrate["every_frames"] and cfg.learner.mode == "async":
        raise ValueError("agent.calibrate.every_frames > 0 needs learner.mode=sync: the async workers keep their own "
                         "copy of the mixture (their BC target), which would not see the offsets; set "
                         "agent.calibrate.every_frames=0 or learner.mode=sync.")
    validate_learner(cfg, device)


def validate_learner(cfg: DictConfig, device: torch.device) -> None:
    """The ``learner.*`` keys: the mode, the backend, the publishing period and the grouping of the modules."""
    learner = cfg.learner
    if learner.mode not in LEARNER_MODES:
        raise ValueError(f"Unknown learner.mode {learner.mode!r}; valid modes: {list(LEARNER_MODES)}.")
    if learner.backend not in BACKENDS:
        raise ValueError(f"Unknown learner.backend {learner.backend!r}; valid backends: {list(BACKENDS)}.")
    if isinstance(learner.sync_every, bool) or not isinstance(learner.sync_every, int) or learner.sync_every < 1:
        raise ValueError(f"learner.sync_every must be a positive integer, got {learner.sync_every!r}.")
    resolve_groups(module_approximators(cfg), learner_groups(cfg), key="learner.groups")
    if learner.mode == "async" and device.type != "cpu":
        raise ValueError(f"learner.mode=async runs on device=cpu only, got device={cfg.device!r}; use device=cpu.")
    if learner.mode == "async" and learner.backend == "ray":
        if importlib.util.find_spec("ray") is None:
            raise ValueError("learner.backend=ray needs ray, which is not installed: pip install -e '.[ray]', or use "
                             "learner.backend=processes.")
        try:
            keep_on_loopback(OmegaConf.to_container(learner.ray_init, resolve=True))
        except (ValueError, RuntimeError) as err:
            raise ValueError(f"learner.ray_init: {err}") from None


def module_approximators(cfg: DictConfig) -> dict[str, str]:
    """Module name -> approximator, in mixture order (as ``CRAIL.build`` names them; fixed controllers: ``fixed``)."""
    out = {}
    for description in cfg.experiment.modules:
        algorithm, preset = parse_module(description)
        out[f"{algorithm}_{preset.lower()}"] = preset.lower()
    return out | {name: "fixed" for name in cfg.experiment.fixed}


def learner_groups(cfg: DictConfig):
    """``learner.groups`` as plain Python (a grouping's name, or lists of module names)."""
    groups = cfg.learner.groups
    return OmegaConf.to_container(groups) if isinstance(groups, ListConfig) else groups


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


def resumable(key: str) -> bool:
    """Whether config key ``key`` (dotted) may differ when a run is resumed (``RESUMABLE_KEYS``)."""
    return any(key == k or (k.endswith(".") and key.startswith(k)) for k in RESUMABLE_KEYS)


def _flat(tree, prefix: str = "") -> dict:
    if isinstance(tree, dict):
        out = {}
        for k, v in tree.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out or {prefix[:-1]: {}}
    return {prefix[:-1]: tree}


ABSENT = "<absent>"


def config_changes(saved: dict, cfg: DictConfig) -> tuple[dict, dict]:
    """``(refused, allowed)``: dotted key -> (saved value, asked value) for every key that differs.

    Allowed: the ``RESUMABLE_KEYS``, and keys that only one side has (``<absent>`` on the
    other): a newer or older version of the recipe's config added or removed them."""
    old, new = _flat(saved), _flat(OmegaConf.to_container(cfg, resolve=True))
    diff = {k: (old.get(k, ABSENT), new.get(k, ABSENT)) for k in sorted(set(old) | set(new))
            if old.get(k, ABSENT) != new.get(k, ABSENT)}
    ok = {k for k, (a, b) in diff.items() if resumable(k) or ABSENT in (a, b)}
    return {k: v for k, v in diff.items() if k not in ok}, {k: v for k, v in diff.items() if k in ok}


def check_resume(cfg: DictConfig) -> dict:
    """Refuses to resume a run folder with other hyperparameters; returns the allowed changes.

    The folder's ``config.yaml`` is the configuration the run started with. Only the
    ``RESUMABLE_KEYS`` may differ, and keys that another version of the config added or
    removed (docs/recipes.md); any other difference is a ``ValueError`` that lists every
    differing key as ``saved -> asked``.
    """
    path = Path(cfg.run_dir) / "config.yaml"
    if not path.exists():
        return {}
    refused, allowed = config_changes(OmegaConf.to_container(OmegaConf.load(path), resolve=True), cfg)
    if refused:
        lines = "\n".join(f"  {k}: {a!r} -> {b!r}" for k, (a, b) in refused.items())
        raise ValueError(
            f"{cfg.run_dir} holds a run made with other hyperparameters (saved -> asked):\n{lines}\n"
            f"Resuming may change only {list(RESUMABLE_KEYS)}. Choose another run_dir= for a new run, or rerun "
            f"with the saved values ({path})."
        )
    return allowed


def check_run_matches(run_dir: Path, meta: dict) -> None:
    """A run folder may only be resumed by the configuration that made it (``run.json``)."""
    path = run_dir / "run.json"
    if not path.exists():
        return
    old = json.loads(path.read_text())
    diff = {k: (old.get(k), meta[k]) for k in ("experiment", "task_id", "backend", "seed", "modules") if old.get(k) != meta[k]}
    if diff:
        raise ValueError(f"{run_dir} holds another run ({diff}, as (saved, asked)); choose another run_dir=.")


def preflight(cfg: DictConfig) -> dict:
    """Every check that needs no env and writes nothing: the values, the experiment's own keys, whether
    another process trains in the run folder, and whether this configuration may resume it. Returns the
    allowed changes."""
    validate(cfg)
    check_experiment_overrides(cfg)
    check_run_folder_free(cfg.run_dir)
    return check_resume(cfg)


class Preflight(Callback):
    """Runs :func:`preflight` when hydra has composed the config, before it creates the run folder
    and writes its own files (``hydra/``, ``train.log``): a bad override leaves the filesystem untouched.

    Hydra turns a callback's exceptions into warnings and goes on, so a failed check exits here
    (``SystemExit``, status 1) with the error's message.
    """

    def on_run_start(self, config: DictConfig, **kwargs) -> None:
        try:
            preflight(_without_hydra(config))
        except ValueError as err:
            raise SystemExit(f"{type(err).__name__}: {err}") from None

    def on_multirun_start(self, config: DictConfig, **kwargs) -> None:
        """Before a sweep writes anything: the overrides every run shares, and one folder per run.
        Each run's own values and resume are checked again when it starts (:func:`run`)."""
        try:
            job = _without_hydra(config)
            validate(job)
            check_experiment_overrides(job)
            check_sweep_folders(config)
            keep_sweep_on_loopback(config)
        except (ValueError, RuntimeError) as err:
            raise SystemExit(f"{type(err).__name__}: {err}") from None


def keep_sweep_on_loopback(config: DictConfig) -> None:
    """Before hydra's Ray launcher starts or joins Ray: a local instance on the loopback address
    (``hydra/launcher=ray_local``) needs ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, a cluster needs it unset or 1."""
    launcher = config.hydra.launcher
    if str(launcher.get("_target_", "")).endswith(".RayLauncher"):
        keep_on_loopback(OmegaConf.to_container(launcher.ray.init, resolve=True))


def _without_hydra(config: DictConfig) -> DictConfig:
    job = copy.deepcopy(config)
    with read_write(job), open_dict(job):
        del job["hydra"]
    return job


def check_sweep_folders(config: DictConfig) -> None:
    """A multirun puts every run in ``hydra.sweep.dir/hydra.sweep.subdir``, its ``run_dir``: two runs of a
    grid that would share a folder, or a ``run_dir=`` override, are an error naming the runs."""
    from hydra import compose
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    given = list(config.hydra.overrides.task)
    parsed = OverridesParser.create().parse_overrides(given)
    if any(o.key_or_group == "run_dir" for o in parsed):
        raise ValueError(
            "run_dir= is set per run in a multirun: each run goes to hydra.sweep.dir/hydra.sweep.subdir "
            f"({config.hydra.sweep.dir}/{OmegaConf.to_container(config.hydra.sweep, resolve=False)['subdir']}); "
            "choose the sweep's folder with hydra.sweep.dir= instead."
        )
    if not str(config.hydra.sweeper.get("_target_", "")).endswith("BasicSweeper"):
        return  # another sweeper draws its own runs
    swept = {o.key_or_group for o in parsed if o.is_sweep_override()}
    folders: dict[str, list[str]] = {}
    for batch in BasicSweeper.split_arguments(parsed, None):
        for job in batch:
            cfg = compose(config_name=config.hydra.job.config_name, overrides=list(job), return_hydra_config=True)
            folders.setdefault(str(cfg.hydra.sweep.subdir), []).append(
                " ".join(o for o in job if o.split("=")[0].lstrip("+~") in swept))
    for folder in folders:  # a sweep rerun while one of its runs still trains
        check_run_folder_free(Path(config.hydra.sweep.dir) / folder)
    shared = {folder: jobs for folder, jobs in folders.items() if len(jobs) > 1}
    if shared:
        folder, jobs = next(iter(shared.items()))
        raise ValueError(
            f"runs {jobs} of this sweep would share the folder {folder!r} (hydra.sweep.subdir names experiment, "
            "task, backend and seed). Add the swept key to the folder name, e.g. "
            "hydra.sweep.subdir='${experiment.name}_beta${agent.beta}_s${seed}'."
        )


def job_run_dir() -> str:
    """In a multirun, the folder hydra gives this run (``hydra.sweep.dir/hydra.sweep.subdir``), relative to
    the working directory when it is below it."""
    out = Path(HydraConfig.get().runtime.output_dir)
    try:
        return str(out.relative_to(Path.cwd()))
    except ValueError:
        return str(out)


def make_fixed_controllers(cfg: DictConfig, env) -> dict:
    """The experiment's fixed controllers; the CPG has shipped parameters for HalfCheetah only."""
    fixed = {}
    for name in cfg.experiment.fixed:
        scale = cfg.agent.fixed_exploration_scale
        if resolve_task(cfg.env.task, "gymnasium") == "HalfCheetah-v5":
            fixed[name] = halfcheetah_cpg(cfg.env.backend, exploration_scale=scale)
        else:  # an untuned gait: every joint at 1.5 Hz, neighbours in anti-phase
            dim = env.full_action_spec["action"].shape[-1]
            params = {"frequency": 1.5, "amplitude": [0.5] * dim, "phase": [math.pi * (k % 2) for k in range(dim)],
                      "offset": [0.0] * dim, "dt": env_control_dt(env)}
            fixed[name] = cpg_policy_from_params(params, exploration_scale=scale)
    return fixed


def build(cfg: DictConfig):
    """The envs, the learner and the two views of the replay buffer."""
    exp, agent = cfg.experiment, cfg.agent
    steps = episode_steps(cfg)  # Alg. 2 (episodic) runs episodes of T steps; stepwise runs keep the task's own limit
    env = make_env(cfg.env.task, cfg.env.backend, seed=cfg.seed, max_episode_steps=steps)
    eval_env = make_env(cfg.env.task, cfg.env.backend, seed=cfg.seed + 1000, max_episode_steps=cfg.eval.max_episode_steps)
    spec = env.full_action_spec["action"]
    obs_dim = env.observation_spec["observation"].shape[-1]
    crail = CRAIL.build(
        list(exp.modules), obs_dim, spec,
        fixed=make_fixed_controllers(cfg, env),
        beta=agent.beta, bc_coef=exp.bc_coef, mode=exp.mode, gamma=agent.gamma, tau=agent.tau,
        seq_len=agent.seq_len, exploration_scale=agent.exploration_scale,
        lr={key.replace("_", "-"): value for key, value in agent.lr.items()},
        sac_kwargs={"num_qvalue_nets": agent.num_qvalue_nets}, mixing_value=agent.mixing_value,
        mixing_source=agent.mixing_source, arbiter_kwargs=OmegaConf.to_container(agent.arbiter),
        reinforce_kwargs={"weighting": exp.weighting, "truncation": agent.truncation, "value_loss": exp.value_loss},
        max_grad_norm=({key.replace("_", "-"): value for key, value in agent.max_grad_norm.items()}
                       if isinstance(agent.max_grad_norm, DictConfig) else agent.max_grad_norm),
        compile=cfg.compile, device=cfg.device, bc_states=agent.bc_states,
    )
    primer = crail.mixture.make_tensordict_primer()
    if primer is not None:
        env.append_transform(primer)
        eval_env.append_transform(primer.clone())
    env = make_collect_env(cfg, env, steps, primer)
    transitions, sequences = replay_factory(cfg, crail)()
    return env, eval_env, crail, transitions, sequences


def replay_factory(cfg: DictConfig, crail: CRAIL) -> functools.partial:
    """Builds the two views of the replay storage (``make_replay_buffers``): the run's, and a Ray replay host's.
    With several envs or workers, each collector batch [envs, steps] is stored env after env, and the sequences
    of ``crail``'s sequence modules follow one env."""
    agent = cfg.agent
    num_envs = cfg.collector.get("num_envs", 1) * cfg.collector.get("workers", 1) if crail.needs("sequences") else 1
    return functools.partial(
        make_replay_buffers, cfg.buffer.capacity, cfg.buffer.batch_size, agent.num_sequences, agent.seq_len,
        sequence_sampler=agent.sequence_sampler, device=cfg.device, num_envs=num_envs,
        steps_per_env=cfg.collector.frames_per_batch // num_envs,
    )


def make_learners(cfg: DictConfig, crail: CRAIL, transitions, sequences, frames: int) -> AsyncLearners:
    """``learner.mode=async``: the module learners on ``learner.backend`` (started when updates begin).
    With ``learner.backend=ray``: on the Ray instance this process is connected to, else on a new one
    started with the non-null ``learner.ray_init`` arguments."""
    make_replay = None
    if cfg.learner.backend == "ray":
        init_ray(OmegaConf.to_container(cfg.learner.ray_init, resolve=True))
        make_replay = replay_factory(cfg, crail)
    # a resumed run seeds its workers afresh: their replay samples do not repeat the first start's
    return AsyncLearners(crail, transitions, sequences, groups=learner_groups(cfg), sync_every=cfg.learner.sync_every,
                         backend=cfg.learner.backend, make_replay=make_replay, threads=cfg.threads,
                         seed=cfg.seed * 1_000_003 + frames)


@contextlib.contextmanager
def terminated_on_error(learners: AsyncLearners | None):
    """Ends the learners' workers if the training loop raises."""
    try:
        yield
    except BaseException:
        if learners is not None:
            learners.terminate()
        raise


@contextlib.contextmanager
def learners_paused(learners: AsyncLearners | None):
    """No learner update starts inside (evaluations and checkpoints are not training time)."""
    if learners is None:
        yield
        return
    learners.pause()
    try:
        yield
    finally:
        learners.resume()


def out_of_time(cfg: DictConfig, counters: dict) -> bool:
    """Whether the run has trained ``collector.max_seconds`` (collection and updates, over all its starts)."""
    budget = cfg.collector.get("max_seconds")
    return budget is not None and counters.get("seconds", 0.0) >= budget


def make_collect_env(cfg: DictConfig, env, max_episode_steps, primer=None):
    """``env`` itself, or with ``collector.num_envs`` > 1 a torchrl ``ParallelEnv`` (``SerialEnv`` with
    ``collector.parallel=false``) of that many copies, env ``i`` seeded ``seed + 10007 * i`` (env 0 as ``env``).
    Each copy carries its own ``primer`` (the mixture's state: the CPG's oscillators, the episodic choice)."""
    num_envs = cfg.collector.get("num_envs", 1)
    if num_envs == 1:
        return env
    env.close()
    batched = ParallelEnv if cfg.collector.get("parallel", True) else SerialEnv
    out = batched(num_envs, env_makers(cfg, num_envs, max_episode_steps, primer))
    out.task_id = env.task_id
    return out


def env_makers(cfg: DictConfig, count: int, max_episode_steps, primer=None) -> list:
    """``count`` picklable env makers, env ``i`` seeded ``seed + 10007 * i``, each with its own copy of ``primer``."""
    return [functools.partial(make_env, cfg.env.task, cfg.env.backend, cfg.seed + 10007 * i,
                              max_episode_steps=max_episode_steps, transform=None if primer is None else primer.clone())
            for i in range(count)]


def make_collector(cfg: DictConfig, env, policy, frames: int, worker_envs: list | None = None):
    """torchrl's ``Collector`` over ``env``, or with ``worker_envs`` a ``MultiSyncCollector`` that steps each of them
    in its own process and stacks their steps, ``[workers, frames_per_batch / workers]``: every batch holds the
    same number of steps of every worker, the layout the window sampler follows. Envs on the CPU; the policy, the
    data it stores and the updates on ``cfg.device``."""
    kwargs = dict(frames_per_batch=min(cfg.collector.frames_per_batch, frames), total_frames=frames,
                  exploration_type=ExplorationType.RANDOM, env_device="cpu", policy_device=cfg.device,
                  storing_device=cfg.device, trust_policy=isinstance(policy, UniformRandomPolicy))  # no parameters
    if worker_envs is None:
        return Collector(env, policy, **kwargs)
    return MultiSyncCollector(worker_envs, policy, cat_results="stack", **kwargs)


def episode_steps(cfg: DictConfig) -> int | None:
    """The training episodes' step limit: ``env.max_episode_steps``, or T in episodic experiments (Alg. 2, line 7)."""
    steps = cfg.env.max_episode_steps
    return cfg.agent.seq_len if steps is None and cfg.experiment.mode == "episodic" else steps


def mass_change_frame(cfg: DictConfig) -> int | None:
    if cfg.mass_change.frame is not None:
        return int(cfg.mass_change.frame)
    fraction = cfg.experiment.get("mass_change_fraction")
    return None if fraction is None else int(fraction * cfg.collector.total_frames)


# ----------------------------------------------------------------------------- evaluation
@torch.no_grad()
def eval_rollouts(policy, env, episodes: int, max_steps: int,
                  exploration: ExplorationType = ExplorationType.DETERMINISTIC, record=None,
                  seeds: list[int] | None = None) -> list[TensorDictBase]:
    """``episodes`` episodes of ``policy``, greedy by default. ``record(policy, exploration)``, if given,
    runs the first episode instead (rendering it) and returns its rollout. ``seeds``: episode i starts
    after ``env.set_seed(seeds[i])``, so that every policy given the same seeds starts from the same states."""
    out = []
    with set_exploration_type(exploration):
        for i in range(episodes):
            if seeds is not None:
                env.set_seed(seeds[i])
            if i == 0 and record is not None:
                out.append(record(policy, exploration))
            else:
                out.append(env.rollout(max_steps, policy, break_when_any_done=True, auto_cast_to_device=True))
    return out


def mean_return(rollouts: list[TensorDictBase]) -> float:
    return sum(td["next", "reward"].sum().item() for td in rollouts) / max(len(rollouts), 1)


def evaluate(policy, env, episodes: int, max_steps: int, exploration: ExplorationType = ExplorationType.DETERMINISTIC,
             record=None, seeds: list[int] | None = None) -> float:
    """Mean return of ``policy`` over ``episodes`` episodes (paper: 10 per module), greedy by default."""
    return mean_return(eval_rollouts(policy, env, episodes, max_steps, exploration, record, seeds))


def eval_seeds(cfg: DictConfig, episodes: int) -> list[int] | None:
    """The evaluation env's seed for each episode with ``eval.same_initial_states`` (every policy of every
    evaluation then starts its episode i from the same state), else ``None`` (the env's own sequence)."""
    if not cfg.eval.get("same_initial_states", False):
        return None
    return [10_000 * (cfg.seed + 1) + 7 * k for k in range(episodes)]


def value_calibration(crail: CRAIL, rollouts: dict[str, list[TensorDictBase]], gamma: float) -> dict[str, dict]:
    """For every module: the mean over its evaluation episodes of its own mixing value V_i(x_0) at the first
    state (what Eq. 2 compares) and of the discounted return G_0 it then collected. A V_i far above G_0 is
    an optimistic value, which draws the mixing weight onto module i."""
    out = {}
    for i, (name, episodes) in enumerate(rollouts.items()):
        if not episodes:
            continue
        first = torch.stack([td[0] for td in episodes])
        values = crail.mixture.state_values(first)[..., i]
        g0 = [returns_to_go(td["next", "reward"], gamma)[0].item() for td in episodes]
        out[name] = {"value": values.mean().item(), "discounted_return": sum(g0) / len(g0)}
        if crail.mixture.scorer is not None:  # the arbiter's score of the module's action at x_0, against the same G_0
            out[name]["arbiter_value"] = crail.mixture.scorer.module_values(first)[..., i].mean().item()
    return out


def evaluate_baselines(env, cfg: DictConfig) -> dict[str, float]:
    """What doing nothing and acting at random score on the evaluation env: the zero action
    (greedy), and uniform random actions, over ``eval.episodes`` episodes (at least 3)."""
    spec = env.full_action_spec["action"]
    zero = FixedPolicy(lambda obs: torch.zeros(*obs.shape[:-1], spec.shape[-1], dtype=obs.dtype), spec)
    n, steps = max(cfg.eval.episodes, 3), cfg.eval.max_episode_steps
    seeds = eval_seeds(cfg, n)
    return {BASELINES[0]: evaluate(zero, env, n, steps, seeds=seeds),
            BASELINES[1]: evaluate(UniformRandomPolicy(spec), env, n, steps, ExplorationType.RANDOM, seeds=seeds)}


def run_baselines(run_dir: Path, env, cfg: DictConfig) -> dict[str, float]:
    """The run's ``baselines.json``: read if an earlier end of the same run wrote it over as many episodes
    (a rerun of a finished run, whose evaluation env has seen other episodes, would score other ones), else
    evaluated and written with the number of episodes it scored."""
    path = run_dir / "baselines.json"
    episodes = max(cfg.eval.episodes, 3)
    if path.is_file():
        try:
            saved = json.loads(path.read_text())
        except json.JSONDecodeError:
            saved = None
        if isinstance(saved, dict) and set(saved) - {BASELINE_EPISODES} == set(BASELINES):
            scored = saved.get(BASELINE_EPISODES, episodes)  # files written before the count was kept
            if scored == episodes:
                return {name: saved[name] for name in BASELINES}
            print(f"{path} scored {scored} episodes and eval.episodes asks {episodes}: evaluating the baselines again")
    baselines = evaluate_baselines(env, cfg)
    path.write_text(json.dumps({**baselines, BASELINE_EPISODES: episodes}, indent=1))
    return baselines


def evaluate_all(crail: CRAIL, env, cfg: DictConfig, videos: EvalVideos | None = None,
                 step: int = 0) -> tuple[dict[str, float], dict[str, dict]]:
    """The mean returns of every module alone (greedy), the mixture greedy (``mixture``: the top-weighted
    module's mean action) and the mixture stochastic (``mixture_stochastic``: pi_bar itself), and every
    module's ``value_calibration``. With ``eval.stochastic_modules``, also every module alone acting with
    its stochastic policy (``<module>/stochastic``), the policy that pi_bar samples. With ``videos``, the
    first episode of the mixture (and of every module, ``eval.video_modules``) is recorded."""
    n, steps = cfg.eval.episodes, cfg.eval.max_episode_steps
    single = len(crail.modules) == 1  # one module: the greedy mixture is that module, evaluated here
    def record(name):
        if videos is None or not videos.wants(name, single):
            return None
        return functools.partial(videos.record, name, step, "mixture" if single else name)
    seeds = eval_seeds(cfg, n)  # eval.same_initial_states: every policy below starts from the same states
    episodes = {name: eval_rollouts(m.actor, env, n, steps, record=record(name), seeds=seeds)
                for name, m in crail.modules.items()}
    out = {name: mean_return(eps) for name, eps in episodes.items()}
    out["mixture"] = (next(iter(out.values())) if single
                      else evaluate(crail.mixture, env, n, steps, record=record("mixture"), seeds=seeds))
    out["mixture_stochastic"] = evaluate(crail.mixture, env, n, steps, ExplorationType.RANDOM, seeds=seeds)
    if cfg.eval.stochastic_modules:
        for name, m in crail.modules.items():
            out[f"{name}/stochastic"] = evaluate(m.actor, env, n, steps, ExplorationType.RANDOM, seeds=seeds)
    return out, value_calibration(crail, episodes, cfg.agent.gamma)


def log_evaluation(logger: RunLogger, returns: dict[str, float], calibration: dict[str, dict], step: int) -> None:
    """``eval/<policy>/return`` for every policy (``eval/<module>/return_stochastic`` for a module's
    stochastic policy), ``eval/<module>/value`` and ``eval/<module>/discounted_return``."""
    for name, ret in returns.items():
        policy, _, kind = name.partition("/")
        logger.log_scalar(f"eval/{policy}/return_{kind}" if kind else f"eval/{name}/return", ret, step=step)
    for name, terms in calibration.items():
        for k, v in terms.items():
            logger.log_scalar(f"eval/{name}/{k}", v, step=step)


class EvalVideos:
    """Videos of evaluation episodes (``eval.video``): the greedy mixture's first episode, and with
    ``eval.video_modules`` every module's, rendered at a fixed size every ``eval.video_frame_skip`` steps,
    annotated with the module acting at each step, written to ``run_dir/videos/<policy>_<frame>.mp4``
    and sent to the logger (``eval/<policy>/video``)."""

    def __init__(self, cfg: DictConfig, env, run_dir: Path, logger: RunLogger, modules: list[str]) -> None:
        self.cfg, self.env, self.logger, self.modules = cfg.eval, env, logger, modules
        self.folder = run_dir / "videos"
        self.renderer = MujocoRenderer(env, cfg.eval.video_width, cfg.eval.video_height)  # NoGLBackendError
        self.fps = video_fps(env, cfg.eval.video_frame_skip, cfg.eval.video_fps)
        self.written: list[Path] = []

    def wants(self, name: str, single: bool) -> bool:
        return self.cfg.video_modules or name == "mixture" or single

    def record(self, name: str, step: int, label: str, policy, exploration: ExplorationType):
        """One evaluation episode of ``policy``, rendered; returns its rollout."""
        episode = record_episode(self.env, policy, self.cfg.max_episode_steps, self.renderer,
                                 self.cfg.video_frame_skip, exploration)
        td = episode.rollout
        if label == "mixture" and "mixture_component" in td.keys():
            acting, title = td["mixture_component"], "mixture (greedy)"
        else:  # a module alone: its own colour
            acting, title = [self.modules.index(name)] * td.shape[0], name
        frames = annotate_modules(episode.frames, episode.steps, self.modules, acting,
                                  title=f"{title}, frame {step}: return {episode.episode_return:.0f}")
        path = write_video(self.folder / f"{label}_{step}.mp4", frames, self.fps)
        self.written.append(path)
        self.logger.log_video(f"eval/{label}/video", path, step, frames, self.fps)
        return td

    def close(self) -> None:
        self.renderer.close()


def make_eval_videos(cfg: DictConfig, env, run_dir: Path, logger: RunLogger, modules: list[str]) -> EvalVideos | None:
    """``EvalVideos`` when ``eval.video`` is on and rendering works here; otherwise ``None``, saying why."""
    if not cfg.eval.video or cfg.eval.episodes == 0:
        return None
    try:
        return EvalVideos(cfg, env, run_dir, logger, modules)
    except NoGLBackendError as err:
        print(f"eval.video=true, but no video can be rendered here: {err} The run goes on without videos.", flush=True)
        return None


# ----------------------------------------------------------------------------- checkpoints
def save_checkpoint(run_dir: Path, crail: CRAIL, transitions, counters: dict, latest_eval: dict | None = None,
                    learners: AsyncLearners | None = None) -> dict:
    """Writes ``checkpoint/`` atomically (crail_torchrl.learner.checkpoint); returns the bytes of each file.
    With asynchronous ``learners``, the modules' states are their workers' live ones."""
    learner = crail.state_dict() if learners is None else learners.state_dict()
    state = {"learner": learner, "counters": counters, "rng": torch.get_rng_state(),
             "latest_eval": dict(latest_eval or {})}
    return save_checkpoint_folder(run_dir / CHECKPOINT, {"state.pt": state, "buffer.pt": buffer_state(transitions)},
                                  info={"frames": counters["frames"], "stored": len(transitions)})


def load_checkpoint(run_dir: Path, crail: CRAIL, transitions) -> dict:
    """Restores the learner, the buffer and the counters; a bad checkpoint is an error that deletes nothing."""
    return _load_checkpoint(run_dir, crail, transitions)[0]


def set_torch_options(cfg: DictConfig) -> None:
    """The process-wide torch settings of a run: ``threads`` intra-op threads, and denormals flushed to 0."""
    torch.set_num_threads(cfg.threads)
    # Tiny importance weights make tiny gradients; denormal floats slow CPU
    # matmuls several-fold (REINFORCE x NN: 53 -> 17 ms an update, docs/results.md).
    torch.set_flush_denormal(True)


class LoadedRun(NamedTuple):
    """A run folder restored by :func:`load_run`."""
    cfg: DictConfig
    crail: CRAIL
    eval_env: object  # a new copy of the run's evaluation env, seeded as the run's
    transitions: object  # its replay buffer
    frames: int  # the frames the checkpoint had collected


def load_run(run_dir: str | Path) -> LoadedRun:
    """A finished or interrupted run folder: its ``config.yaml`` (keys added to recipes/config/ since then
    take their defaults), and its learner and buffer restored from ``checkpoint/``."""
    from hydra import compose, initialize_config_dir

    run_dir = Path(run_dir)
    saved = run_dir / "config.yaml"
    if not saved.is_file():
        raise FileNotFoundError(f"{run_dir} holds no config.yaml: not a run folder of recipes/train.py.")
    old = OmegaConf.load(saved)
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("config", overrides=[f"experiment={_experiment_option(old, saved)}"])
    cfg = OmegaConf.merge(cfg, old)  # the saved values; keys added since keep their defaults
    cfg.run_dir = str(run_dir)
    set_torch_options(cfg)  # as the run had: `threads=1` beside other runs
    torch.manual_seed(cfg.seed)
    env, eval_env, crail, transitions, _ = build(cfg)
    env.close()
    counters = load_checkpoint(run_dir, crail, transitions)
    return LoadedRun(cfg, crail, eval_env, transitions, int(counters["frames"]))


def _experiment_option(saved: DictConfig, path: Path) -> str:
    """The ``experiment=`` option of a saved config: its name, or ``single`` for ``single_<module>``."""
    name, options = saved.experiment.name, sorted(p.stem for p in (CONFIG_DIR / "experiment").glob("*.yaml"))
    if name in options:
        return name
    if name == f"single_{saved.experiment.get('module')}":
        return "single"
    raise ValueError(f"{path}: experiment {name!r} is none of recipes/config/experiment/ ({options}) "
                     "nor single_<module>.")


def _load_checkpoint(run_dir: Path, crail: CRAIL, transitions) -> tuple[dict, dict]:
    path = run_dir / CHECKPOINT
    files = load_checkpoint_files(path, ("state.pt", "buffer.pt"))  # CheckpointError: the file and the cause
    state = files["state.pt"]
    try:
        crail.load_state_dict(state["learner"])
        load_buffer_state(transitions, files["buffer.pt"])
        torch.set_rng_state(state["rng"])
        counters = dict(state["counters"])
    except (KeyError, ValueError, RuntimeError, TypeError) as err:  # readable, but not what this learner holds
        raise CheckpointError(path / "state.pt", f"its content does not fit this learner ({type(err).__name__}: {err})") from err
    return counters, dict(state.get("latest_eval", {}))


# ----------------------------------------------------------------------------- logs
class RunLogger:
    """The logger of ``logger.backend`` (torchrl's CSV, TensorBoard or W&B logger under ``run_dir``), and
    a CSV copy of every scalar in ``run_dir/logs/scalars/`` whatever the backend: the figures, the
    summary and the resume's one-row-per-step guarantee read those files."""

    def __init__(self, backend: str, run_dir: Path) -> None:
        if backend == "wandb":  # the run's folder names the W&B run; its files go to run_dir/wandb/
            self.logger = get_logger("wandb", logger_name=str(run_dir), experiment_name=run_dir.name,
                                     wandb_kwargs={"project": "crail_torchrl"})
        else:
            self.logger = get_logger(backend, logger_name=str(run_dir), experiment_name="logs")
        self.csv = self.logger if backend == "csv" else CSVLogger(exp_name="logs", log_dir=str(run_dir))

    def log_scalar(self, name: str, value: float, step: int) -> None:
        self.logger.log_scalar(name, value, step=step)
        if self.csv is not self.logger:
            self.csv.log_scalar(name, value, step=step)

    def log_video(self, tag: str, path: Path, step: int, frames, fps: float) -> None:
        """The video file ``path`` to the logger (crail_torchrl.record.log_video)."""
        log_video(self.logger, tag, path, step, frames, fps)

    def close(self) -> None:
        if self.csv is not self.logger:
            for f in self.csv.experiment.files.values():
                f.close()
            self.csv.experiment.files.clear()
        finish = getattr(getattr(self.logger, "experiment", None), "finish", None)  # W&B: write the run's files
        if callable(finish):
            finish()
        close = getattr(getattr(self.logger, "experiment", None), "close", None)  # TensorBoard: flush the events
        if callable(close):
            close()


def _csv_step(row: str) -> int | None:
    """The step of a ``step,value`` row of torchrl's CSV logger, or ``None`` for anything else."""
    parts = row.split(",")
    if len(parts) != 2 or not parts[0].isdigit():
        return None
    try:
        float(parts[1])
    except ValueError:
        return None
    return int(parts[0])


def truncate_csv_logs(scalars: Path, frames: int) -> int:
    """Keeps the rows of every CSV log up to ``frames`` (the checkpoint's), complete rows only; returns
    how many rows were dropped. The resumed run rewrites the later ones, so each step is logged once.
    A file is rewritten atomically (``os.replace``); a file left with no row is removed."""
    dropped = 0
    if not scalars.exists():
        return 0
    for leftover in scalars.rglob("*.csv.tmp"):  # a kill during an earlier truncation
        leftover.unlink()
    for path in sorted(scalars.rglob("*.csv")):
        lines = path.read_text().split("\n")
        rows, cut = lines[:-1], lines[-1]  # ``cut``: a row a kill interrupted (no newline yet)
        keep = [r for r in rows if (step := _csv_step(r)) is not None and step <= frames]
        if len(keep) == len(rows) and not cut:
            continue
        dropped += len(rows) - len(keep) + bool(cut)
        if not keep:
            path.unlink()
            continue
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("".join(r + "\n" for r in keep))
        os.replace(tmp, path)
    return dropped


# ----------------------------------------------------------------------------- training
def run(cfg: DictConfig) -> dict:
    """Trains, evaluates, logs and checkpoints one run; returns the final evaluation. One process at a time
    trains in a run folder: a second one gets a ``RunFolderInUse`` error before it writes anything."""
    allowed = preflight(cfg)  # before anything is written
    with hold_run_folder(cfg.run_dir):
        return _run(cfg, allowed)


def _run(cfg: DictConfig, allowed: dict) -> dict:
    run_dir = Path(cfg.run_dir)
    found, why = find_checkpoint(run_dir / CHECKPOINT)
    if found is not None:  # the first lines of a resumed run
        frame = checkpoint_info(found).get("frames", "?")
        print(f"resuming {run_dir} from frame {frame}: checkpoint {found} ({why})", flush=True)
        for key, (a, b) in allowed.items():
            print(f"  resumed with {key}: {a!r} -> {b!r}", flush=True)
    elif (run_dir / "logs").exists():
        print(f"{run_dir} holds no checkpoint: starting at frame 0, its log rows are rewritten", flush=True)
    set_torch_options(cfg)
    torch.manual_seed(cfg.seed)
    warnings.filterwarnings("ignore", category=DeprecationWarning, module="torchrl|tensordict")  # theirs, not ours
    env, eval_env, crail, transitions, sequences = build(cfg)
    modules = list(crail.modules)
    meta = {
        "label": cfg.experiment.name, "experiment": cfg.experiment.name, "task": cfg.env.task, "task_id": env.task_id,
        "backend": cfg.env.backend, "seed": cfg.seed, "modules": modules,
    }
    check_run_matches(run_dir, meta)
    counters = {"frames": 0, "updates": 0, "next_eval": 0, "next_checkpoint": cfg.checkpoint.every_frames, "mass_changed": False}
    traj_offset = 0
    latest_eval: dict[str, float] = {}
    if found is not None:
        recover_checkpoint(run_dir / CHECKPOINT)  # after an interrupted write, the folder found above becomes checkpoint/
        counters, latest_eval = _load_checkpoint(run_dir, crail, transitions)
        if len(transitions):  # new trajectory ids must not continue a stored trajectory
            traj_offset = int(transitions.storage[: len(transitions)]["collector", "traj_ids"].max()) + 1
    # rows past the checkpoint's frame (all of them without a checkpoint) came from an interrupted run
    truncate_csv_logs(run_dir / "logs" / "scalars", counters["frames"])
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "run.json").write_text(json.dumps(meta, indent=1))
    if not (run_dir / "config.yaml").exists():  # the configuration the run started with, kept on resume
        (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    logger = RunLogger(cfg.logger.backend, run_dir)
    videos = make_eval_videos(cfg, eval_env, run_dir, logger, modules)

    change_at = mass_change_frame(cfg)
    def apply_mass_change():
        for e in (env, eval_env):
            scale_body_mass(e, cfg.mass_change.body, cfg.mass_change.scale)
        counters["mass_changed"] = True
    if counters["mass_changed"]:
        apply_mass_change()

    total = cfg.collector.total_frames
    remaining = total - counters["frames"]
    bar = tqdm.tqdm(total=total, initial=counters["frames"], disable=not cfg.logger.progress, unit="frame", dynamic_ncols=True)
    random_left = max(0, min(cfg.collector.init_random_frames - counters["frames"], remaining))

    workers = cfg.collector.get("workers", 1)
    worker_envs = None if workers == 1 else env_makers(cfg, workers, episode_steps(cfg), crail.mixture.make_tensordict_primer())

    def batches():
        """The warm-up's uniform random frames (true density stored), then the mixture's; trajectory
        ids continue those already stored, across both collectors."""
        offset = traj_offset
        # workers in other processes get the mixture with every loss it reads V_i from, and so all its state
        acting = crail.mixture if worker_envs is None else crail.acting_policy()
        for policy, frames in ((UniformRandomPolicy(spec), random_left), (acting, remaining - random_left)):
            if frames <= 0:
                continue
            collector = make_collector(cfg, env, policy, frames, worker_envs)
            top = offset
            try:
                for data in collector:
                    ids = data["collector", "traj_ids"] + offset
                    data.set(("collector", "traj_ids"), ids)
                    top = max(top, int(ids.max()) + 1)
                    yield data
                    if worker_envs is not None:  # the workers act with the parameters of the updates just made
                        collector.update_policy_weights_()
            finally:  # also when the training loop stops first (collector.max_seconds)
                collector.shutdown()
            offset = top

    spec = env.full_action_spec["action"]
    fit_rbf = crail.has_rbf and cfg.agent.rbf_fit_frames > 0
    learning_starts = max(cfg.collector.init_random_frames, cfg.agent.rbf_fit_frames if fit_rbf else 0)
    learners = None  # learner.mode=async: the workers' handle, made when there is something to train
    if remaining > 0 and not out_of_time(cfg, counters):
        if cfg.learner.mode == "async":  # update_budget is then the cumulative ceiling of every module's update count
            learners = make_learners(cfg, crail, transitions, sequences, counters["frames"])
        update_budget = counters.get("update_budget", 0.0)
        t_last = time.perf_counter()
        with contextlib.closing(batches()) as stream, terminated_on_error(learners):
            for data in stream:
                frames = data.numel()
                if learners is None:
                    transitions.extend(data.reshape(-1))
                else:  # the versions of the modules that acted (-1: warm-up frames), stored with the frames
                    data.set(VERSION_KEY, learners.acting_versions(data.batch_size, acted=crail.mixture.weights_key in data.keys()))
                    learners.extend(data.reshape(-1))
                counters["frames"] += frames
                if change_at is not None and not counters["mass_changed"] and counters["frames"] >= change_at:
                    apply_mass_change()
                    logger.log_scalar("train/mass_scale", cfg.mass_change.scale, step=counters["frames"])
                # updates start after the random warm-up (as torchrl's recipes) and, with RBF modules, once
                # their bases are placed over the range observed so far
                if counters["frames"] >= learning_starts:
                    if fit_rbf and not counters.get("rbf_fitted"):
                        crail.fit_rbf_inputs(transitions.storage[: len(transitions)])
                        counters["rbf_fitted"] = True
                    # gradient updates: updates_per_frame per collected step, every module each time (Alg. 1 l.8-10)
                    update_budget += frames * cfg.collector.updates_per_frame
                logs: dict[str, list[float]] = {}
                while learners is None and update_budget >= 1:
                    update_budget -= 1
                    seq = sample_sequences(sequences) if crail.needs("sequences") else None
                    out = crail.update(transitions.sample() if crail.needs("transitions") else None, seq)
                    counters["updates"] += 1
                    for name, terms in out.items():
                        for k, v in terms.items():
                            if v.numel() == 1:
                                logs.setdefault(f"loss/{name}/{k}", []).append(v.item())
                if learners is not None:  # the learners train on their own clocks, each module to at most update_budget
                    # updates; they start once updates may begin and the storage holds every key the mixture writes
                    if not learners.started and counters["frames"] >= learning_starts and crail.mixture.weights_key in data.keys():
                        learners.start(update_budget)
                    learners.allow(update_budget)
                    for name, terms in learners.pull().items():  # the next batch acts with the latest published parameters
                        for k, v in terms.items():
                            logs.setdefault(f"loss/{name}/{k}", []).append(v)
                    counters["updates"] = math.floor(update_budget)
                counters["update_budget"] = update_budget
                step = counters["frames"]
                if learners is not None:
                    for name, version in learners.versions.items():
                        logger.log_scalar(f"learner/{name}/version", version, step=step)
                for k, v in logs.items():
                    logger.log_scalar(k, sum(v) / len(v), step=step)
                # the mixing weights alpha_i(x) and the V_i(x) of Eq. 2 behind them, as the mixture acted, mean
                # over the batch's states (none during the random warm-up)
                means = {prefix: data.get(key).reshape(-1, len(modules)).mean(0) for key, prefix in
                         ((crail.mixture.weights_key, "weights"), (crail.mixture.values_key, "mixing_value"))
                         if key in data.keys()}
                weights = means.get("weights")
                for prefix, mean in means.items():
                    for name, v in zip(modules, mean.tolist()):
                        logger.log_scalar(f"{prefix}/{name}", v, step=step)
                done = data["next", "done"].reshape(-1)
                for ret in data["next", "episode_reward"].reshape(-1)[done].tolist():
                    logger.log_scalar("train/episode_return", ret, step=step)
                now = time.perf_counter()  # collection, buffer and updates of this batch
                if cfg.collector.get("max_seconds") is not None:
                    counters["seconds"] = counters.get("seconds", 0.0) + (now - t_last)
                    logger.log_scalar("train/seconds", counters["seconds"], step=step)
                fps, t_last = frames / (now - t_last), now
                logger.log_scalar("train/fps", fps, step=step)
                calibrate_every = cfg.agent.calibrate.every_frames
                if (calibrate_every and learning_starts <= step < total
                        and step >= counters.get("next_calibration", calibrate_every)):  # none after the last batch
                    # b_i of Eq. 2: each module's measured optimism, set before the evaluation of the same step
                    calibration = calibrate_values(crail, eval_env, cfg.agent.calibrate.episodes,
                                                   cfg.eval.max_episode_steps, cfg.agent.gamma)
                    for name, terms in calibration.items():
                        for k, v in terms.items():
                            logger.log_scalar(f"calibration/{name}/{k}", v, step=step)
                    # the calibration's env steps inform the method: they are frames, on the same axis
                    spent = int(sum(terms["env_steps"] for terms in calibration.values()))
                    counters["frames"] += spent
                    counters["calibration_frames"] = counters.get("calibration_frames", 0) + spent
                    step = counters["frames"]
                    logger.log_scalar("train/calibration_frames", counters["calibration_frames"], step=step)
                    bar.update(spent)
                    counters["next_calibration"] = (step // calibrate_every + 1) * calibrate_every
                    t_last = time.perf_counter()  # calibration time is not training time
                if step >= counters["next_eval"] and cfg.eval.episodes > 0:
                    with learners_paused(learners):
                        latest_eval, calibration = evaluate_all(crail, eval_env, cfg, videos, step)
                    log_evaluation(logger, latest_eval, calibration, step)
                    # evaluations at multiples of eval.every_frames (and at the first batch)
                    counters["next_eval"] = (step // cfg.eval.every_frames + 1) * cfg.eval.every_frames
                    counters["last_eval"] = step
                    t_last = time.perf_counter()  # evaluation time is not training time
                if step >= counters["next_checkpoint"]:
                    counters["next_checkpoint"] = step + cfg.checkpoint.every_frames
                    with learners_paused(learners):
                        save_checkpoint(run_dir, crail, transitions, counters, latest_eval, learners)
                    t_last = time.perf_counter()
                bar.update(frames)
                bar.set_postfix_str(_postfix(fps, latest_eval, modules, weights))
                if out_of_time(cfg, counters):  # collector.max_seconds: the final evaluation and checkpoint follow
                    break
                if counters["frames"] >= total:  # calibration frames count towards collector.total_frames
                    break
    bar.close()
    if learners is not None:
        learners.close()  # the workers' final states (parameters, optimisers, update counts) into crail
    # the final evaluation, once: a rerun of a finished run finds it done in the checkpoint's counters
    if cfg.eval.episodes > 0 and counters.get("last_eval") != counters["frames"]:
        latest_eval, calibration = evaluate_all(crail, eval_env, cfg, videos, counters["frames"])
        log_evaluation(logger, latest_eval, calibration, counters["frames"])
        counters["last_eval"] = counters["frames"]
    save_checkpoint(run_dir, crail, transitions, counters, latest_eval)
    weights = final_weights(crail, transitions)
    print_table(latest_eval, weights, modules, {n: m.num_updates for n, m in crail.modules.items()})
    baselines = {}
    if cfg.eval.episodes > 0:  # beside the table and in the figures, once per run folder
        baselines = run_baselines(run_dir, eval_env, cfg)
        print("baselines: " + ", ".join(f"{k} {v:.1f}" for k, v in baselines.items()))
    idle = [n for n, m in crail.modules.items() if m.data == "sequences" and m.num_updates == 0]
    if idle and counters["updates"] > 0:
        if cfg.agent.sequence_sampler == "window":
            why = (f"the window sampler needs agent.seq_len={cfg.agent.seq_len} stored steps and the run stored "
                   f"{len(transitions)}. Collect more frames or lower agent.seq_len.")
        else:
            why = (f"they train on sequences of agent.seq_len={cfg.agent.seq_len} steps of one trajectory, and no "
                   f"stored trajectory is that long yet (episodes end earlier on this task). Use "
                   f"agent.sequence_sampler=window (episodes shorter than T count, the rest masked) or a lower "
                   f"agent.seq_len; see docs/results.md.")
        warnings.warn(f"modules {idle} were never updated: {why}", UserWarning, stacklevel=2)
    figures = make_figures(run_dir)
    written = [] if videos is None else [str(p) for p in videos.written]
    if videos is not None:
        videos.close()
    logger.close()
    return {"eval": latest_eval, "weights": weights, "frames": counters["frames"], "figures": figures,
            "baselines": baselines, "videos": written}


def _postfix(fps, latest_eval, modules, weights) -> str:
    ev = f"eval mix {latest_eval['mixture']:.1f} " if latest_eval else ""
    ws = "random warm-up" if weights is None else " ".join(f"{n}:{w:.2f}" for n, w in zip(modules, weights.tolist()))
    return f"{fps:.0f} fps {ev}| {ws}"


@torch.no_grad()
def final_weights(crail: CRAIL, transitions) -> dict[str, float]:
    """The mean mixing weight of every module over one batch of replay states (nothing for an empty buffer)."""
    if len(transitions) == 0:
        return {}
    sample = transitions.sample()
    weights = crail.mixture.log_weights(sample).exp().mean(0)
    return dict(zip(crail.modules, weights.tolist()))


def print_table(evals: dict, weights: dict, modules: list[str], updates: dict | None = None) -> None:
    updates = updates or {}
    stochastic = any(f"{name}/stochastic" in evals for name in modules)  # eval.stochastic_modules
    column = f"{'stochastic':>14}" if stochastic else ""
    print(f"\n{'module':<22}{'eval return':>14}{column}{'mixing weight':>16}{'updates':>10}")
    labels = {"mixture": "mixture (greedy)", "mixture_stochastic": "mixture (stochastic)"}
    for name in modules + ["mixture", "mixture_stochastic"]:
        ret = f"{evals[name]:.1f}" if name in evals else "-"
        alone = evals.get(f"{name}/stochastic")
        column = f"{alone:>14.1f}" if alone is not None else (f"{'-':>14}" if stochastic else "")
        w = f"{weights[name]:.3f}" if name in weights else ("1.000" if name in labels else "-")
        print(f"{labels.get(name, name):<22}{ret:>14}{column}{w:>16}{updates.get(name, '-'):>10}")


def make_figures(run_dir: Path) -> list[str]:
    """PNG figures of this run, by recipes/plot.py."""
    spec = importlib.util.spec_from_file_location("crail_plot", Path(__file__).with_name("plot.py"))
    plot = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(plot)
    try:
        return [str(p) for p in plot.plot_runs([run_dir], run_dir / "figures")]
    except plot.NoDataError as err:  # e.g. eval.episodes=0 and no weights yet: nothing to draw
        print(f"no figures: {err}")
        return []


@hydra.main(config_path="config", config_name="config", version_base="1.3")  # hydra.callbacks: Preflight
def main(cfg: DictConfig) -> None:
    if HydraConfig.get().mode == RunMode.MULTIRUN:  # each run of a sweep in its own folder, resumed on rerun
        with open_dict(cfg):
            cfg.run_dir = job_run_dir()
    run(cfg)


if __name__ == "__main__":
    main()
