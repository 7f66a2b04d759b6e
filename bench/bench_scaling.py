"""Env steps per second of the whole training loop with M = 1, 2, 4, 6 modules.

The loop is the recipe's: a torchrl ``Collector`` running the mixture, one
replay storage, and ``updates_per_frame`` updates of every module per step
(the paper's Alg. 1 updates after every step: 1). The reference is a plain
single-module SAC loop written with torchrl's stock ``SACLoss`` (v2, two Q
networks, torchrl defaults) on the paper's (400, 300) networks, measured in
the same run, for the ratio.

    python bench/bench_scaling.py --frames 300 --updates-per-frame 1
    python bench/bench_scaling.py --frames 300 --compile   # also torch.compile ours and the reference

Target (issue 6): the six-module loop costs <= 3x the single-module torchrl SAC loop per env step.
"""
from __future__ import annotations

import argparse
import time
import warnings

import torch
from torch import nn
from torchrl.collectors import Collector
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.modules.distributions import NormalParamExtractor
from torchrl.objectives import SACLoss, SoftUpdate
from tensordict.nn import TensorDictModule

from crail_torchrl.envs import make_env
from crail_torchrl.learner import CRAIL, PAPER_MODULES, make_replay_buffers, sample_sequences

warnings.filterwarnings("ignore")
SUBSETS = {1: PAPER_MODULES[:1], 2: PAPER_MODULES[:2], 4: PAPER_MODULES[:4], 6: PAPER_MODULES}


def crail_loop(m: int, args, compile: bool = False) -> float:
    env = make_env("halfcheetah", seed=0)
    crail = CRAIL.build(list(SUBSETS[m]), 17, env.full_action_spec["action"], beta=0.05, bc_coef=0.1, seq_len=args.seq_len,
                        compile=compile)
    transitions, sequences = make_replay_buffers(100_000, args.batch, args.num_sequences, args.seq_len)

    def update():
        crail.update(transitions.sample(), sample_sequences(sequences) if crail.needs("sequences") else None)

    return _loop(env, crail.mixture, transitions, update, args)


def torchrl_sac_loop(args, compile: bool = False) -> float:
    env = make_env("halfcheetah", seed=0)
    spec = env.full_action_spec["action"]
    actor_net = nn.Sequential(MLP(in_features=17, out_features=12, num_cells=[400, 300], activation_class=nn.ReLU),
                              NormalParamExtractor())
    actor = ProbabilisticActor(TensorDictModule(actor_net, ["observation"], ["loc", "scale"]), in_keys=["loc", "scale"],
                               spec=spec, distribution_class=TanhNormal, return_log_prob=True)
    q = ValueOperator(MLP(in_features=23, out_features=1, num_cells=[400, 300], activation_class=nn.ReLU),
                      in_keys=["observation", "action"])
    loss = SACLoss(actor, q)
    loss.make_value_estimator(gamma=0.99)
    updater = SoftUpdate(loss, tau=0.005)
    opt = torch.optim.Adam(loss.parameters(), lr=3e-4)
    transitions, _ = make_replay_buffers(100_000, args.batch, 1, 1)

    def losses(batch):
        out = loss(batch)
        return out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]

    losses = torch.compile(losses) if compile else losses

    def update():
        total = losses(transitions.sample())
        opt.zero_grad()
        total.backward()
        opt.step()
        updater.step()

    return _loop(env, actor, transitions, update, args)


def _loop(env, policy, transitions, update, args) -> float:
    """Steps per second over ``args.frames`` frames, after ``args.warmup`` frames."""
    collector = Collector(env, policy, frames_per_batch=args.frames_per_batch, total_frames=args.warmup + args.frames)
    budget, seen, t0 = 0.0, 0, None
    for data in collector:
        transitions.extend(data.reshape(-1))
        seen += data.numel()
        budget += data.numel() * args.updates_per_frame
        while budget >= 1:
            budget -= 1
            update()
        if t0 is None and seen >= args.warmup:
            t0, start = time.perf_counter(), seen
    collector.shutdown()
    return (seen - start) / (time.perf_counter() - t0)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300, help="timed env steps per configuration")
    parser.add_argument("--warmup", type=int, default=400, help="untimed env steps first (fills the buffer past K*T)")
    parser.add_argument("--frames-per-batch", type=int, default=50, help="collector batch")
    parser.add_argument("--updates-per-frame", type=float, default=1.0, help="updates of every module per env step")
    parser.add_argument("--batch", type=int, default=256, help="transitions per SAC / DPG update")
    parser.add_argument("--seq-len", type=int, default=100, help="T of the REINFORCE sequences")
    parser.add_argument("--num-sequences", type=int, default=4, help="K sequences per REINFORCE update")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--modules", type=int, nargs="+", default=[1, 2, 4, 6], help="values of M")
    parser.add_argument("--keep-denormals", action="store_true", help="do not flush denormal floats to zero")
    parser.add_argument("--compile", action="store_true", help="also run both loops with torch.compile'd losses")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(not args.keep_denormals)  # as the recipe does
    torch.manual_seed(0)
    ref = torchrl_sac_loop(args)
    rows = [(m, False, crail_loop(m, args)) for m in args.modules]
    if args.compile:
        ref_compiled = torchrl_sac_loop(args, compile=True)
        rows += [(m, True, crail_loop(m, args, compile=True)) for m in args.modules]
    ref_after = torchrl_sac_loop(args)  # again, to see the drift of a shared machine
    print(f"HalfCheetah-v5, {args.updates_per_frame} updates/frame, batch {args.batch}, T={args.seq_len}, "
          f"K={args.num_sequences}, {args.threads} thread(s), {args.frames} timed frames, "
          f"flush denormals={not args.keep_denormals}")
    print(f"torchrl SACLoss single-module loop: {ref:.1f} steps/s (before), {ref_after:.1f} (after)")
    base = (ref + ref_after) / 2
    header = f"{'M':>3}{'modules':>60}{'compiled':>10}{'steps/s':>10}{'cost vs torchrl SAC':>22}"
    if args.compile:
        print(f"torchrl SACLoss single-module loop, compiled loss: {ref_compiled:.1f} steps/s")
        header += f"{'vs compiled torchrl SAC':>26}"
    print(header)
    for m, compiled, sps in rows:
        line = f"{m:>3}{', '.join(SUBSETS[m]):>60}{'yes' if compiled else 'no':>10}{sps:>10.1f}{base / sps:>21.2f}x"
        if args.compile:
            line += f"{ref_compiled / sps:>25.2f}x"
        print(line)

if __name__ == "__main__":
    main()
