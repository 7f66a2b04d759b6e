"""Env steps per second of collection alone (no updates): the paper's six-module mixture acting on
HalfCheetah-v5 through torchrl's ``Collector``, on 1, 2 and 4 envs (``ParallelEnv``, one process each),
or with ``--workers`` through ``MultiSyncCollector`` (one collector process per env, as the recipe's
``collector.workers``).

    python bench/collection_scaling.py --envs 1 2 4 --frames 2000 --repeats 3
    python bench/collection_scaling.py --envs 1 2 4 --frames 2000 --repeats 3 --workers

Each setting is timed ``--repeats`` times, interleaved with the others, after one warm-up batch;
the median is printed with every repeat.
"""
from __future__ import annotations

import argparse
import functools
import statistics
import time

import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import ExplorationType

from crail_torchrl.envs import make_env
from crail_torchrl.learner import CRAIL


def collector(num_envs: int, frames: int, parallel: bool, backend: str, workers: bool = False):
    probe = make_env("halfcheetah", backend, seed=0)
    crail = CRAIL.build(obs_dim=probe.observation_spec["observation"].shape[-1], action_spec=probe.full_action_spec["action"])
    if workers and num_envs > 1:  # the recipe's collector.workers: one process per env, their steps stacked
        makers = [functools.partial(make_env, "halfcheetah", backend, seed=10007 * i) for i in range(num_envs)]
        return MultiSyncCollector(makers, crail.acting_policy(), frames_per_batch=50 * num_envs,
                                  total_frames=frames + 50 * num_envs, exploration_type=ExplorationType.RANDOM,
                                  cat_results="stack")
    if num_envs == 1:
        env = probe
    else:
        makers = [functools.partial(make_env, "halfcheetah", backend, seed=10007 * i) for i in range(num_envs)]
        env = (ParallelEnv if parallel else SerialEnv)(num_envs, makers)
    batch = 50 * num_envs
    return Collector(env, crail.mixture, frames_per_batch=batch, total_frames=frames + batch,
                     exploration_type=ExplorationType.RANDOM)


def steps_per_second(num_envs: int, frames: int, parallel: bool, backend: str, workers: bool = False) -> float:
    c = collector(num_envs, frames, parallel, backend, workers)
    it = iter(c)
    next(it)  # warm-up batch: worker start, first reset
    start, n = time.perf_counter(), 0
    for data in it:
        n += data.numel()
    rate = n / (time.perf_counter() - start)
    c.shutdown()
    return rate


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--frames", type=int, default=2000, help="timed frames per setting and repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--serial", action="store_true", help="SerialEnv (one process) instead of ParallelEnv")
    parser.add_argument("--backend", default="gymnasium", choices=["gymnasium", "dm_control"])
    parser.add_argument("--workers", action="store_true", help="MultiSyncCollector, one process per env")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    threads = torch.get_num_threads()
    rates: dict[int, list[float]] = {n: [] for n in args.envs}
    for _ in range(args.repeats):
        for n in args.envs:
            rates[n].append(steps_per_second(n, args.frames, not args.serial, args.backend, args.workers))
    base = statistics.median(rates[args.envs[0]])
    how = "MultiSyncCollector workers" if args.workers else ("SerialEnv" if args.serial else "ParallelEnv")
    print(f"{how}, {threads} thread in the main process, {args.frames} timed frames, {args.repeats} repeats")
    print(f"{'envs':>4} {'median steps/s':>15} {'ratio':>6}  repeats")
    for n in args.envs:
        med = statistics.median(rates[n])
        print(f"{n:>4} {med:>15.0f} {med / base:>6.2f}  " + " ".join(f"{r:.0f}" for r in rates[n]))


if __name__ == "__main__":  # worker processes re-import this file: collect in the main process only
    main()
