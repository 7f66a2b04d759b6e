"""Evaluations: every module alone and the mixture, greedy and stochastic; the baselines; the videos.

:func:`evaluate_all` is what a run logs every ``eval.every_frames`` frames (``eval/<policy>/return``,
:func:`log_evaluation`), :func:`run_baselines` what it writes once at its end (``baselines.json``), and
:class:`EvalVideos` the videos of ``eval.video=true``.
"""
from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Any, Callable

import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, SerialEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from crail_torchrl.learner import CRAIL, returns_to_go
from crail_torchrl.modules import FixedPolicy, UniformRandomPolicy
from crail_torchrl.record import MujocoRenderer, NoGLBackendError, annotate_modules, record_episode, video_fps, write_video
from crail_torchrl.recipe.logs import (
    BASELINE_EPISODES, BASELINES, BASELINES_JSON, MIXTURE, MIXTURE_STOCHASTIC, VIDEOS, RunLogger, eval_key,
)

__all__ = [
    "EpisodeBatch", "EvalVideos", "episode_seeds", "eval_rollouts", "eval_seeds", "evaluate", "evaluate_all",
    "evaluate_baselines", "final_weights", "log_evaluation", "make_episode_batch", "make_eval_videos", "mean_return",
    "run_baselines", "value_calibration",
]


# ----------------------------------------------------------------------------- episodes
class _LastBuilt:
    """An env maker that keeps the env it built last: torchrl's ``SerialEnv`` builds one env to read the specs
    (and closes it) and then the one it steps, which is the one kept."""

    def __init__(self, make: Callable[[], EnvBase]) -> None:
        self.make = make
        self.env: EnvBase | None = None

    def __call__(self) -> EnvBase:
        self.env = self.make()
        return self.env


class EpisodeBatch:
    """The evaluation episodes of one set of initial states, run side by side: ``len(seeds)`` copies of the
    evaluation env in a torchrl ``SerialEnv``, each policy called once per step for all of them.

    Episode ``k`` starts after copy ``k``'s ``set_seed(seeds[k])``, as :func:`eval_rollouts` starts its episode
    ``k`` on one env, so both give every policy the same initial states. Greedy returns agree with the one-env
    episodes up to float rounding (a network's batched matrix product rounds differently from its one-row
    product, and a chaotic gait can carry such a rounding far); stochastic ones draw their noise in another
    order. A copy whose episode ends stops being stepped (torchrl's partial steps) until all have ended.

    Args:
        make (callable): builds one evaluation env (the run's, with its transforms).
        seeds (list of int): one seed per episode (:func:`episode_seeds`).
    """

    def __init__(self, make: Callable[[], EnvBase], seeds: list[int]) -> None:
        if not seeds:
            raise ValueError("an EpisodeBatch runs at least one episode; got no seeds.")
        self.seeds = list(seeds)
        self._makers = [_LastBuilt(make) for _ in self.seeds]
        self.env = SerialEnv(len(self.seeds), self._makers)
        self.env.start()

    @property
    def envs(self) -> list[EnvBase]:
        """The copies, in episode order (for changes that must reach every one, as a body's mass)."""
        return [m.env for m in self._makers if m.env is not None]

    def rollouts(self, policy: Any, max_steps: int,
                 exploration: ExplorationType = ExplorationType.DETERMINISTIC) -> list[TensorDictBase]:
        """One episode per seed, each cut at its end: what ``eval_rollouts(policy, env, len(seeds), max_steps,
        exploration, seeds=seeds)`` returns."""
        for env, seed in zip(self.envs, self.seeds):
            env.set_seed(seed)
        with set_exploration_type(exploration):
            out = self.env.rollout(max_steps, policy, break_when_any_done=False, break_when_all_done=True)
        done = out.get(("next", "done")).reshape(out.shape)  # [episodes, steps]; steps after an end repeat it
        ends = torch.where(done.any(-1), done.long().argmax(-1) + 1, out.shape[1])  # the first end, or the last step
        return [out[k, : int(ends[k])] for k in range(len(self.seeds))]

    def close(self) -> None:
        self.env.close(raise_if_closed=False)


@torch.no_grad()
def eval_rollouts(policy: Any, env: Any, episodes: int, max_steps: int,
                  exploration: ExplorationType = ExplorationType.DETERMINISTIC, record: Any = None,
                  seeds: list[int] | None = None, batch: EpisodeBatch | None = None) -> list[TensorDictBase]:
    """``episodes`` episodes of ``policy``, greedy by default. ``record(policy, exploration)``, if given,
    runs the first episode instead (rendering it) and returns its rollout. ``seeds``: episode i starts
    after ``env.set_seed(seeds[i])``, so that every policy given the same seeds starts from the same states.
    ``batch``: an :class:`EpisodeBatch` of these seeds, which runs the episodes side by side instead (not when
    recording)."""
    if batch is not None and record is None and seeds is not None:
        if list(seeds) != batch.seeds:
            raise ValueError(f"the EpisodeBatch runs the episodes of seeds {batch.seeds}; asked for {list(seeds)}.")
        return batch.rollouts(policy, max_steps, exploration)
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


def evaluate(policy: Any, env: Any, episodes: int, max_steps: int,
             exploration: ExplorationType = ExplorationType.DETERMINISTIC, record: Any = None,
             seeds: list[int] | None = None, batch: EpisodeBatch | None = None) -> float:
    """Mean return of ``policy`` over ``episodes`` episodes (paper: 10 per module), greedy by default."""
    return mean_return(eval_rollouts(policy, env, episodes, max_steps, exploration, record, seeds, batch))


def eval_seeds(cfg: DictConfig, episodes: int) -> list[int] | None:
    """The evaluation env's seed for each episode with ``eval.same_initial_states`` (every policy of every
    evaluation then starts its episode i from the same state), else ``None`` (the env's own sequence)."""
    if not cfg.eval.get("same_initial_states", False):
        return None
    return episode_seeds(cfg.seed, episodes)


def make_episode_batch(cfg: DictConfig, make: Callable[[], EnvBase]) -> EpisodeBatch | None:
    """The run's :class:`EpisodeBatch` (``make`` builds one evaluation env) with ``eval.batched`` and
    ``eval.same_initial_states`` and more than one episode, else ``None`` (the episodes run one after another on
    the evaluation env: without common initial states, episode k starts where the env's own sequence is)."""
    seeds = eval_seeds(cfg, cfg.eval.episodes)
    if not cfg.eval.get("batched", False) or seeds is None or len(seeds) < 2:
        return None
    return EpisodeBatch(make, seeds)


def episode_seeds(seed: int, episodes: int) -> list[int]:
    """The evaluation env's seed for episode k of a run of ``seed``: the initial states that every policy of
    that run's evaluations starts from (and any outside policy scored like them, as ``bench/`` does)."""
    return [10_000 * (seed + 1) + 7 * k for k in range(episodes)]


# ----------------------------------------------------------------------------- the run's evaluation
def value_calibration(crail: CRAIL, rollouts: dict[str, list[TensorDictBase]], gamma: float) -> dict[str, dict]:
    """For every module: the mean over its evaluation episodes of its own mixing value V_i(x_0) at the first
    state (what Eq. 2 compares) and of the discounted return G_0 it then collected. A V_i far above G_0 is
    an optimistic value, which draws the mixing weight onto module i. A fixed controller whose V the learner
    leaves untrained (``fixed_values="skip"``) has no ``"value"``. With an arbiter: its score of the module's
    action at x_0 (``"arbiter_value"``), and where its discount is not ``gamma``, the G_0 at its discount
    that the score estimates (``"arbiter_discounted_return"``)."""
    scorer = crail.mixture.scorer
    out = {}
    for i, (name, episodes) in enumerate(rollouts.items()):
        if not episodes:
            continue
        first = torch.stack([td[0] for td in episodes])
        out[name] = {"discounted_return": mean_first_return(episodes, gamma)}
        if crail.trains(crail.modules[name]):
            out[name]["value"] = crail.mixture.state_values(first)[..., i].mean().item()
        if scorer is not None:
            out[name]["arbiter_value"] = scorer.module_values(first)[..., i].mean().item()
            if scorer.gamma != gamma:
                out[name]["arbiter_discounted_return"] = mean_first_return(episodes, scorer.gamma)
    return out


def mean_first_return(episodes: list[TensorDictBase], gamma: float) -> float:
    """The mean over ``episodes`` of G_0 = sum_t gamma^t r_t."""
    return sum(returns_to_go(td["next", "reward"], gamma)[0].item() for td in episodes) / len(episodes)


def evaluate_all(crail: CRAIL, env: Any, cfg: DictConfig, videos: EvalVideos | None = None,
                 step: int = 0, batch: EpisodeBatch | None = None) -> tuple[dict[str, float], dict[str, dict]]:
    """The mean returns of every module alone (greedy), the mixture greedy (``mixture``: the top-weighted
    module's mean action) and the mixture stochastic (``mixture_stochastic``: pi_bar itself), and every
    module's ``value_calibration``. With ``eval.stochastic_modules``, also every module alone acting with
    its stochastic policy (``<module>/stochastic``), the policy that pi_bar samples. With ``videos``, the
    first episode of the mixture (and of every module, ``eval.video_modules``) is recorded. With ``batch``
    (:func:`make_episode_batch`), every policy's episodes run side by side."""
    n, steps = cfg.eval.episodes, cfg.eval.max_episode_steps
    single = len(crail.modules) == 1  # one module: the greedy mixture is that module, evaluated here

    def record(name: str) -> Any:
        if videos is None or not videos.wants(name, single):
            return None
        return functools.partial(videos.record, name, step, MIXTURE if single else name)
    seeds = eval_seeds(cfg, n)  # eval.same_initial_states: every policy below starts from the same states
    episodes = {name: eval_rollouts(m.actor, env, n, steps, record=record(name), seeds=seeds, batch=batch)
                for name, m in crail.modules.items()}
    out = {name: mean_return(eps) for name, eps in episodes.items()}
    out[MIXTURE] = (next(iter(out.values())) if single
                    else evaluate(crail.mixture, env, n, steps, record=record(MIXTURE), seeds=seeds, batch=batch))
    out[MIXTURE_STOCHASTIC] = evaluate(crail.mixture, env, n, steps, ExplorationType.RANDOM, seeds=seeds, batch=batch)
    if cfg.eval.stochastic_modules:
        for name, m in crail.modules.items():
            out[f"{name}/stochastic"] = evaluate(m.actor, env, n, steps, ExplorationType.RANDOM, seeds=seeds,
                                                 batch=batch)
    return out, value_calibration(crail, episodes, cfg.agent.gamma)


def log_evaluation(logger: RunLogger, returns: dict[str, float], calibration: dict[str, dict], step: int) -> None:
    """``eval/<policy>/return`` for every policy (``eval/<module>/return_stochastic`` for a module's
    stochastic policy), ``eval/<module>/value`` and ``eval/<module>/discounted_return`` (with an arbiter,
    ``eval/<module>/arbiter_value``, and ``eval/<module>/arbiter_discounted_return`` at its own discount)."""
    for name, ret in returns.items():
        policy, _, kind = name.partition("/")
        logger.log_scalar(eval_key(policy, f"return_{kind}") if kind else eval_key(name), ret, step=step)
    for name, terms in calibration.items():
        for k, v in terms.items():
            logger.log_scalar(eval_key(name, k), v, step=step)


@torch.no_grad()
def final_weights(crail: CRAIL, transitions: Any) -> dict[str, float]:
    """The mean mixing weight of every module over one batch of replay states (nothing for an empty buffer)."""
    if len(transitions) == 0:
        return {}
    sample = transitions.sample()
    weights = crail.mixture.log_weights(sample).exp().mean(0)
    return dict(zip(crail.modules, weights.tolist()))


# ----------------------------------------------------------------------------- baselines
def evaluate_baselines(env: Any, cfg: DictConfig) -> dict[str, float]:
    """What doing nothing and acting at random score on the evaluation env: the zero action
    (greedy), and uniform random actions, over ``eval.episodes`` episodes (at least 3)."""
    spec = env.full_action_spec["action"]
    zero = FixedPolicy(lambda obs: torch.zeros(*obs.shape[:-1], spec.shape[-1], dtype=obs.dtype), spec)
    n, steps = max(cfg.eval.episodes, 3), cfg.eval.max_episode_steps
    seeds = eval_seeds(cfg, n)
    return {BASELINES[0]: evaluate(zero, env, n, steps, seeds=seeds),
            BASELINES[1]: evaluate(UniformRandomPolicy(spec), env, n, steps, ExplorationType.RANDOM, seeds=seeds)}


def run_baselines(run_dir: Path, env: Any, cfg: DictConfig) -> dict[str, float]:
    """The run's ``baselines.json``: read if an earlier end of the same run wrote it over as many episodes
    (a rerun of a finished run, whose evaluation env has seen other episodes, would score other ones), else
    evaluated and written with the number of episodes it scored."""
    path = run_dir / BASELINES_JSON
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


# ----------------------------------------------------------------------------- videos
class EvalVideos:
    """Videos of evaluation episodes (``eval.video``): the greedy mixture's first episode, and with
    ``eval.video_modules`` every module's, rendered at a fixed size every ``eval.video_frame_skip`` steps,
    annotated with the module acting at each step, written to ``run_dir/videos/<policy>_<frame>.mp4``
    and sent to the logger (``eval/<policy>/video``)."""

    def __init__(self, cfg: DictConfig, env: Any, run_dir: Path, logger: RunLogger, modules: list[str]) -> None:
        self.cfg, self.env, self.logger, self.modules = cfg.eval, env, logger, modules
        self.folder = run_dir / VIDEOS
        self.renderer = MujocoRenderer(env, cfg.eval.video_width, cfg.eval.video_height)  # NoGLBackendError
        self.fps = video_fps(env, cfg.eval.video_frame_skip, cfg.eval.video_fps)
        self.written: list[Path] = []

    def wants(self, name: str, single: bool) -> bool:
        return self.cfg.video_modules or name == MIXTURE or single

    def record(self, name: str, step: int, label: str, policy: Any, exploration: ExplorationType) -> TensorDictBase:
        """One evaluation episode of ``policy``, rendered; returns its rollout."""
        episode = record_episode(self.env, policy, self.cfg.max_episode_steps, self.renderer,
                                 self.cfg.video_frame_skip, exploration)
        td = episode.rollout
        if label == MIXTURE and "mixture_component" in td.keys():
            acting, title = td["mixture_component"], "mixture (greedy)"
        else:  # a module alone: its own colour
            acting, title = [self.modules.index(name)] * td.shape[0], name
        frames = annotate_modules(episode.frames, episode.steps, self.modules, acting,
                                  title=f"{title}, frame {step}: return {episode.episode_return:.0f}")
        path = write_video(self.folder / f"{label}_{step}.mp4", frames, self.fps)
        self.written.append(path)
        self.logger.log_video(eval_key(label, "video"), path, step, frames, self.fps)
        return td

    def close(self) -> None:
        self.renderer.close()


def make_eval_videos(cfg: DictConfig, env: Any, run_dir: Path, logger: RunLogger, modules: list[str]) -> EvalVideos | None:
    """``EvalVideos`` when ``eval.video`` is on and rendering works here; otherwise ``None``, saying why."""
    if not cfg.eval.video or cfg.eval.episodes == 0:
        return None
    try:
        return EvalVideos(cfg, env, run_dir, logger, modules)
    except NoGLBackendError as err:
        print(f"eval.video=true, but no video can be rendered here: {err} The run goes on without videos.", flush=True)
        return None
