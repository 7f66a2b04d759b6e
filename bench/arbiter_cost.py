"""What the arbiter costs: one six-module CRAIL update with Eq. 2's values from each module's own V_i
(the paper's) against the same update with the arbiter's scores, and every arbiter option.

The arbiter adds its own TD update (one Q network on the transition batch, scoring every module's
action at x') and, wherever pi_bar is evaluated (the BC targets of every batch, the sequences'
importance ratios), one Q evaluation per module instead of the modules' own V networks. All
learners are built from the same seed, updated on the same batches, interleaved in one process,
so machine drift hits each alike; the figures are medians.

    python bench/arbiter_cost.py --reps 30
    python bench/arbiter_cost.py --reps 30 --variants own arbiter twin samples4 nn400
    python bench/arbiter_cost.py --reps 30 --variants own arbiter nstep10 nstep50

Target: the default arbiter (one (256, 256) Q, each module's mean action) costs at most 1.3x the
paper's update. FLOPs are counted at dispatch (``torch.utils.flop_counter`` formulas) for the whole
update and for the arbiter's own TD step; the rest of the difference is scoring inside the modules'
updates. An n-step arbiter (``nstep<n>``) trains on windows of n stored steps: the time to sample them is
printed beside the time to sample a transition batch (the loop samples both every update).
"""
from __future__ import annotations

import argparse
import platform
import time
import warnings
from statistics import median

import torch

from crail_torchrl.envs import make_env
from crail_torchrl.learner import CRAIL, PAPER_MODULES, make_replay_buffers, make_window_buffer, sample_sequences

warnings.filterwarnings("ignore")

# name -> CRAIL.build arguments over the paper's (mixing_source="own")
VARIANTS = {
    "own": {},
    "arbiter": {"mixing_source": "arbiter"},
    "mixture": {"mixing_source": "arbiter", "arbiter_kwargs": {"bootstrap": "mixture"}},
    "max": {"mixing_source": "arbiter", "arbiter_kwargs": {"bootstrap": "max"}},
    "gap": {"mixing_source": "arbiter", "arbiter_kwargs": {"scale": "gap"}},
    "twin": {"mixing_source": "arbiter", "arbiter_kwargs": {"num_qvalue_nets": 2}},
    "ensemble5": {"mixing_source": "arbiter", "arbiter_kwargs": {"num_qvalue_nets": 5}},
    "samples4": {"mixing_source": "arbiter", "arbiter_kwargs": {"samples": 4}},
    "nn400": {"mixing_source": "arbiter", "arbiter_kwargs": {"preset": "NN"}},
    "nstep10": {"mixing_source": "arbiter", "arbiter_kwargs": {"n_steps": 10}},
    "nstep50": {"mixing_source": "arbiter", "arbiter_kwargs": {"n_steps": 50}},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--reps", type=int, default=30, help="timed updates of each variant, interleaved")
    parser.add_argument("--warmup", type=int, default=800, help="env steps collected first (past K*T)")
    parser.add_argument("--batch", type=int, default=256, help="transitions per update")
    parser.add_argument("--seq-len", type=int, default=300, help="T of the REINFORCE sequences")
    parser.add_argument("--num-sequences", type=int, default=4, help="K sequences per REINFORCE update")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    if "own" not in args.variants:
        args.variants = ["own", *args.variants]
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # as the recipe does
    from bench_losses import matmul_peak_gflops, update_flops
    from bench_scaling import make_collector

    env = make_env("halfcheetah", seed=0)
    spec = env.full_action_spec["action"]
    crails = {}
    for name in args.variants:
        torch.manual_seed(0)
        crails[name] = CRAIL.build(list(PAPER_MODULES), 17, spec, beta=0.05, bc_coef=0.1, seq_len=args.seq_len,
                                   **VARIANTS[name])
    transitions, sequences = make_replay_buffers(100_000, args.batch, args.num_sequences, args.seq_len,
                                                 sequence_sampler="window")
    torch.manual_seed(0)
    collector = make_collector(env, crails["own"].mixture, 50, args.warmup, "cpu")
    for data in collector:  # the sequences are windows of the same storage
        transitions.extend(data.reshape(-1))
    collector.shutdown()
    shared = [(transitions.sample(), sample_sequences(sequences)) for _ in range(4)]
    if any(s is None for _, s in shared):
        raise RuntimeError(f"no sequences after {args.warmup} steps; raise --warmup above T={args.seq_len}.")
    window_views = {c.arbiter_window: make_window_buffer(transitions, c.arbiter_window, args.batch)
                    for c in crails.values() if c.needs("windows")}
    windows = {n: [sample_sequences(view) for _ in range(4)] for n, view in window_views.items()}
    batches = {k: [(*b, windows[c.arbiter_window][j] if c.needs("windows") else None) for j, b in enumerate(shared)]
               for k, c in crails.items()}
    arbiter_batch = {k: (b[0][2] if c.needs("windows") else b[0][0]) for (k, b), c in zip(batches.items(), crails.values())}
    flops = {k: update_flops(lambda b, c=c: c.update(*b), batches[k][0]) for k, c in crails.items()}
    own_step = {k: (update_flops(lambda b, c=c: c.arbiter.update(b.reshape(-1, c.arbiter_window)),
                                 arbiter_batch[k]) if c.arbiter else 0)
                for k, c in crails.items()}
    for k, c in crails.items():  # untimed
        c.update(*batches[k][0])
    times: dict[str, list[float]] = {k: [] for k in crails}
    sampling: dict[str, list[float]] = {"transitions": [], **{f"windows of {n}": [] for n in window_views}}
    for i in range(args.reps):
        for k, c in crails.items():
            t0 = time.perf_counter()
            c.update(*batches[k][i % len(shared)])
            times[k].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        transitions.sample()
        sampling["transitions"].append(time.perf_counter() - t0)
        for n, view in window_views.items():
            t0 = time.perf_counter()
            sample_sequences(view)
            sampling[f"windows of {n}"].append(time.perf_counter() - t0)
    peak = matmul_peak_gflops()["256x400x300"]
    base = median(times["own"])
    print(f"six-module update (the paper's modules), batch {args.batch}, T={args.seq_len}, K={args.num_sequences}, "
          f"{args.threads} thread(s), {args.reps} interleaved reps, {platform.processor() or platform.machine()}; "
          f"float32 matmul peak at 256x400x300 in this run: {peak:.0f} GFLOP/s")
    print(f"{'variant':<11}{'ms (median)':>12}{'vs own':>8}{'GFLOP':>8}{'arbiter TD step':>17}{'GFLOP/s':>9}{'of peak':>9}")
    for k, t in times.items():
        ms = median(t) * 1e3
        achieved = flops[k] / median(t) / 1e9
        print(f"{k:<11}{ms:>12.1f}{median(t) / base:>7.2f}x{flops[k] / 1e9:>8.2f}{own_step[k] / 1e9:>12.3f} GFLOP"
              f"{achieved:>9.0f}{achieved / peak:>9.0%}")
    for k, t in sampling.items():
        print(f"sampling {k} of {args.batch}: {median(t) * 1e3:.1f} ms (median)")


if __name__ == "__main__":
    main()
