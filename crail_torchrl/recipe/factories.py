"""One small factory per piece of a run: envs, fixed controllers, the learner, the replay buffer, collectors.

:func:`build` puts them together as a run starts (or as :func:`~crail_torchrl.recipe.run_dir.load_run`
restores one); the training loop makes its collectors with :func:`make_collector` and, with
``learner.mode=async``, its learners with :func:`make_learners`.
"""
from __future__ import annotations

import functools
import math
from typing import Any, cast

import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import ExplorationType

from crail_torchrl.envs import make_env, resolve_task
from crail_torchrl.learner import CRAIL, make_replay_buffers, make_window_buffer
from crail_torchrl.learner.async_learners import AsyncLearners
from crail_torchrl.modules import UniformRandomPolicy
from crail_torchrl.modules.cpg_params import cpg_policy_from_params, env_control_dt, halfcheetah_cpg
from crail_torchrl.ray_local import init_ray
from crail_torchrl.recipe.config import episode_steps, learner_groups, module_approximators, learner_placement

__all__ = [
    "build", "env_makers", "make_collect_env", "make_collector", "make_eval_env", "make_fixed_controllers", "make_learners",
    "replay_factory", "set_torch_options", "storage_layout", "window_buffer",
]


# ----------------------------------------------------------------------------- process
def set_torch_options(cfg: DictConfig) -> None:
    """The process-wide torch settings of a run: ``threads`` intra-op threads, and denormals flushed to 0."""
    torch.set_num_threads(cfg.threads)
    # Tiny importance weights make tiny gradients; denormal floats slow CPU
    # matmuls several-fold (REINFORCE x NN: 53 -> 17 ms an update, docs/results.md).
    torch.set_flush_denormal(True)


# ----------------------------------------------------------------------------- modules
def make_fixed_controllers(cfg: DictConfig, env: Any) -> dict:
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


def make_crail(cfg: DictConfig, env: Any) -> CRAIL:
    """The learner: the experiment's modules and fixed controllers, mixed (Eq. 1-2)."""
    exp, agent = cfg.experiment, cfg.agent
    return CRAIL.build(
        list(exp.modules), env.observation_spec["observation"].shape[-1], env.full_action_spec["action"],
        fixed=make_fixed_controllers(cfg, env),
        beta=agent.beta, bc_coef=exp.bc_coef, mode=exp.mode, hold_steps=agent.hold_steps, gamma=agent.gamma, tau=agent.tau,
        seq_len=agent.seq_len, exploration_scale=agent.exploration_scale,
        lr={str(key).replace("_", "-"): value for key, value in agent.lr.items()},
        sac_kwargs={"num_qvalue_nets": agent.num_qvalue_nets, "bc_relative": agent.bc_relative},
        sac2_kwargs={"bc_relative": agent.bc_relative}, mixing_value=agent.mixing_value,
        mixing_source=agent.mixing_source, arbiter_kwargs=cast(dict, OmegaConf.to_container(agent.arbiter)),
        reinforce_kwargs={"weighting": exp.weighting, "truncation": agent.truncation, "value_loss": exp.value_loss},
        max_grad_norm=({str(key).replace("_", "-"): value for key, value in agent.max_grad_norm.items()}
                       if isinstance(agent.max_grad_norm, DictConfig) else agent.max_grad_norm),
        compile=cfg.compile, device=cfg.device, bc_states=agent.bc_states,
        module_options=initial_module_options(cfg), fixed_values=agent.get("fixed_values", "train"),
    )


def initial_module_options(cfg: DictConfig) -> dict:
    """``agent.module_options`` of the modules the run starts with (a queued module's apply when it is added)."""
    options = cast(dict, OmegaConf.to_container(cfg.agent.module_options)) if cfg.agent.get("module_options") else {}
    names = set(module_approximators(cfg))
    return {name: dict(o) for name, o in options.items() if name in names}


# ----------------------------------------------------------------------------- envs
def make_collect_env(cfg: DictConfig, env: Any, max_episode_steps: int | None, primer: Any = None) -> Any:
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


def env_makers(cfg: DictConfig, count: int, max_episode_steps: int | None, primer: Any = None) -> list:
    """``count`` picklable env makers, env ``i`` seeded ``seed + 10007 * i``, each with its own copy of ``primer``."""
    return [functools.partial(make_env, cfg.env.task, cfg.env.backend, cfg.seed + 10007 * i,
                              max_episode_steps=max_episode_steps, transform=None if primer is None else primer.clone())
            for i in range(count)]


# ----------------------------------------------------------------------------- everything a run starts with
def make_eval_env(cfg: DictConfig, primer: Any = None) -> Any:
    """The run's evaluation env (seeded ``seed + 1000``, episodes of ``eval.max_episode_steps``), with its own copy
    of the mixture's ``primer`` (``crail.mixture.make_tensordict_primer()``); each call builds a new one."""
    env = make_env(cfg.env.task, cfg.env.backend, seed=cfg.seed + 1000, max_episode_steps=cfg.eval.max_episode_steps)
    if primer is not None:
        env.append_transform(primer.clone())
    return env


def build(cfg: DictConfig) -> tuple[Any, Any, CRAIL, Any, Any]:
    """The envs, the learner and the two views of the replay buffer: ``(env, eval_env, crail, transitions, sequences)``."""
    steps = episode_steps(cfg)  # Alg. 2 (episodic) runs episodes of T steps; stepwise runs keep the task's own limit
    env = make_env(cfg.env.task, cfg.env.backend, seed=cfg.seed, max_episode_steps=steps)
    crail = make_crail(cfg, env)
    primer = crail.mixture.make_tensordict_primer()
    eval_env = make_eval_env(cfg, primer)
    if primer is not None:
        env.append_transform(primer)
    env = make_collect_env(cfg, env, steps, primer)
    transitions, sequences = replay_factory(cfg, crail)()
    return env, eval_env, crail, transitions, sequences


# ----------------------------------------------------------------------------- data
def storage_layout(cfg: DictConfig, crail: CRAIL) -> tuple[int, int]:
    """``(num_envs, steps_per_env)`` of the stored batches, as the window samplers read them: with several envs
    or workers each collector batch [envs, steps] is stored env after env, and a window follows one env (only
    windowed views need it: ``(1, frames_per_batch)`` when ``crail`` trains on none)."""
    windowed = crail.needs("sequences") or crail.needs("windows")
    num_envs = cfg.collector.get("num_envs", 1) * cfg.collector.get("workers", 1) if windowed else 1
    return num_envs, cfg.collector.frames_per_batch // num_envs


def replay_factory(cfg: DictConfig, crail: CRAIL) -> functools.partial:
    """Builds the two views of the replay storage (``make_replay_buffers``): the run's, and a Ray replay host's.
    The sequences of ``crail``'s sequence modules follow one env (``storage_layout``)."""
    agent = cfg.agent
    num_envs, steps_per_env = storage_layout(cfg, crail)
    return functools.partial(
        make_replay_buffers, cfg.buffer.capacity, cfg.buffer.batch_size, agent.num_sequences, agent.seq_len,
        sequence_sampler=agent.sequence_sampler, device=cfg.device, num_envs=num_envs, steps_per_env=steps_per_env,
    )


def window_buffer(cfg: DictConfig, crail: CRAIL, transitions: Any) -> Any:
    """The arbiter's n-step windows over ``transitions``' storage (``make_window_buffer``: ``buffer.batch_size``
    windows of ``agent.arbiter.n_steps`` steps, from the last ``agent.arbiter.recent_frames`` stored steps when
    that is > 0), or ``None`` when ``crail`` trains on none."""
    if not crail.needs("windows"):
        return None
    num_envs, steps_per_env = storage_layout(cfg, crail)
    return make_window_buffer(transitions, crail.arbiter_window, cfg.buffer.batch_size, num_envs=num_envs,
                              steps_per_env=steps_per_env, recent=crail.arbiter_recent)


def make_collector(cfg: DictConfig, env: Any, policy: Any, frames: int, worker_envs: list | None = None) -> Any:
    """torchrl's ``Collector`` over ``env``, or with ``worker_envs`` a ``MultiSyncCollector`` that steps each of them
    in its own process and stacks their steps, ``[workers, frames_per_batch / workers]``: every batch holds the
    same number of steps of every worker, the layout the window sampler follows. Envs on the CPU; the policy, the
    data it stores and the updates on ``cfg.device``. Under ``agent.schedule`` the set of modules, and with it the
    size of the mixture's per-module outputs, changes between batches: each batch is then stacked afresh
    (``use_buffers=False``) instead of into buffers preallocated at the first batch's shapes."""
    schedule = cfg.agent.get("schedule")
    changing = schedule is not None and schedule.retire_below > 0
    kwargs = dict(frames_per_batch=min(cfg.collector.frames_per_batch, frames), total_frames=frames,
                  exploration_type=ExplorationType.RANDOM, env_device="cpu", policy_device=cfg.device,
                  storing_device=cfg.device, trust_policy=isinstance(policy, UniformRandomPolicy),  # no parameters
                  **({"use_buffers": False} if changing else {}))
    if worker_envs is None:
        return Collector(env, policy, **kwargs)
    return MultiSyncCollector(worker_envs, policy, cat_results="stack", **kwargs)


# ----------------------------------------------------------------------------- asynchronous learners
def make_learners(cfg: DictConfig, crail: CRAIL, transitions: Any, sequences: Any, frames: int) -> AsyncLearners:
    """``learner.mode=async``: the module learners on ``learner.backend`` (started when updates begin).
    With ``learner.backend=ray``: on the Ray instance this process is connected to, else on a new one
    started with the non-null ``learner.ray_init`` arguments; ``learner.placement`` chooses each group's node."""
    make_replay = None
    if cfg.learner.backend == "ray":
        init_ray(OmegaConf.to_container(cfg.learner.ray_init, resolve=True))  # type: ignore[arg-type]
        make_replay = replay_factory(cfg, crail)
    # a resumed run seeds its workers afresh: their replay samples do not repeat the first start's
    return AsyncLearners(crail, transitions, sequences, groups=learner_groups(cfg), sync_every=cfg.learner.sync_every,
                         backend=cfg.learner.backend, make_replay=make_replay, placement=learner_placement(cfg),
                         threads=cfg.threads, seed=cfg.seed * 1_000_003 + frames, max_lag=cfg.learner.get("max_lag"))
