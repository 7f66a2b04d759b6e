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
the run folder's checkpoint.
"""
from __future__ import annotations

import importlib.util
import json
import math
import shutil
import time
import warnings
from pathlib import Path

import hydra
import torch
import tqdm
from omegaconf import DictConfig, OmegaConf
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.record.loggers import get_logger

from crail_torchrl.envs import make_env, resolve_task, scale_body_mass
from crail_torchrl.learner import SEQUENCE_SAMPLERS, CRAIL, make_replay_buffers, parse_module, sample_sequences
from crail_torchrl.modules import UniformRandomPolicy
from crail_torchrl.modules.cpg_params import cpg_policy_from_params, env_control_dt, halfcheetah_cpg

EXPERIMENTS = ("crail", "clis", "clis_original", "single", "mass_change", "cpg", "sac2_rbf")
FIXED_CONTROLLERS = ("cpg",)
LOGGERS = ("csv", "tensorboard", "wandb")
CHECKPOINT = "checkpoint"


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
    if not isinstance(cfg.agent.rbf_fit_frames, int) or cfg.agent.rbf_fit_frames < 0:
        raise ValueError(f"agent.rbf_fit_frames must be an integer >= 0, got {cfg.agent.rbf_fit_frames!r}.")
    if not isinstance(cfg.collector.init_random_frames, int) or cfg.collector.init_random_frames < 0:
        raise ValueError(f"collector.init_random_frames must be an integer >= 0, got {cfg.collector.init_random_frames!r}.")
    if not cfg.collector.updates_per_frame >= 0:
        raise ValueError(f"collector.updates_per_frame must be >= 0, got {cfg.collector.updates_per_frame!r}.")


def make_fixed_controllers(cfg: DictConfig, env) -> dict:
    """The experiment's fixed controllers; the CPG has shipped parameters for HalfCheetah only."""
    fixed = {}
    for name in cfg.experiment.fixed:
        if resolve_task(cfg.env.task, "gymnasium") == "HalfCheetah-v5":
            fixed[name] = halfcheetah_cpg(cfg.env.backend)
        else:  # an untuned gait: every joint at 1.5 Hz, neighbours in anti-phase
            dim = env.full_action_spec["action"].shape[-1]
            params = {"frequency": 1.5, "amplitude": [0.5] * dim, "phase": [math.pi * (k % 2) for k in range(dim)],
                      "offset": [0.0] * dim, "dt": env_control_dt(env)}
            fixed[name] = cpg_policy_from_params(params)
    return fixed


def build(cfg: DictConfig):
    """The envs, the learner and the two views of the replay buffer."""
    exp, agent = cfg.experiment, cfg.agent
    # Alg. 2 (episodic) runs episodes of T steps (its line 7); stepwise runs keep the task's own limit
    steps = cfg.env.max_episode_steps
    steps = agent.seq_len if steps is None and exp.mode == "episodic" else steps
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
        reinforce_kwargs={"weighting": exp.weighting, "truncation": agent.truncation, "value_loss": exp.value_loss},
        max_grad_norm=({key.replace("_", "-"): value for key, value in agent.max_grad_norm.items()}
                       if isinstance(agent.max_grad_norm, DictConfig) else agent.max_grad_norm),
        compile=cfg.compile, device=cfg.device,
    )
    primer = crail.mixture.make_tensordict_primer()
    if primer is not None:
        env.append_transform(primer)
        eval_env.append_transform(primer.clone())
    transitions, sequences = make_replay_buffers(
        cfg.buffer.capacity, cfg.buffer.batch_size, agent.num_sequences, agent.seq_len, sequence_sampler=agent.sequence_sampler,
        device=cfg.device,
    )
    return env, eval_env, crail, transitions, sequences


def mass_change_frame(cfg: DictConfig) -> int | None:
    if cfg.mass_change.frame is not None:
        return int(cfg.mass_change.frame)
    fraction = cfg.experiment.get("mass_change_fraction")
    return None if fraction is None else int(fraction * cfg.collector.total_frames)


# ----------------------------------------------------------------------------- evaluation
@torch.no_grad()
def evaluate(policy, env, episodes: int, max_steps: int, exploration: ExplorationType = ExplorationType.DETERMINISTIC) -> float:
    """Mean return of ``policy`` over ``episodes`` episodes (paper: 10 per module), greedy by default."""
    returns = []
    with set_exploration_type(exploration):
        for _ in range(episodes):
            td = env.rollout(max_steps, policy, break_when_any_done=True, auto_cast_to_device=True)
            returns.append(td["next", "reward"].sum().item())
    return sum(returns) / max(len(returns), 1)


def evaluate_all(crail: CRAIL, env, cfg: DictConfig) -> dict[str, float]:
    """Every module alone (greedy), the mixture greedy (``mixture``: the top-weighted module's
    mean action) and the mixture stochastic (``mixture_stochastic``: pi_bar itself)."""
    n, steps = cfg.eval.episodes, cfg.eval.max_episode_steps
    out = {name: evaluate(m.actor, env, n, steps) for name, m in crail.modules.items()}
    # one module: the greedy mixture is that module, evaluated above
    out["mixture"] = next(iter(out.values())) if len(out) == 1 else evaluate(crail.mixture, env, n, steps)
    out["mixture_stochastic"] = evaluate(crail.mixture, env, n, steps, ExplorationType.RANDOM)
    return out


# ----------------------------------------------------------------------------- checkpoints
def save_checkpoint(run_dir: Path, crail: CRAIL, transitions, counters: dict) -> None:
    """Writes ``checkpoint/`` atomically: a complete new one replaces the old, or nothing changes."""
    tmp, final, old = run_dir / (CHECKPOINT + ".tmp"), run_dir / CHECKPOINT, run_dir / (CHECKPOINT + ".old")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    torch.save({"learner": crail.state_dict(), "counters": counters, "rng": torch.get_rng_state()}, tmp / "state.pt")
    # only the filled part of the storage, and where the writer is
    n = len(transitions)
    buffer = {"data": transitions.storage[:n] if n else None, "writer": transitions.writer.state_dict()}
    torch.save(buffer, tmp / "buffer.pt")
    if final.exists():
        final.rename(old)
    tmp.rename(final)
    shutil.rmtree(old, ignore_errors=True)


def load_checkpoint(run_dir: Path, crail: CRAIL, transitions) -> dict:
    """Restores the learner, the buffer and the counters; a bad checkpoint is an error that deletes nothing."""
    path = run_dir / CHECKPOINT
    try:
        state = torch.load(path / "state.pt", weights_only=False)
        crail.load_state_dict(state["learner"])
        buffer = torch.load(path / "buffer.pt", weights_only=False)
        if buffer["data"] is not None:
            transitions.extend(buffer["data"])
        transitions.writer.load_state_dict(buffer["writer"])
        torch.set_rng_state(state["rng"])
        counters = dict(state["counters"])
    except Exception as err:  # corrupt, truncated, or from another configuration
        raise RuntimeError(
            f"cannot resume from {path}: {type(err).__name__}: {err}. The checkpoint and the logs are left as they "
            f"are; fix the configuration to match the run, or choose another run_dir=."
        ) from err
    return counters


def truncate_csv_logs(scalars: Path, frames: int) -> None:
    """Drops log rows past the checkpoint's frame: an interrupted run wrote them, the resumed run rewrites them."""
    for path in scalars.rglob("*.csv") if scalars.exists() else ():
        rows = path.read_text().splitlines()
        keep = [r for r in rows if r.split(",", 1)[0].strip().isdigit() and int(r.split(",", 1)[0]) <= frames]
        if len(keep) != len(rows):
            path.write_text("".join(r + "\n" for r in keep))


def check_run_matches(run_dir: Path, meta: dict) -> None:
    """A run folder may only be resumed by the configuration that made it."""
    path = run_dir / "run.json"
    if not path.exists():
        return
    old = json.loads(path.read_text())
    diff = {k: (old.get(k), meta[k]) for k in ("experiment", "task_id", "backend", "seed", "modules") if old.get(k) != meta[k]}
    if diff:
        raise RuntimeError(f"{run_dir} holds another run ({diff}, as (saved, asked)); choose another run_dir=.")


# ----------------------------------------------------------------------------- training
def run(cfg: DictConfig) -> dict:
    """Trains, evaluates, logs and checkpoints one run; returns the final evaluation."""
    validate(cfg)
    torch.set_num_threads(cfg.threads)
    # Tiny importance weights make tiny gradients; denormal floats slow CPU
    # matmuls several-fold (REINFORCE x NN: 53 -> 17 ms an update, docs/results.md).
    torch.set_flush_denormal(True)
    torch.manual_seed(cfg.seed)
    warnings.filterwarnings("ignore", category=DeprecationWarning, module="torchrl|tensordict")  # theirs, not ours
    run_dir = Path(cfg.run_dir)
    env, eval_env, crail, transitions, sequences = build(cfg)
    modules = list(crail.modules)
    meta = {
        "label": cfg.experiment.name, "experiment": cfg.experiment.name, "task": cfg.env.task, "task_id": env.task_id,
        "backend": cfg.env.backend, "seed": cfg.seed, "modules": modules,
    }
    check_run_matches(run_dir, meta)
    resume = (run_dir / CHECKPOINT).exists()
    counters = {"frames": 0, "updates": 0, "next_eval": 0, "next_checkpoint": cfg.checkpoint.every_frames, "mass_changed": False}
    traj_offset = 0
    if resume:
        counters = load_checkpoint(run_dir, crail, transitions)
        truncate_csv_logs(run_dir / "logs" / "scalars", counters["frames"])
        if len(transitions):  # new trajectory ids must not continue a stored trajectory
            traj_offset = int(transitions.storage[: len(transitions)]["collector", "traj_ids"].max()) + 1
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "run.json").write_text(json.dumps(meta, indent=1))
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    logger = get_logger(cfg.logger.backend, logger_name=str(run_dir), experiment_name="logs")

    change_at = mass_change_frame(cfg)
    def apply_mass_change():
        for e in (env, eval_env):
            scale_body_mass(e, cfg.mass_change.body, cfg.mass_change.scale)
        counters["mass_changed"] = True
    if counters["mass_changed"]:
        apply_mass_change()

    total = cfg.collector.total_frames
    remaining = total - counters["frames"]
    latest_eval: dict[str, float] = {}
    bar = tqdm.tqdm(total=total, initial=counters["frames"], disable=not cfg.logger.progress, unit="frame", dynamic_ncols=True)
    random_left = max(0, min(cfg.collector.init_random_frames - counters["frames"], remaining))

    def batches():
        """The warm-up's uniform random frames (true density stored), then the mixture's; trajectory
        ids continue those already stored, across both collectors."""
        offset = traj_offset
        for policy, frames in ((UniformRandomPolicy(spec), random_left), (crail.mixture, remaining - random_left)):
            if frames <= 0:
                continue
            # envs on the CPU; the policy, the data it stores and the updates on cfg.device
            collector = Collector(env, policy, frames_per_batch=min(cfg.collector.frames_per_batch, frames),
                                  total_frames=frames, exploration_type=ExplorationType.RANDOM,
                                  env_device="cpu", policy_device=cfg.device, storing_device=cfg.device)
            top = offset
            for data in collector:
                ids = data["collector", "traj_ids"] + offset
                data.set(("collector", "traj_ids"), ids)
                top = max(top, int(ids.max()) + 1)
                yield data
            collector.shutdown()
            offset = top

    spec = env.full_action_spec["action"]
    fit_rbf = crail.has_rbf and cfg.agent.rbf_fit_frames > 0
    learning_starts = max(cfg.collector.init_random_frames, cfg.agent.rbf_fit_frames if fit_rbf else 0)
    if remaining > 0:
        update_budget = counters.get("update_budget", 0.0)
        t_last = time.perf_counter()
        for data in batches():
            frames = data.numel()
            transitions.extend(data.reshape(-1))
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
            while update_budget >= 1:
                update_budget -= 1
                seq = sample_sequences(sequences) if crail.needs("sequences") else None
                out = crail.update(transitions.sample() if crail.needs("transitions") else None, seq)
                counters["updates"] += 1
                for name, terms in out.items():
                    for k, v in terms.items():
                        if v.numel() == 1:
                            logs.setdefault(f"loss/{name}/{k}", []).append(v.item())
            counters["update_budget"] = update_budget
            step = counters["frames"]
            for k, v in logs.items():
                logger.log_scalar(k, sum(v) / len(v), step=step)
            weights = data.get("mixture_weights", None)  # none during the random warm-up
            weights = None if weights is None else weights.reshape(-1, len(modules)).mean(0)
            for name, w in zip(modules, [] if weights is None else weights.tolist()):
                logger.log_scalar(f"weights/{name}", w, step=step)
            done = data["next", "done"].reshape(-1)
            for ret in data["next", "episode_reward"].reshape(-1)[done].tolist():
                logger.log_scalar("train/episode_return", ret, step=step)
            now = time.perf_counter()  # collection, buffer and updates of this batch
            fps, t_last = frames / (now - t_last), now
            logger.log_scalar("train/fps", fps, step=step)
            if step >= counters["next_eval"] and cfg.eval.episodes > 0:
                latest_eval = evaluate_all(crail, eval_env, cfg)
                for name, ret in latest_eval.items():
                    logger.log_scalar(f"eval/{name}/return", ret, step=step)
                # evaluations at multiples of eval.every_frames (and at the first batch)
                counters["next_eval"] = (step // cfg.eval.every_frames + 1) * cfg.eval.every_frames
                counters["last_eval"] = step
                t_last = time.perf_counter()  # evaluation time is not training time
            if step >= counters["next_checkpoint"]:
                counters["next_checkpoint"] = step + cfg.checkpoint.every_frames
                save_checkpoint(run_dir, crail, transitions, counters)
                t_last = time.perf_counter()
            bar.update(frames)
            bar.set_postfix_str(_postfix(fps, latest_eval, modules, weights))
    bar.close()
    if cfg.eval.episodes > 0 and (not latest_eval or counters.get("last_eval") != counters["frames"]):
        latest_eval = evaluate_all(crail, eval_env, cfg)
        for name, ret in latest_eval.items():
            logger.log_scalar(f"eval/{name}/return", ret, step=counters["frames"])
        counters["last_eval"] = counters["frames"]
    save_checkpoint(run_dir, crail, transitions, counters)
    weights = _final_weights(crail, transitions)
    print_table(latest_eval, weights, modules, {n: m.num_updates for n, m in crail.modules.items()})
    idle = [n for n, m in crail.modules.items() if m.data == "sequences" and m.num_updates == 0]
    if idle and counters["updates"] > 0:
        warnings.warn(
            f"modules {idle} were never updated: they train on sequences of agent.seq_len={cfg.agent.seq_len} steps "
            f"of one trajectory, and no stored trajectory is that long yet (episodes end earlier on this task). "
            f"Use agent.sequence_sampler=window (episodes shorter than T count, the rest masked) or a lower "
            f"agent.seq_len; see docs/results.md.",
            UserWarning,
            stacklevel=2,
        )
    figures = make_figures(run_dir)
    return {"eval": latest_eval, "weights": weights, "frames": counters["frames"], "figures": figures}


def _postfix(fps, latest_eval, modules, weights) -> str:
    ev = f"eval mix {latest_eval['mixture']:.1f} " if latest_eval else ""
    ws = "random warm-up" if weights is None else " ".join(f"{n}:{w:.2f}" for n, w in zip(modules, weights.tolist()))
    return f"{fps:.0f} fps {ev}| {ws}"


@torch.no_grad()
def _final_weights(crail: CRAIL, transitions) -> dict[str, float]:
    if len(transitions) == 0:
        return {}
    sample = transitions.sample()
    weights = crail.mixture.log_weights(sample).exp().mean(0)
    return dict(zip(crail.modules, weights.tolist()))


def print_table(evals: dict, weights: dict, modules: list[str], updates: dict | None = None) -> None:
    updates = updates or {}
    print(f"\n{'module':<22}{'eval return':>14}{'mixing weight':>16}{'updates':>10}")
    labels = {"mixture": "mixture (greedy)", "mixture_stochastic": "mixture (stochastic)"}
    for name in modules + ["mixture", "mixture_stochastic"]:
        ret = f"{evals[name]:.1f}" if name in evals else "-"
        w = f"{weights[name]:.3f}" if name in weights else ("1.000" if name in labels else "-")
        print(f"{labels.get(name, name):<22}{ret:>14}{w:>16}{updates.get(name, '-'):>10}")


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


@hydra.main(config_path="config", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
