"""One run on N cores, or N runs on one core each: torch intra-op threads 1 against 2.

Measures, interleaved in one process so that machine noise hits every
setting alike, the median over ``--rounds`` rounds of:

- the float32 matmul rate at the paper's layer sizes (256 x 400 @ 400 x 300);
- one update of the paper's NN x SAC module (``update_module``, batch 256),
  with its BC targets drawn from the six-module mixture;
- one update of all six modules of the paper's mixture (``CRAIL.update``,
  K = 4 sequences of T = 300 steps, batch 256), on replay data collected
  from HalfCheetah-v5 by the mixture itself;
- one collector step of that mixture (its forward pass and the env step).

    python bench/threads.py --rounds 5

A run's speed-up at 2 threads is what one run gains from a second core;
two runs side by side at 1 thread each make 2x the frames of one (when both
cores are free), so a speed-up below 2 means: one run alone, ``threads=2``;
several runs (seeds, a sweep), ``threads=1`` each, one per core.
"""
from __future__ import annotations

import argparse
import time
import warnings
from statistics import median

import torch
from torchrl.collectors import Collector

from crail_torchrl.envs import make_env
from crail_torchrl.learner import CRAIL, PAPER_MODULES, make_replay_buffers, sample_sequences

warnings.filterwarnings("ignore")


def timed(fn, reps: int) -> float:
    """Median seconds of ``fn()`` over ``reps`` calls, after one untimed call."""
    fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="intra-op thread counts to compare")
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds; the median is reported")
    parser.add_argument("--reps", type=int, default=5, help="timed calls per measure and round")
    parser.add_argument("--seq-len", type=int, default=300, help="T of the REINFORCE sequences")
    args = parser.parse_args()
    torch.set_flush_denormal(True)
    torch.manual_seed(0)

    env = make_env("halfcheetah", seed=0)
    crail = CRAIL.build(list(PAPER_MODULES), 17, env.full_action_spec["action"], beta=0.05, bc_coef=0.1,
                        seq_len=args.seq_len, max_grad_norm={"reinforce": 10.0})
    transitions, sequences = make_replay_buffers(100_000, 256, 4, args.seq_len, sequence_sampler="window")
    collector = Collector(env, crail.mixture, frames_per_batch=2 * args.seq_len, total_frames=2 * args.seq_len)
    for data in collector:
        transitions.extend(data.reshape(-1))
    collector.shutdown()
    step_env = make_env("halfcheetah", seed=1)
    primer = crail.mixture.make_tensordict_primer()
    if primer is not None:
        step_env.append_transform(primer)
    step_collector = iter(Collector(step_env, crail.mixture, frames_per_batch=10, total_frames=-1))

    a, b = torch.randn(256, 400), torch.randn(400, 300)
    measures = {
        "matmul 256x400x300 (GFLOP/s)": (lambda: a @ b, lambda s: 2 * 256 * 400 * 300 / s / 1e9),
        "NN x SAC update, with BC (ms)": (lambda: crail.update_module("sac_nn", crail.add_bc_targets(transitions.sample(), "transitions")),
                                 lambda s: s * 1e3),
        "six-module update (ms)": (lambda: crail.update(transitions.sample(), sample_sequences(sequences)), lambda s: s * 1e3),
        "collector step (ms)": (lambda: next(step_collector), lambda s: s * 1e3 / 10),
    }
    results = {name: {n: [] for n in args.threads} for name in measures}
    for _ in range(args.rounds):
        for n in args.threads:
            torch.set_num_threads(n)
            for name, (fn, scale) in measures.items():
                reps = 200 if name.startswith("matmul") else args.reps
                results[name][n].append(scale(timed(fn, reps)))
    print(f"median of {args.rounds} interleaved rounds; torch {torch.__version__}, "
          f"{torch.get_num_interop_threads()} inter-op threads")
    print(f"{'measure':<32}" + "".join(f"{f'threads={n}':>14}" for n in args.threads) + f"{'2 vs 1':>10}")
    for name, by_threads in results.items():
        values = {n: median(v) for n, v in by_threads.items()}
        ratio = ""
        if 1 in values and 2 in values:
            faster = values[2] / values[1] if name.startswith("matmul") else values[1] / values[2]
            ratio = f"{faster:.2f}x"
        print(f"{name:<32}" + "".join(f"{values[n]:>14.2f}" for n in args.threads) + f"{ratio:>10}")


if __name__ == "__main__":
    main()
