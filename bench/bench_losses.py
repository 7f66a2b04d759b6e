"""Time one update of each CRAIL loss against torchrl's own SACLoss / DDPGLoss.

One update = forward, backward of the summed ``loss_*`` terms, one Adam step.
Ours and torchrl's run on identical networks and the same batch, interleaved
in one process, so machine noise hits both; we print medians and the ratio.

    python bench/bench_losses.py --batch 256 --reps 50

    python bench/bench_losses.py --reps 50 --compile   # also both NN x SAC losses compiled

Targets: SACBCLoss at bc_coef=0 at least 1.8x faster than torchrl's SACLoss
with the same number of Q networks (1 and 2) eagerly and 2.2x compiled, and at
least 50 % (eager) and 60 % (compiled) of the float32 matmul peak measured in
the same run.
It also prints the achieved GFLOP/s of the NN x SAC update (FLOPs counted by
``torch.utils.flop_counter``) against the float32 matmul peak measured in the
same run at the paper's layer sizes.
"""
from __future__ import annotations

import argparse
import copy
import statistics
import time
import warnings

import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.objectives import DDPGLoss, SACLoss

from crail_torchrl.modules import make_actor, make_critic
from crail_torchrl.learner.module import compile_per_instance
from crail_torchrl.objectives import DDPGBCLoss, ISReinforceLoss, SACBCLoss, add_bc_targets

warnings.filterwarnings("ignore")

OBS, ACT = 17, 6  # HalfCheetah
SPEC = Bounded(-1.0, 1.0, (ACT,))


def batch(n: int) -> TensorDict:
    return TensorDict(
        {
            "observation": torch.randn(n, OBS),
            "action": torch.rand(n, ACT) * 2 - 1,
            "action_log_prob": torch.randn(n),
            ("next", "observation"): torch.randn(n, OBS),
            ("next", "reward"): torch.randn(n, 1),
            ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
        },
        [n],
    )


class Update:
    """One update of ``loss``: its summed ``loss_*`` terms (compiled whole with ``compile=True``),
    backward, one fused Adam step (the same optimiser for every side), then ``updater.step()``
    (a target-network updater such as ``SoftUpdate``) if one is given.

    On a CUDA device the optimiser is ``capturable``, so that the whole update can be
    captured in a CUDA graph (``tensordict.nn.CudaGraphModule``)."""

    def __init__(self, loss, compile: bool = False, updater=None):
        self.loss = loss
        cuda = next(loss.parameters()).device.type == "cuda"
        self.opt = torch.optim.Adam(loss.parameters(), lr=1e-4, fused=True, capturable=cuda)
        self.updater = updater
        self.total = compile_per_instance(self._total) if compile else self._total

    def _total(self, data):
        out = self.loss(data)
        return sum(v for k, v in out.items() if k.startswith("loss_"))

    def __call__(self, data):
        total = self.total(data)
        self.opt.zero_grad(set_to_none=True)
        total.backward()
        self.opt.step()
        if self.updater is not None:
            self.updater.step()


make_update = Update


def with_bc_targets(update, policy):
    """``update`` on the batch with BC targets drawn from ``policy`` first, as the learner draws them."""
    return lambda data: update(add_bc_targets(data, policy))


def synchronize(device: torch.device | str | None) -> None:
    """Waits for the work queued on ``device`` (a CUDA device; nothing to wait for on the CPU, or
    for ``None``, the device of a tensordict that has none)."""
    if device is not None and torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def time_pair(fns: dict, data, reps: int, warmup: int = 5) -> dict:
    """Median ms of each ``fn(batch)`` over ``reps`` interleaved calls, each on a fresh copy of ``data``
    (on a CUDA device, the time until the device has finished)."""
    for fn in fns.values():
        for _ in range(warmup):
            fn(data.clone())
    times = {k: [] for k in fns}
    for _ in range(reps):
        for k, fn in fns.items():  # interleaved
            d = data.clone()
            synchronize(data.device)
            t0 = time.perf_counter()
            fn(d)
            synchronize(data.device)
            times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) * 1e3 for k, v in times.items()}


MATMUL_SHAPES = {"256x400x300": (256, 400, 300), "1024x1024x1024": (1024, 1024, 1024)}


def matmul_peak_gflops(reps: int = 200, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32,
                       shapes: dict[str, tuple[int, int, int]] | None = None, per_timing: int | None = None) -> dict[str, float]:
    """Median matmul throughput, by default in float32 at the shapes of a (400, 300) layer, batch 256, and at 1024^3.

    Each timing covers ``per_timing`` products back to back (default: 1 on the CPU, 50 on a CUDA
    device, timed until the device has finished them, so that launch latency does not count);
    shapes of a billion multiply-adds or more get ``reps // 10`` timings.
    """
    per_timing = per_timing or (50 if torch.device(device).type == "cuda" else 1)
    out = {}
    for name, (m, k, n) in (shapes or MATMUL_SHAPES).items():
        a, b = torch.randn(m, k, device=device, dtype=dtype), torch.randn(k, n, device=device, dtype=dtype)
        for _ in range(10):
            a @ b
        ts = []
        for _ in range(reps if m * k * n < 1e9 else max(2, reps // 10)):
            synchronize(device)
            t0 = time.perf_counter()
            for _ in range(per_timing):
                a @ b
            synchronize(device)
            ts.append((time.perf_counter() - t0) / per_timing)
        out[name] = 2 * m * k * n / statistics.median(ts) / 1e9
    return out


def update_flops(update, data) -> int:
    """FLOPs of one update, by torch's FLOP formulas (matmuls, convolutions), counted at dispatch.

    ``FlopCounterMode`` itself cannot be used: its module tracker tests
    tensordicts for truth, which tensordict forbids.
    """
    from torch.utils._python_dispatch import TorchDispatchMode
    from torch.utils.flop_counter import flop_registry

    class Count(TorchDispatchMode):
        total = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            kwargs = kwargs or {}
            out = func(*args, **kwargs)
            formula = flop_registry.get(func._overloadpacket)
            if formula is not None:
                Count.total += formula(*args, **kwargs, out_val=out)
            return out

    with Count():
        update(data.clone() if hasattr(data, "clone") else data)
    return Count.total


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256, help="transitions per update")
    parser.add_argument("--reps", type=int, default=50, help="timed updates per loss")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--compile", action="store_true", help="also time both NN x SAC losses under torch.compile")
    parser.add_argument("--keep-denormals", action="store_true", help="do not flush denormal floats to zero")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(not args.keep_denormals)  # as the recipe does
    torch.manual_seed(0)
    data = batch(args.batch)
    rows, flops, compiled = [], {}, []
    for preset in ("NN", "RBF"):
        actor = make_actor(preset, "stochastic", OBS, SPEC)
        q, v = make_critic(preset, "Q", OBS, ACT), make_critic(preset, "V", OBS)
        behaviour = make_actor(preset, "stochastic", OBS, SPEC)
        for version, vnet in (("v1", v), ("v2", None)):
            for nq in (1, 2):  # the paper's one Q network, torchrl's default two
                def nets(actor=actor, q=q, vnet=vnet):  # fresh copies of the same networks, for each side
                    return copy.deepcopy(actor), copy.deepcopy(q), copy.deepcopy(vnet)

                fns = {
                    "torchrl": make_update(SACLoss(*nets(), num_qvalue_nets=nq)),
                    "ours_bc0": make_update(SACBCLoss(*nets(), num_qvalue_nets=nq, bc_coef=0.0)),
                    "ours_bc1": with_bc_targets(make_update(SACBCLoss(*nets(), num_qvalue_nets=nq, bc_coef=1.0)), behaviour),
                }
                if args.compile and preset == "NN":  # the whole loss under torch.compile, each side
                    fns["torchrl_c"] = make_update(SACLoss(*nets(), num_qvalue_nets=nq), compile=True)
                    fns["ours_c"] = make_update(SACBCLoss(*nets(), num_qvalue_nets=nq, bc_coef=0.0), compile=True)
                t = time_pair(fns, data, args.reps)
                rows.append((f"SAC {version} {preset} Q{nq}", t["torchrl"], t["ours_bc0"], t["ours_bc1"]))
                if "ours_c" in t:
                    compiled.append((f"SAC {version} {preset} Q{nq}", t["torchrl"], t["torchrl_c"], t["ours_c"]))
                if preset == "NN":  # FLOPs counted on torchrl's computation
                    flops[f"{version} Q{nq}"] = (update_flops(fns["torchrl"], data), t["torchrl"], t["ours_bc0"], t.get("ours_c"))
        dactor = make_actor(preset, "deterministic", OBS, SPEC)
        def nets(dactor=dactor, q=q):
            return copy.deepcopy(dactor), copy.deepcopy(q)

        fns = {
            "torchrl": make_update(DDPGLoss(*nets())),
            "ours_bc0": make_update(DDPGBCLoss(*nets(), bc_coef=0.0)),
            "ours_bc1": with_bc_targets(make_update(DDPGBCLoss(*nets(), bc_coef=1.0)), behaviour),
        }
        t = time_pair(fns, data, args.reps)
        rows.append((f"DDPG {preset}", t["torchrl"], t["ours_bc0"], t["ours_bc1"]))
        # REINFORCE has no torchrl twin; the same number of transitions as [8, batch / 8] sequences
        seq = batch(args.batch).reshape(8, -1)
        fns = {
            "ours_bc0": make_update(ISReinforceLoss(copy.deepcopy(actor), copy.deepcopy(v))),
            "ours_bc1": with_bc_targets(make_update(ISReinforceLoss(copy.deepcopy(actor), copy.deepcopy(v), bc_coef=1.0)),
                                        behaviour),
        }
        t = time_pair(fns, seq, args.reps)
        rows.append((f"ISReinforce {preset}", float("nan"), t["ours_bc0"], t["ours_bc1"]))

    print(f"batch {args.batch}, {args.reps} interleaved reps, {args.threads} thread(s), torch {torch.__version__}")
    print("ratio: ours / torchrl time (below 1: ours is faster; 1 / ratio is the speed-up)")
    print(f"{'loss':<20}{'torchrl ms':>11}{'ours bc=0':>11}{'ratio':>8}{'ours bc=1':>11}{'ratio':>8}")
    for name, ref, bc0, bc1 in rows:
        print(f"{name:<20}{ref:>11.2f}{bc0:>11.2f}{bc0 / ref:>8.3f}{bc1:>11.2f}{bc1 / ref:>8.3f}")
    if compiled:
        print("\ncompiled (torch.compile of the whole loss; speed-up of ours against torchrl's eager and compiled loss)")
        print(f"{'loss':<20}{'torchrl ms':>11}{'compiled':>10}{'ours c.':>10}{'vs eager':>10}{'vs comp.':>10}")
        for name, ref, ref_c, ours_c in compiled:
            print(f"{name:<20}{ref:>11.2f}{ref_c:>10.2f}{ours_c:>10.2f}{ref / ours_c:>9.2f}x{ref_c / ours_c:>9.2f}x")
    peak = matmul_peak_gflops()
    print("\nfloat32 matmul peak: " + ", ".join(f"{k} {v:.0f} GFLOP/s" for k, v in peak.items()))
    for version, (n, ms_ref, ms, ms_c) in flops.items():
        for who, t in (("torchrl", ms_ref), ("ours bc=0", ms), ("ours compiled", ms_c)):
            if t is None:
                continue
            achieved = n / (t / 1e3) / 1e9
            print(f"NN x SAC {version} update, {who}: {n / 1e9:.2f} GFLOP (torchrl's), {t:.2f} ms -> {achieved:.0f} GFLOP/s "
                  f"= {achieved / peak['256x400x300']:.0%} of the matmul peak at 256x400x300")


if __name__ == "__main__":
    main()
