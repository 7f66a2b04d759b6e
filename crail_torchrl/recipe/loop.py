"""The training loop of one run: collect, update, log, evaluate and checkpoint, finish.

:func:`run` checks the configuration and holds the run folder; :class:`Training` starts the run (or
resumes it from its checkpoint) and :meth:`Training.train` reads top to bottom::

    for data in collect():        # the warm-up's uniform random frames, then the mixture's (Alg. 1 or 2)
        store(data)               # into the replay buffer, and the mass change of section 4.2
        update(data)              # updates_per_frame gradient updates of every module (or the async learners')
        log(data)                 # losses, mixing weights and values, episode returns, fps
        change_modules()          # agent.schedule: retire a module of low weight, add the next queued one
        calibrate()               # agent.calibrate: each module's offset b_i of Eq. 2
        evaluate_and_checkpoint()
    finish()                      # the final evaluation and checkpoint, the table, the baselines, the figures
"""
from __future__ import annotations

import contextlib
import functools
import math
import time
import warnings
from collections.abc import Generator, Iterator
from pathlib import Path
from typing import Any

import torch
import tqdm
from omegaconf import DictConfig
from tensordict import TensorDictBase

from crail_torchrl.envs import scale_body_mass
from crail_torchrl.learner import calibrate_values, module_name
from crail_torchrl.learner.async_learners import VERSION_KEY, AsyncLearners
from crail_torchrl.learner.checkpoint import checkpoint_info, find_checkpoint, recover_checkpoint
from crail_torchrl.learner.run_lock import hold_run_folder
from crail_torchrl.modules import UniformRandomPolicy
from crail_torchrl.recipe.config import episode_steps, make_schedule, mass_change_frame, out_of_time
from crail_torchrl.recipe.evaluation import (
    evaluate_all, final_weights, log_evaluation, make_episode_batch, make_eval_videos, run_baselines,
)
from crail_torchrl.recipe.factories import (
    build, env_makers, make_collector, make_eval_env, make_learners, set_torch_options, window_buffer,
)
from crail_torchrl.recipe.logs import (
    CALIBRATION_FRAMES, CHECKPOINT, EPISODE_RETURN, FIGURES, FPS, LOGS, MASS_SCALE, MIXTURE, MIXTURE_STOCHASTIC, SECONDS,
    RunLogger, calibration_key, learner_version_key, log_module_change, loss_key, mixing_value_key, scalars_dir,
    truncate_module_changes, weights_key,
)
from crail_torchrl.recipe.run_dir import (
    check_run_matches, preflight, restore_checkpoint, save_checkpoint, truncate_csv_logs, write_run_files,
)

__all__ = ["Training", "learners_paused", "make_figures", "print_table", "run", "terminated_on_error"]


def run(cfg: DictConfig) -> dict:
    """Trains, evaluates, logs and checkpoints one run; returns the final evaluation. One process at a time
    trains in a run folder: a second one gets a ``RunFolderInUse`` error before it writes anything."""
    allowed = preflight(cfg)  # before anything is written
    with hold_run_folder(cfg.run_dir):
        training = Training(cfg, allowed)
        training.train()
        return training.finish()


class Training:
    """One run from its start (or its checkpoint) to its end; the steps of :meth:`train` share its state."""

    def __init__(self, cfg: DictConfig, allowed: dict) -> None:
        self.cfg, self.run_dir = cfg, Path(cfg.run_dir)
        found = self._announce(allowed)
        set_torch_options(cfg)
        torch.manual_seed(cfg.seed)
        warnings.filterwarnings("ignore", category=DeprecationWarning, module="torchrl|tensordict")  # theirs, not ours
        self.env, self.eval_env, self.crail, self.transitions, self.sequences = build(cfg)
        self.windows = window_buffer(cfg, self.crail, self.transitions)  # the arbiter's n-step windows, or None
        # eval.batched: the evaluation episodes of one policy side by side, from the same initial states
        self.eval_batch = make_episode_batch(cfg, functools.partial(make_eval_env, cfg, self.crail.mixture.make_tensordict_primer()))
        self.modules = list(self.crail.modules)
        meta = {"label": cfg.experiment.name, "experiment": cfg.experiment.name, "task": cfg.env.task,
                "task_id": self.env.task_id, "backend": cfg.env.backend, "seed": cfg.seed, "modules": self.modules}
        check_run_matches(self.run_dir, meta)
        self.counters: dict[str, Any] = {"frames": 0, "updates": 0, "next_eval": 0,
                                         "next_checkpoint": cfg.checkpoint.every_frames, "mass_changed": False}
        self.latest_eval: dict[str, float] = {}
        self.traj_offset = 0
        self.schedule = make_schedule(cfg)  # agent.schedule: the set of modules may change (None: fixed)
        if found is not None:
            self._restore()
        # rows past the checkpoint's frame (all of them without a checkpoint) came from an interrupted run
        truncate_csv_logs(scalars_dir(self.run_dir), self.counters["frames"])
        truncate_module_changes(self.run_dir, self.counters["frames"])
        write_run_files(self.run_dir, cfg, meta)
        self.logger = RunLogger(cfg.logger.backend, self.run_dir)
        self.videos = make_eval_videos(cfg, self.eval_env, self.run_dir, self.logger, self.modules)
        self.change_at = mass_change_frame(cfg)
        if self.counters["mass_changed"]:
            self.apply_mass_change()
        self.total = cfg.collector.total_frames
        self.remaining = self.total - self.counters["frames"]
        self.bar = tqdm.tqdm(total=self.total, initial=self.counters["frames"], disable=not cfg.logger.progress,
                             unit="frame", dynamic_ncols=True)
        self.random_left = max(0, min(cfg.collector.init_random_frames - self.counters["frames"], self.remaining))
        workers = cfg.collector.get("workers", 1)
        self.worker_envs = (None if workers == 1 else
                            env_makers(cfg, workers, episode_steps(cfg), self.crail.mixture.make_tensordict_primer()))
        self.fit_rbf = self.crail.has_rbf and cfg.agent.rbf_fit_frames > 0
        self.learning_starts = max(cfg.collector.init_random_frames, cfg.agent.rbf_fit_frames if self.fit_rbf else 0)
        self.learners: AsyncLearners | None = None  # learner.mode=async: the workers' handle, made when needed
        self.update_budget = 0.0
        self.t_last = 0.0
        self.weights: torch.Tensor | None = None  # the last batch's mean mixing weights
        self.fps = 0.0

    # ------------------------------------------------------------------------- start
    def _announce(self, allowed: dict) -> Any:
        """The first lines of a resumed run; returns the checkpoint folder found, if any."""
        found, why = find_checkpoint(self.run_dir / CHECKPOINT)
        if found is not None:
            frame = checkpoint_info(found).get("frames", "?")
            print(f"resuming {self.run_dir} from frame {frame}: checkpoint {found} ({why})", flush=True)
            for key, (a, b) in allowed.items():
                print(f"  resumed with {key}: {a!r} -> {b!r}", flush=True)
        elif (self.run_dir / LOGS).exists():
            print(f"{self.run_dir} holds no checkpoint: starting at frame 0, its log rows are rewritten", flush=True)
        return found

    def _restore(self) -> None:
        """The learner, the buffer, the counters and the latest evaluation of the checkpoint."""
        recover_checkpoint(self.run_dir / CHECKPOINT)  # after an interrupted write, the folder found becomes checkpoint/
        self.counters, self.latest_eval = restore_checkpoint(self.run_dir, self.crail, self.transitions)
        self.modules = list(self.crail.modules)  # the set as it was at the checkpoint
        if self.schedule is not None and "schedule" in self.counters:
            self.schedule.load_state_dict(self.counters["schedule"])
        if len(self.transitions):  # new trajectory ids must not continue a stored trajectory
            self.traj_offset = int(self.transitions.storage[: len(self.transitions)]["collector", "traj_ids"].max()) + 1

    def apply_mass_change(self) -> None:
        """Section 4.2: one body's mass scaled, in the training and the evaluation env."""
        for env in (self.env, self.eval_env, *(self.eval_batch.envs if self.eval_batch is not None else [])):
            scale_body_mass(env, self.cfg.mass_change.body, self.cfg.mass_change.scale)
        self.counters["mass_changed"] = True

    # ------------------------------------------------------------------------- the loop
    def train(self) -> None:
        """Collects and trains until ``collector.total_frames`` (or ``collector.max_seconds``)."""
        if self.remaining <= 0 or out_of_time(self.cfg, self.counters):
            return
        if self.cfg.learner.mode == "async":  # update_budget is then the cumulative ceiling of every module's update count
            self.learners = make_learners(self.cfg, self.crail, self.transitions, self.sequences, self.counters["frames"])
        self.update_budget = self.counters.get("update_budget", 0.0)
        self.t_last = time.perf_counter()
        with contextlib.closing(self.collect()) as stream, terminated_on_error(self.learners):
            for data in stream:
                frames = data.numel()
                self.store(data)
                logs = self.update(data)
                self.log(data, logs, frames)
                self.change_modules()
                self.calibrate()
                self.evaluate_and_checkpoint()
                self.bar.update(frames)
                self.bar.set_postfix_str(_postfix(self.fps, self.latest_eval, self.modules, self.weights))
                if out_of_time(self.cfg, self.counters):  # collector.max_seconds: the final evaluation and checkpoint follow
                    break
                if self.counters["frames"] >= self.total:  # calibration frames count towards collector.total_frames
                    break

    def collect(self) -> Generator[TensorDictBase, None, None]:
        """The warm-up's uniform random frames (true density stored), then the mixture's; trajectory
        ids continue those already stored, across both collectors."""
        offset = self.traj_offset
        # workers in other processes get the mixture with every loss it reads V_i from, and so all its state
        acting = self.crail.mixture if self.worker_envs is None else self.crail.acting_policy()
        spec = self.env.full_action_spec["action"]
        for policy, frames in ((UniformRandomPolicy(spec), self.random_left), (acting, self.remaining - self.random_left)):
            if frames <= 0:
                continue
            collector = make_collector(self.cfg, self.env, policy, frames, self.worker_envs)
            top = offset
            try:
                for data in collector:
                    ids = data["collector", "traj_ids"] + offset
                    data.set(("collector", "traj_ids"), ids)
                    top = max(top, int(ids.max()) + 1)
                    yield data
                    if self.worker_envs is not None:  # the workers act with the parameters of the updates just made
                        collector.update_policy_weights_()
            finally:  # also when the training loop stops first (collector.max_seconds)
                collector.shutdown()
            offset = top

    def store(self, data: TensorDictBase) -> None:
        """The batch into the replay buffer (with the versions of the modules that acted, for async learners),
        the frame count, and the mass change once its frame is reached."""
        if self.learners is None:
            flat = data.reshape(-1)
            if self.schedule is not None:  # one entry per module: their number changes, the storage's shapes do not
                mixture = self.crail.mixture
                flat = flat.exclude(mixture.weights_key, mixture.values_key)
            self.transitions.extend(flat)
        else:  # the versions of the modules that acted (-1: warm-up frames), stored with the frames
            acted = self.crail.mixture.weights_key in data.keys()
            data.set(VERSION_KEY, self.learners.acting_versions(data.batch_size, acted=acted))
            self.learners.extend(data.reshape(-1))
        self.counters["frames"] += data.numel()
        if self.change_at is not None and not self.counters["mass_changed"] and self.counters["frames"] >= self.change_at:
            self.apply_mass_change()
            self.logger.log_scalar(MASS_SCALE, self.cfg.mass_change.scale, step=self.counters["frames"])

    def update(self, data: TensorDictBase) -> dict[str, list[float]]:
        """``collector.updates_per_frame`` updates of every module per collected step (Alg. 1, lines 8-10), once
        updates may start: after the random warm-up (as torchrl's recipes) and, with RBF modules, once their
        bases are placed over the range observed so far. Returns every loss term of those updates."""
        if self.counters["frames"] >= self.learning_starts:
            if self.fit_rbf and not self.counters.get("rbf_fitted"):
                self.crail.fit_rbf_inputs(self.transitions.storage[: len(self.transitions)])
                self.counters["rbf_fitted"] = True
            self.update_budget += data.numel() * self.cfg.collector.updates_per_frame
        logs: dict[str, list[float]] = {}
        if self.learners is None:
            while self.update_budget >= 1:
                self.update_budget -= 1
                out = self.crail.update(*self.crail.sample_batches(self.transitions, self.sequences, self.windows))
                self.counters["updates"] += 1
                for name, terms in out.items():
                    for k, v in terms.items():
                        if v.numel() == 1:
                            logs.setdefault(loss_key(name, k), []).append(v.item())
        else:
            self._update_async(data, logs)
        self.counters["update_budget"] = self.update_budget
        return logs

    def _update_async(self, data: TensorDictBase, logs: dict[str, list[float]]) -> None:
        """The learners train on their own clocks, each module to at most ``update_budget`` updates; they start
        once updates may begin and the storage holds every key the mixture writes."""
        learners = self.learners
        assert learners is not None
        if (not learners.started and self.counters["frames"] >= self.learning_starts
                and self.crail.mixture.weights_key in data.keys()):
            learners.start(self.update_budget)
        learners.allow(self.update_budget)
        for name, terms in learners.pull().items():  # the next batch acts with the latest published parameters
            for k, v in terms.items():
                logs.setdefault(loss_key(name, k), []).append(v)
        self.counters["updates"] = math.floor(self.update_budget)

    def log(self, data: TensorDictBase, logs: dict[str, list[float]], frames: int) -> None:
        """The learners' versions, the mean of every loss term, the mixing weights alpha_i(x) and the V_i(x) of
        Eq. 2 behind them as the mixture acted (mean over the batch's states; none during the random warm-up),
        the returns of the episodes that ended, and the training time."""
        step, log_scalar = self.counters["frames"], self.logger.log_scalar
        if self.learners is not None:
            for name, version in self.learners.versions.items():
                log_scalar(learner_version_key(name), version, step=step)
        for k, v in logs.items():
            log_scalar(k, sum(v) / len(v), step=step)
        mixture = self.crail.mixture
        means = {key: data.get(name).reshape(-1, len(self.modules)).mean(0) for name, key in
                 ((mixture.weights_key, weights_key), (mixture.values_key, mixing_value_key)) if name in data.keys()}
        self.weights = means.get(weights_key)
        for key, mean in means.items():
            for name, v in zip(self.modules, mean.tolist()):
                log_scalar(key(name), v, step=step)
        done = data["next", "done"].reshape(-1)
        for ret in data["next", "episode_reward"].reshape(-1)[done].tolist():
            log_scalar(EPISODE_RETURN, ret, step=step)
        now = time.perf_counter()  # collection, buffer and updates of this batch
        self.counters["seconds"] = self.counters.get("seconds", 0.0) + (now - self.t_last)  # over all starts
        log_scalar(SECONDS, self.counters["seconds"], step=step)
        self.fps, self.t_last = frames / (now - self.t_last), now
        log_scalar(FPS, self.fps, step=step)

    def change_modules(self) -> None:
        """``agent.schedule``: a module whose mean weight stayed low retires and the next queued module takes its
        place (section 5); each change is logged in ``logs/module_set.csv`` with its frame and reason."""
        if self.schedule is None or self.weights is None:
            return
        step = self.counters["frames"]
        self.schedule.observe(step, dict(zip(self.modules, self.weights.tolist())))
        for change in self.schedule.decide(step, self.modules):
            if change.change == "retire":
                self.crail.retire_module(change.module)
            else:
                options = self.cfg.agent.get("module_options") or {}
                added = self.crail.add_module(change.module, **dict(options.get(module_name(change.module), {})))
                change = change._replace(module=added.name)
                if self.counters.get("rbf_fitted"):  # its RBF bases over the range observed so far, as the others'
                    self.crail.fit_rbf_inputs(self.transitions.storage[: len(self.transitions)], names=[added.name])
            log_module_change(self.run_dir, *change)
            print(f"frame {step}: {change.change} {change.module} ({change.reason})", flush=True)
        self.modules = list(self.crail.modules)
        self.counters["schedule"] = self.schedule.state_dict()

    def calibrate(self) -> None:
        """``agent.calibrate.every_frames``: b_i of Eq. 2, each module's measured optimism, set before the
        evaluation of the same step (none after the last batch). Its env steps inform the method: they are
        frames, on the same axis."""
        every, step, counters = self.cfg.agent.calibrate.every_frames, self.counters["frames"], self.counters
        if not (every and self.learning_starts <= step < self.total and step >= counters.get("next_calibration", every)):
            return
        agent = self.cfg.agent
        calibration = calibrate_values(self.crail, self.eval_env, agent.calibrate.episodes,
                                       self.cfg.eval.max_episode_steps, agent.gamma)
        for name, terms in calibration.items():
            for k, v in terms.items():
                self.logger.log_scalar(calibration_key(name, k), v, step=step)
        spent = int(sum(terms["env_steps"] for terms in calibration.values()))
        counters["frames"] += spent
        counters["calibration_frames"] = counters.get("calibration_frames", 0) + spent
        step = counters["frames"]
        self.logger.log_scalar(CALIBRATION_FRAMES, counters["calibration_frames"], step=step)
        self.bar.update(spent)
        counters["next_calibration"] = (step // every + 1) * every
        self.t_last = time.perf_counter()  # calibration time is not training time

    def evaluate_and_checkpoint(self) -> None:
        """An evaluation at every multiple of ``eval.every_frames`` (and at the first batch), a checkpoint every
        ``checkpoint.every_frames``; neither counts as training time."""
        step, counters, cfg = self.counters["frames"], self.counters, self.cfg
        if step >= counters["next_eval"] and cfg.eval.episodes > 0:
            with learners_paused(self.learners):
                self.latest_eval, calibration = evaluate_all(self.crail, self.eval_env, cfg, self.videos, step, self.eval_batch)
            log_evaluation(self.logger, self.latest_eval, calibration, step)
            counters["next_eval"] = (step // cfg.eval.every_frames + 1) * cfg.eval.every_frames
            counters["last_eval"] = step
            self.t_last = time.perf_counter()
        if step >= counters["next_checkpoint"]:
            counters["next_checkpoint"] = step + cfg.checkpoint.every_frames
            with learners_paused(self.learners):
                save_checkpoint(self.run_dir, self.crail, self.transitions, counters, self.latest_eval, self.learners)
            self.t_last = time.perf_counter()

    # ------------------------------------------------------------------------- the end
    def finish(self) -> dict:
        """The final evaluation (once: a rerun of a finished run finds it done in the checkpoint's counters) and
        checkpoint, the table, the baselines and the figures; returns what the run ends with."""
        cfg, counters = self.cfg, self.counters
        self.bar.close()
        if self.learners is not None:
            self.learners.close()  # the workers' final states (parameters, optimisers, update counts) into crail
        if cfg.eval.episodes > 0 and counters.get("last_eval") != counters["frames"]:
            self.latest_eval, calibration = evaluate_all(self.crail, self.eval_env, cfg, self.videos, counters["frames"], self.eval_batch)
            log_evaluation(self.logger, self.latest_eval, calibration, counters["frames"])
            counters["last_eval"] = counters["frames"]
        save_checkpoint(self.run_dir, self.crail, self.transitions, counters, self.latest_eval)
        weights = final_weights(self.crail, self.transitions)
        print_table(self.latest_eval, weights, self.modules, {n: m.num_updates for n, m in self.crail.modules.items()})
        baselines = {}
        if cfg.eval.episodes > 0:  # beside the table and in the figures, once per run folder
            baselines = run_baselines(self.run_dir, self.eval_env, cfg)
            print("baselines: " + ", ".join(f"{k} {v:.1f}" for k, v in baselines.items()))
        self._warn_idle()
        figures = make_figures(self.run_dir)
        written = [] if self.videos is None else [str(p) for p in self.videos.written]
        if self.videos is not None:
            self.videos.close()
        if self.eval_batch is not None:
            self.eval_batch.close()
        self.logger.close()
        return {"eval": self.latest_eval, "weights": weights, "frames": counters["frames"], "figures": figures,
                "baselines": baselines, "videos": written}

    def _warn_idle(self) -> None:
        """A warning naming the sequence modules that were never updated, and why."""
        idle = [n for n, m in self.crail.modules.items()
                if m.data == "sequences" and m.num_updates == 0 and self.crail.trains(m)]
        if not idle or self.counters["updates"] == 0:
            return
        agent = self.cfg.agent
        if agent.sequence_sampler == "window":
            why = (f"the window sampler needs agent.seq_len={agent.seq_len} stored steps and the run stored "
                   f"{len(self.transitions)}. Collect more frames or lower agent.seq_len.")
        else:
            why = (f"they train on sequences of agent.seq_len={agent.seq_len} steps of one trajectory, and no "
                   f"stored trajectory is that long yet (episodes end earlier on this task). Use "
                   f"agent.sequence_sampler=window (episodes shorter than T count, the rest masked) or a lower "
                   f"agent.seq_len; see docs/results.md.")
        warnings.warn(f"modules {idle} were never updated: {why}", UserWarning, stacklevel=2)


# ----------------------------------------------------------------------------- helpers
@contextlib.contextmanager
def terminated_on_error(learners: AsyncLearners | None) -> Iterator[None]:
    """Ends the learners' workers if the training loop raises."""
    try:
        yield
    except BaseException:
        if learners is not None:
            learners.terminate()
        raise


@contextlib.contextmanager
def learners_paused(learners: AsyncLearners | None) -> Iterator[None]:
    """No learner update starts inside (evaluations and checkpoints are not training time)."""
    if learners is None:
        yield
        return
    learners.pause()
    try:
        yield
    finally:
        learners.resume()


def _postfix(fps: float, latest_eval: dict, modules: list[str], weights: torch.Tensor | None) -> str:
    ev = f"eval mix {latest_eval[MIXTURE]:.1f} " if latest_eval else ""
    ws = "random warm-up" if weights is None else " ".join(f"{n}:{w:.2f}" for n, w in zip(modules, weights.tolist()))
    return f"{fps:.0f} fps {ev}| {ws}"


def print_table(evals: dict, weights: dict, modules: list[str], updates: dict | None = None) -> None:
    """Module, evaluation return (and the stochastic policy's), mixing weight and updates, one row each."""
    updates = updates or {}
    stochastic = any(f"{name}/stochastic" in evals for name in modules)  # eval.stochastic_modules
    column = f"{'stochastic':>14}" if stochastic else ""
    print(f"\n{'module':<22}{'eval return':>14}{column}{'mixing weight':>16}{'updates':>10}")
    labels = {MIXTURE: "mixture (greedy)", MIXTURE_STOCHASTIC: "mixture (stochastic)"}
    for name in modules + [MIXTURE, MIXTURE_STOCHASTIC]:
        ret = f"{evals[name]:.1f}" if name in evals else "-"
        alone = evals.get(f"{name}/stochastic")
        column = f"{alone:>14.1f}" if alone is not None else (f"{'-':>14}" if stochastic else "")
        w = f"{weights[name]:.3f}" if name in weights else ("1.000" if name in labels else "-")
        print(f"{labels.get(name, name):<22}{ret:>14}{column}{w:>16}{updates.get(name, '-'):>10}")


def make_figures(run_dir: Path) -> list[str]:
    """PNG figures of this run (:func:`crail_torchrl.recipe.plots.plot_runs`)."""
    from crail_torchrl.recipe import plots  # matplotlib: only when a run draws its figures

    try:
        return [str(p) for p in plots.plot_runs([run_dir], run_dir / FIGURES)]
    except plots.NoDataError as err:  # e.g. eval.episodes=0 and no weights yet: nothing to draw
        print(f"no figures: {err}")
        return []
