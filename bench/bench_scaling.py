"""Env steps per second of the whole training loop with M = 1, 2, 4, 6 modules.

The loop is the recipe's: a torchrl ``Collector`` running the mixture, one
replay storage, and ``updates_per_frame`` updates of every module per step
(the paper's Alg. 1 updates after every step: 1). The reference is a plain
single-module SAC loop written with torchrl's stock ``SACLoss`` (v2, two Q
networks, torchrl defaults) on the paper's (400, 300) networks, measured in
the same run, for the ratio.

    python bench/bench_scaling.py --frames 300 --updates-per-frame 1
    python bench/bench_scaling.py --frames 300 --compile   # also torch.compile ours and the reference
    python bench/bench_scaling.py --modules 6 --seq-len 300 --compile --update-reps 20   # and one update alone
    python bench/bench_scaling.py --modules 6 --seq-len 300 --bc-states 256   # the BC term at 256 states of each batch
    python bench/bench_scaling.py --modules 1 6 --device cuda   # networks, buffer and updates on a GPU, envs on the CPU

Targets: the six-module loop (T = 300, 1 update per step) costs at most 2.3x the single-module torchrl
SAC loop per env step eagerly, and at most 2.0x compiled; the six-module update, compiled, reaches
at least 50 % of the float32 matmul peak over its counted FLOPs.
"""
from __future__ import annotations

import argparse
import time
from statistics import median
from typing import Sequence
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


def crail_loop(modules: int | Sequence[str], args, compile: bool = False, **build) -> float:
    """Steps per second of our loop: ``modules`` is M (the first M of the paper's six) or a list of
    module names; ``build`` overrides ``CRAIL.build`` arguments (beta 0.05 and bc_coef 0.1 by default)."""
    names = list(SUBSETS[modules]) if isinstance(modules, int) else list(modules)
    env = make_env("halfcheetah", seed=0)
    crail = CRAIL.build(names, 17, env.full_action_spec["action"], **{"beta": 0.05, "bc_coef": 0.1, **build},
                        seq_len=args.seq_len, compile=compile, bc_states=args.bc_states, device=args.device)
    # the recipe's sampler: T stored steps serve REINFORCE (the slice sampler would wait for K * T)
    transitions, sequences = make_replay_buffers(100_000, args.batch, args.num_sequences, args.seq_len,
                                                 sequence_sampler="window", device=args.device)
    def update():
        crail.update(transitions.sample(), sample_sequences(sequences) if crail.needs("sequences") else None)

    before = {}
    sps = _loop(env, crail.mixture, transitions, update, args, on_start=lambda: before.update(
        {n: m.num_updates for n, m in crail.modules.items()}))
    idle = [n for n, m in crail.modules.items() if m.num_updates == before[n]]
    if idle:
        raise RuntimeError(f"modules {idle} were not updated in the timed frames; raise --warmup above T={args.seq_len}.")
    return sps


def update_throughput(m: int, args) -> dict[str, float]:
    """One update of M modules alone: its FLOPs (counted at dispatch), and its median ms eager
    and, with ``--compile``, compiled, interleaved on the same batches."""
    from bench_losses import synchronize, update_flops

    env = make_env("halfcheetah", seed=0)
    learners = {"eager": False, **({"compiled": True} if args.compile else {})}
    crails = {k: CRAIL.build(list(SUBSETS[m]), 17, env.full_action_spec["action"], beta=0.05, bc_coef=0.1,
                             seq_len=args.seq_len, compile=c, bc_states=args.bc_states, device=args.device)
              for k, c in learners.items()}
    transitions, sequences = make_replay_buffers(100_000, args.batch, args.num_sequences, args.seq_len,
                                                 sequence_sampler="window", device=args.device)
    collector = make_collector(env, crails["eager"].mixture, args.frames_per_batch, args.warmup, args.device)
    for data in collector:
        transitions.extend(data.reshape(-1))
    collector.shutdown()
    batches = [(transitions.sample(), sample_sequences(sequences)) for _ in range(4)]
    if crails["eager"].needs("sequences") and any(s is None for _, s in batches):
        raise RuntimeError(f"no sequences to sample after {args.warmup} frames; raise --warmup above T={args.seq_len}.")
    flops = update_flops(lambda b: crails["eager"].update(*b), batches[0])
    times = {k: [] for k in crails}
    for _ in range(2):  # untimed: compilation
        for c in crails.values():
            c.update(*batches[0])
    for i in range(args.update_reps):
        for k, c in crails.items():
            synchronize(args.device)
            t0 = time.perf_counter()
            c.update(*batches[i % len(batches)])
            synchronize(args.device)
            times[k].append(time.perf_counter() - t0)
    return {"gflop": flops / 1e9, **{k: median(v) * 1e3 for k, v in times.items()}}


def torchrl_sac_loop(args, compile: bool = False, num_cells: Sequence[int] = (400, 300)) -> float:
    """Steps per second of the reference loop: torchrl's ``SACLoss`` (v2, two Q networks) on
    ``num_cells`` networks (the paper's (400, 300) by default; torchrl's SAC recipe has (256, 256))."""
    env = make_env("halfcheetah", seed=0)
    spec = env.full_action_spec["action"]
    actor_net = nn.Sequential(MLP(in_features=17, out_features=12, num_cells=list(num_cells), activation_class=nn.ReLU),
                              NormalParamExtractor())
    # the bounds as tensors on the device, as torchrl's SAC recipe gives them (numbers would be copied to it in every call)
    bounds = {"low": spec.space.low.to(args.device), "high": spec.space.high.to(args.device)}
    actor = ProbabilisticActor(TensorDictModule(actor_net, ["observation"], ["loc", "scale"]), in_keys=["loc", "scale"],
                               spec=spec, distribution_class=TanhNormal, distribution_kwargs=bounds, return_log_prob=True)
    q = ValueOperator(MLP(in_features=23, out_features=1, num_cells=list(num_cells), activation_class=nn.ReLU),
                      in_keys=["observation", "action"])
    loss = SACLoss(actor.to(args.device), q.to(args.device))
    loss.make_value_estimator(gamma=0.99)
    updater = SoftUpdate(loss, tau=0.005)
    opt = torch.optim.Adam(loss.parameters(), lr=3e-4)
    transitions, _ = make_replay_buffers(100_000, args.batch, 1, 1, device=args.device)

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


def make_collector(env, policy, frames_per_batch: int, total_frames: int, device) -> Collector:
    """The recipe's collector: the env on the CPU; the policy, and the data it stores, on ``device``."""
    return Collector(env, policy, frames_per_batch=frames_per_batch, total_frames=total_frames,
                     env_device="cpu", policy_device=device, storing_device=device)


def _loop(env, policy, transitions, update, args, on_start=None) -> float:
    """Steps per second over ``args.frames`` frames, after ``args.warmup`` frames
    (``on_start()`` is called when the timing starts); with ``args.max_seconds``, the timing
    also stops after the first batch that ends past that many seconds."""
    collector = make_collector(env, policy, args.frames_per_batch, args.warmup + args.frames, args.device)
    budget, seen, t0 = 0.0, 0, None
    for data in collector:
        transitions.extend(data.reshape(-1))
        seen += data.numel()
        budget += data.numel() * args.updates_per_frame
        while budget >= 1:
            budget -= 1
            update()
        if t0 is None and seen >= args.warmup:
            if on_start is not None:
                on_start()
            t0, start = time.perf_counter(), seen
        elif t0 is not None and args.max_seconds is not None and time.perf_counter() - t0 > args.max_seconds:
            break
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
    parser.add_argument("--compile", action="store_true", help="also run our loop with compile=True")
    parser.add_argument("--compile-reference", action="store_true", help="also run the torchrl loop with a compiled loss")
    parser.add_argument("--rounds", type=int, default=1,
                        help="repeats; each run is paired with a reference run next to it (0: no loops, only --update-reps)")
    parser.add_argument("--bc-states", type=int, default=None,
                        help="CRAIL.build(bc_states=...): the BC term at that many states of each batch (default: all)")
    parser.add_argument("--update-reps", type=int, default=0,
                        help="also time this many updates of the largest M alone, against the matmul peak")
    parser.add_argument("--device", default="cpu",
                        help="networks, replay storage and updates: cpu or cuda (the envs stay on the CPU)")
    parser.add_argument("--max-seconds", type=float, default=None,
                        help="stop timing a loop after the first batch past this many seconds (default: all --frames)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(not args.keep_denormals)  # as the recipe does
    torch.manual_seed(0)
    configs = [(m, False) for m in args.modules] + ([(m, True) for m in args.modules] if args.compile else [])
    # A shared machine drifts over minutes: every run is timed right after a
    # reference run, and the cost is the median over rounds of those paired ratios.
    sps = {c: [] for c in configs}
    ratios = {c: [] for c in configs}
    refs, refs_compiled = [], []
    for _ in range(args.rounds):
        for m, compiled in configs:
            ref = torchrl_sac_loop(args)
            refs.append(ref)
            sps[m, compiled].append(crail_loop(m, args, compile=compiled))
            ratios[m, compiled].append(ref / sps[m, compiled][-1])
        if args.compile_reference:
            refs_compiled.append(torchrl_sac_loop(args, compile=True))
    if not args.rounds:  # --rounds 0: only the update alone (--update-reps)
        configs, ratios = [], {}
    print(f"HalfCheetah-v5, {args.updates_per_frame} updates/frame, batch {args.batch}, T={args.seq_len}, "
          f"K={args.num_sequences}, {args.threads} thread(s), {args.frames} timed frames, "
          f"flush denormals={not args.keep_denormals}, {args.rounds} round(s), bc_states={args.bc_states}")
    if refs:
        print(f"torchrl SACLoss single-module loop: median {median(refs):.1f} steps/s, range {min(refs):.1f} to {max(refs):.1f}")
    if refs_compiled:
        print(f"torchrl SACLoss single-module loop, compiled loss: median {median(refs_compiled):.1f} steps/s")
    print(f"{'M':>3}  {'modules':<62}{'compiled':>9}{'steps/s':>9}{'cost vs torchrl SAC (median, range)':>38}")
    for (m, compiled), r in ratios.items():
        print(f"{m:>3}  {', '.join(SUBSETS[m]):<62}{'yes' if compiled else 'no':>9}{median(sps[m, compiled]):>9.1f}"
              f"{median(r):>17.2f}x ({min(r):.2f} to {max(r):.2f})")
    if args.update_reps:
        from bench_losses import matmul_peak_gflops

        m = max(args.modules)
        u = update_throughput(m, args)
        peak = matmul_peak_gflops(device=args.device)["256x400x300"]
        print(f"\none update of the {m} modules, alone ({args.update_reps} interleaved reps, median); "
              f"float32 matmul peak at 256x400x300 in this run: {peak:.0f} GFLOP/s")
        for k, ms in u.items():
            if k != "gflop":
                achieved = u["gflop"] / (ms / 1e3)
                print(f"  {k:<9} {u['gflop']:.2f} GFLOP, {ms:.1f} ms -> {achieved:.0f} GFLOP/s = {achieved / peak:.0%} of the peak")


if __name__ == "__main__":
    main()
