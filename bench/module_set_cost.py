"""What a changed set of modules costs per update: a learner whose set changed (a module retired, another
added) against a learner built with the same modules from the start, paired in one process.

Both learners end with the same modules (``--modules``); the changed one starts with ``--retired`` in
place of the last of them, updates ``--before`` times, retires it and adds the last module. Both are
then updated on the same batches, interleaved, so machine drift hits each alike; the figures are
medians. With ``--source arbiter`` the arbiter is rebuilt over the new set (its heads carried over).

    python bench/module_set_cost.py --reps 40
    python bench/module_set_cost.py --reps 40 --source arbiter

Target: the changed learner's update within 5 % of the fixed one's.
"""
from __future__ import annotations

import argparse
import platform
import time
import warnings
from statistics import median

import torch

from crail_torchrl.envs import make_env
from crail_torchrl.learner import CRAIL, make_replay_buffers, sample_sequences

warnings.filterwarnings("ignore")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--modules", nargs="+", default=["sac-rbf", "dpg-rbf", "reinforce-rbf", "sac2-nn256"])
    parser.add_argument("--retired", default="dpg-nn", help="the module the changed learner starts with instead")
    parser.add_argument("--source", choices=["own", "arbiter"], default="own", help="mixing_source")
    parser.add_argument("--before", type=int, default=5, help="updates before the change")
    parser.add_argument("--reps", type=int, default=40, help="timed updates of each learner, interleaved")
    parser.add_argument("--warmup", type=int, default=800, help="env steps collected first (past K*T)")
    parser.add_argument("--seq-len", type=int, default=300)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # as the recipe does
    from bench_scaling import make_collector

    env = make_env("halfcheetah", seed=0)
    spec = env.full_action_spec["action"]
    options = dict(beta=0.05, bc_coef=0.1, seq_len=args.seq_len, mixing_source=args.source)
    torch.manual_seed(0)
    fixed = CRAIL.build(args.modules, 17, spec, **options)
    torch.manual_seed(0)
    changed = CRAIL.build([*args.modules[:-1], args.retired], 17, spec, **options)
    transitions, sequences = make_replay_buffers(100_000, 256, 4, args.seq_len, sequence_sampler="window")
    collector = make_collector(env, fixed.mixture, 50, args.warmup, "cpu")
    for data in collector:
        transitions.extend(data.reshape(-1).exclude(fixed.mixture.weights_key, fixed.mixture.values_key))
    collector.shutdown()
    batches = [(transitions.sample(), sample_sequences(sequences)) for _ in range(4)]
    if any(s is None for _, s in batches):
        raise RuntimeError(f"no sequences after {args.warmup} steps; raise --warmup above T={args.seq_len}.")
    for i in range(args.before):
        changed.update(*batches[i % len(batches)])
        fixed.update(*batches[i % len(batches)])
    changed.retire_module(changed.modules[list(changed.modules)[-1]].name)
    changed.add_module(args.modules[-1])
    assert list(changed.modules) == list(fixed.modules), (list(changed.modules), list(fixed.modules))
    learners = {"fixed": fixed, "changed": changed}
    for c in learners.values():  # untimed
        c.update(*batches[0])
    times: dict[str, list[float]] = {k: [] for k in learners}
    for i in range(args.reps):
        for k, c in learners.items():
            t0 = time.perf_counter()
            c.update(*batches[i % len(batches)])
            times[k].append(time.perf_counter() - t0)
    base = median(times["fixed"])
    print(f"modules {list(fixed.modules)}, mixing_source={args.source}; the changed learner retired "
          f"{args.retired} and added {args.modules[-1]} after {args.before} updates; batch 256, T={args.seq_len}, "
          f"K=4, {args.threads} thread(s), {args.reps} interleaved reps, {platform.processor() or platform.machine()}")
    for k, t in times.items():
        print(f"{k:<8} {median(t) * 1e3:8.1f} ms (median)  {median(t) / base:5.3f}x the fixed set")


if __name__ == "__main__":
    main()
