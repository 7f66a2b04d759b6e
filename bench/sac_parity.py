"""Our modern SAC module alone against torchrl's stock SAC recipe, with one evaluator for both.

Both sides: HalfCheetah-v5, (256, 256) networks, 10k uniform random frames
(no updates before), then one update per frame in batches of 1,000 frames,
and every 10k frames the mean return of ``--episodes`` deterministic
episodes on the same evaluation env (``crail_torchrl.envs.make_env``, seed
``seed + 1000``) through the same function (``crail_torchrl.recipe.evaluation.evaluate``).

    python bench/sac_parity.py ours --seed 0                     # recipes/train.py, resumable
    python bench/sac_parity.py stock --seed 0 --rl-repo PATH     # torchrl's sota-implementations/sac
    python bench/sac_parity.py report                            # AUC ratio, mean and spread over seeds

``stock`` needs a checkout of pytorch/rl (``--rl-repo``): it imports that
recipe's own ``utils.py`` factories (environment, agent, loss, optimisers,
collector, buffer) and runs the loop of its ``sac.py``, with these overrides
of its ``config.yaml``: ``env.name=HalfCheetah-v5``, ``env.seed=<seed>``,
``collector.init_random_frames=10000``, ``collector.total_frames=100000``,
``collector.env_per_collector=1``, ``collector.device=cpu``,
``network.device=cpu``, and its evaluation replaced by ours. It does not
resume: an interrupted stock run starts again. Each side writes
``docs/parity/<side>_s<seed>.csv`` (frames, return) when it finishes.
"""
from __future__ import annotations

import argparse
import csv
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "parity"
TASK = "HalfCheetah-v5"


def write(side: str, seed: int, rows: list[tuple[int, float]]) -> Path:
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"{side}_s{seed}.csv"
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["frames", "return"])
        w.writerows(rows)
    return path


def run_ours(args) -> list[tuple[int, float]]:
    from hydra import compose, initialize_config_dir

    from crail_torchrl.recipe import CONFIG_DIR, run
    from crail_torchrl.recipe.logs import eval_key, scalar_csv

    overrides = [
        "experiment=single", "experiment.module=sac2-nn256", f"seed={args.seed}", f"env.task={TASK}",
        f"collector.total_frames={args.frames}", "collector.frames_per_batch=1000", "collector.updates_per_frame=1",
        "collector.init_random_frames=10000", "eval.every_frames=10000", f"eval.episodes={args.episodes}",
        "checkpoint.every_frames=10000", f"run_dir={ROOT / 'runs' / 'parity' / f'ours_s{args.seed}'}", "logger.progress=false",
    ]
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("config", overrides=overrides)
    run(cfg)
    path = scalar_csv(cfg.run_dir, eval_key("sac2_nn256"))
    rows = [line.split(",") for line in path.read_text().splitlines()]
    return [(int(float(s)), float(r)) for s, r in rows if int(float(s)) > 0 and int(float(s)) % 10000 == 0]


def stock_sac(rl_repo: str | None, seed: int, frames: int, on_eval, task: str = TASK, backend: str = "gymnasium",
              every: int = 10000) -> None:
    """torchrl's ``sota-implementations/sac`` (its factories and the loop of its ``sac.py``) on ``task``
    (a Gymnasium id, or ``"<domain>-<task>"`` with ``backend="dm_control"``).

    Every ``every`` frames (10k) it calls ``on_eval(frames, seconds, actor)``: ``seconds`` is the time spent
    collecting and updating so far (evaluations excluded), ``actor`` the recipe's policy module."""
    from omegaconf import OmegaConf

    recipe = Path(rl_repo or "") / "sota-implementations" / "sac"
    if rl_repo is None or not (recipe / "utils.py").exists():
        sys.exit(f"no torchrl SAC recipe under {recipe}: pass --rl-repo, a checkout of pytorch/rl")
    sys.path.insert(0, str(recipe))
    import utils as stock  # torchrl's sota-implementations/sac/utils.py

    cfg = OmegaConf.load(recipe / "config.yaml")
    env = {"env.name": task} if backend == "gymnasium" else dict(zip(("env.name", "env.task"), task.split("-", 1)))
    for key, value in {
        **env, "env.library": backend, "env.seed": seed, "collector.init_random_frames": 10000,
        "collector.total_frames": frames, "collector.env_per_collector": 1, "collector.device": "cpu",
        "network.device": "cpu", "logger.backend": None, "logger.video": False,
    }.items():
        OmegaConf.update(cfg, key, value)
    torch.manual_seed(seed)
    train_env, eval_env_stock = stock.make_environment(cfg)
    model, exploration_policy = stock.make_sac_agent(cfg, train_env, eval_env_stock, torch.device("cpu"))
    loss_module, target_net_updater = stock.make_loss_module(cfg, model)
    collector = stock.make_collector(cfg, train_env, exploration_policy, compile_mode=None)
    replay_buffer = stock.make_replay_buffer(batch_size=cfg.optim.batch_size, prb=0, buffer_size=cfg.replay_buffer.size,
                                             scratch_dir=None, device=torch.device("cpu"))
    optimizers = stock.make_sac_optimizer(cfg, loss_module)
    done, seconds = 0, 0.0
    num_updates = int(cfg.collector.frames_per_batch * cfg.optim.utd_ratio)
    t0 = time.perf_counter()
    for batch in collector:  # the loop of torchrl's sac.py
        collector.update_policy_weights_()
        replay_buffer.extend(batch.reshape(-1))
        done += batch.numel()
        if done >= cfg.collector.init_random_frames:
            for _ in range(num_updates):
                loss_td = loss_module(replay_buffer.sample())
                (loss_td["loss_actor"] + loss_td["loss_qvalue"] + loss_td["loss_alpha"]).sum().backward()
                for opt in optimizers:
                    opt.step()
                    opt.zero_grad(set_to_none=True)
                target_net_updater.step()
        if done % every < cfg.collector.frames_per_batch:
            seconds += time.perf_counter() - t0
            on_eval(done, seconds, model[0])
            t0 = time.perf_counter()
    collector.shutdown()


def run_stock(args) -> list[tuple[int, float]]:
    from torchrl.envs.utils import ExplorationType

    from crail_torchrl.envs import make_env
    from crail_torchrl.recipe.evaluation import evaluate

    eval_env = make_env(TASK, seed=args.seed + 1000, max_episode_steps=1000)
    rows = []

    def on_eval(frames, seconds, actor):
        ret = evaluate(actor, eval_env, args.episodes, 1000, ExplorationType.DETERMINISTIC)
        rows.append((frames, ret))
        print(f"stock s{args.seed} {frames} frames: {ret:.1f} ({frames / seconds:.0f} fps)", flush=True)

    stock_sac(args.rl_repo, args.seed, args.frames, on_eval)
    return rows


def auc(rows) -> float:
    """The mean of the evaluations (area under the curve over equally spaced evaluations)."""
    return statistics.mean(r for _, r in rows)


def report() -> None:
    runs = {}
    for path in sorted(OUT.glob("*_s*.csv")):
        side, seed = path.stem.rsplit("_s", 1)
        rows = [(int(a), float(b)) for a, b in list(csv.reader(path.open()))[1:]]
        runs.setdefault(side, {})[int(seed)] = rows
    for side, seeds in runs.items():
        aucs = {s: auc(r) for s, r in seeds.items()}
        print(f"{side}: AUC by seed {', '.join(f's{s} {a:.0f}' for s, a in sorted(aucs.items()))}; "
              f"mean {statistics.mean(aucs.values()):.0f}")
        for s, r in sorted(seeds.items()):
            print(f"  s{s}: " + ", ".join(f"{v:.0f}" for _, v in r))
    if {"ours", "stock"} <= set(runs):
        seeds = sorted(set(runs["ours"]) & set(runs["stock"]))

        def on_common_frames(s):  # the AUC of both sides over the evaluations both made
            frames = {f for f, _ in runs["ours"][s]} & {f for f, _ in runs["stock"][s]}
            return [auc([(f, v) for f, v in runs[side][s] if f in frames]) for side in ("ours", "stock")]

        pairs = {s: on_common_frames(s) for s in seeds}
        if pairs:
            ratios = [o / k for o, k in pairs.values()]
            mean = statistics.mean(o for o, _ in pairs.values()) / statistics.mean(k for _, k in pairs.values())
            spread = f", std {statistics.stdev(ratios):.2f}" if len(ratios) > 1 else ""
            print(f"AUC ratio ours / stock over seeds {seeds}: {mean:.2f} (per seed {', '.join(f'{r:.2f}' for r in ratios)}{spread})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("side", choices=["ours", "stock", "report"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=100_000, help="environment frames per run")
    parser.add_argument("--episodes", type=int, default=5, help="deterministic episodes per evaluation")
    parser.add_argument("--rl-repo", default=None, help="a checkout of pytorch/rl, for the stock side")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    if args.side == "report":
        return report()
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    rows = run_ours(args) if args.side == "ours" else run_stock(args)
    print(f"wrote {write(args.side, args.seed, rows)}")


if __name__ == "__main__":
    main()
