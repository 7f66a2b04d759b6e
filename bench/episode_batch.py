"""The recipe's evaluation episodes one after another against side by side (``eval.batched``), paired in one process.

An evaluation runs ``eval.episodes`` episodes of every policy (each module, greedy and stochastic, and the
mixture both ways). One after another, each step of each episode calls the policy and the env once; side by side
(``EpisodeBatch``: one copy of the evaluation env per episode in torchrl's ``SerialEnv``), each step calls the
policy once for all episodes. This times both on the same policies, from the same initial states, alternating
within each round, and prints the median seconds per policy evaluation, env steps per second and the ratio::

    python bench/episode_batch.py --experiment crail --episodes 10 --steps 1000 --rounds 3
    python bench/episode_batch.py --experiment cpg_sac --episodes 5 -- agent.mixing_source=arbiter agent.hold_steps=50

The policies are the experiment's untrained modules and mixture: the time per step does not depend on what
they learned (a terminating task would end episodes early; HalfCheetah never does).
"""
from __future__ import annotations

import argparse
import functools
import statistics
import sys
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from torchrl.envs.utils import ExplorationType

from crail_torchrl.recipe.evaluation import eval_rollouts, eval_seeds, make_episode_batch
from crail_torchrl.recipe.factories import build, make_eval_env

CONFIG_DIR = str(Path(__file__).resolve().parents[1] / "recipes" / "config")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--experiment", default="crail")
    parser.add_argument("--task", default="HalfCheetah-v5")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--steps", type=int, default=1000, help="steps per episode")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("overrides", nargs="*", help="hydra overrides of the recipe (after --)")
    args = parser.parse_args(argv)
    if args.episodes < 2:
        parser.error(f"--episodes must be at least 2 to run episodes side by side, got {args.episodes}")
    torch.set_num_threads(1)
    overrides = [f"experiment={args.experiment}", f"env.task={args.task}", f"eval.episodes={args.episodes}",
                 f"eval.max_episode_steps={args.steps}", "eval.same_initial_states=true", "eval.batched=true",
                 *args.overrides]
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose("config", overrides=overrides)
    env, eval_env, crail, _, _ = build(cfg)
    env.close()
    batch = make_episode_batch(cfg, functools.partial(make_eval_env, cfg, crail.mixture.make_tensordict_primer()))
    assert batch is not None
    seeds = eval_seeds(cfg, args.episodes)
    first = next(iter(crail.modules))
    policies = {f"{first} (greedy)": (crail.modules[first].actor, ExplorationType.DETERMINISTIC),
                "mixture (greedy)": (crail.mixture, ExplorationType.DETERMINISTIC),
                "mixture (stochastic)": (crail.mixture, ExplorationType.RANDOM)}
    print(f"{args.experiment} on {args.task} ({len(crail.modules)} modules: {', '.join(crail.modules)}), "
          f"{args.episodes} episodes of {args.steps} steps per policy, {args.rounds} rounds, 1 thread")
    print("| policy | one after another: s | side by side: s | env steps/s, one after another | side by side | speed-up |")
    print("|---|---|---|---|---|---|")
    for name, (policy, exploration) in policies.items():
        times: dict[str, list[float]] = {"one": [], "side": []}
        for _ in range(args.rounds):
            for kind in ("one", "side"):
                start = time.perf_counter()
                episodes = eval_rollouts(policy, eval_env, args.episodes, args.steps, exploration, seeds=seeds,
                                         batch=batch if kind == "side" else None)
                times[kind].append(time.perf_counter() - start)
                steps = sum(td.shape[0] for td in episodes)
        one, side = statistics.median(times["one"]), statistics.median(times["side"])
        print(f"| {name} | {one:.1f} | {side:.1f} | {steps / one:,.0f} | {steps / side:,.0f} | {one / side:.2f}x |",
              flush=True)
    batch.close()
    eval_env.close()


if __name__ == "__main__":
    main(sys.argv[1:])
