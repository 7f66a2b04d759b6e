"""One machine's report: its matmul peak, one SAC update against torchrl's, and the training loops, in one run.

Everything below is measured in one process, on ``--device`` (a GPU where CUDA is available,
else the CPU); the envs always run on the CPU.

- **peak**: the matmul rate in float32 (on a GPU also TF32 and bfloat16) at the shape of a
  (400, 300) layer at batch 256 and at a large square shape.
- **(a) one update** of an NN x SAC module at ``bc_coef = 0``: ours (``SACBCLoss``) against
  torchrl's ``SACLoss`` on copies of the same networks and the same batch, for the paper's SAC
  (``sac-nn``: one Q network, a V network, (400, 300)) and the modern SAC (``sac2-nn256``: two Q
  networks, (256, 256)), each as ``CRAIL.build`` makes it. One update is the loss, its backward,
  a fused Adam step and the soft target update. Modes: ``eager``; ``cudagraphs``, the whole
  update captured in one CUDA graph (tensordict's ``CudaGraphModule``, LeanRL's pattern);
  ``compiled``, the loss under ``torch.compile``; ``compiled+cudagraphs``, that compiled update
  captured. Median ms over interleaved reps; speed-up = torchrl's ms / ours. On a GPU
  torchrl's actor gets its ``TanhNormal`` bounds as tensors on the device, as torchrl's SAC
  recipe builds them: a bound given as a number becomes a host-to-device copy in every call,
  which costs time and which a CUDA graph cannot capture.
- **(b) the modern SAC module's loop**: ``sac2-nn256`` alone (bc_coef = 0, the recipe's
  ``experiment=single``) on HalfCheetah-v5, the policy, the replay buffer and one update per
  step on the device; frames/s, paired with torchrl's ``SACLoss`` loop on (256, 256) networks,
  with LeanRL's published H100 figures beside it.
- **(c) the six-module loop**: the paper's six modules with the recipe's defaults (T = 300,
  K = 4, one update of every module per step), paired with torchrl's loop on (400, 300)
  networks; frames/s and its cost against (b) and against torchrl's loop.

    python bench/device_report.py --out runs/device                 # everything that fits in --budget-s
    python bench/device_report.py --device cpu --tiny --out runs/device_cpu   # small, on the CPU, in seconds

The loops come from ``bench_scaling.py`` and the update pieces from ``bench_losses.py``. The
report starts no part, and compiles no update, that would not fit in the time left
(``--budget-s``, counted from the start of the process, imports included) and says what it
skipped; a part still running when the budget runs out is stopped, and a part that fails prints
its error; the others go on. ``device_report.json`` and ``device_report.csv`` under ``--out`` are rewritten
after every part, so a run stopped from outside keeps what it measured.
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import csv
import json
import logging
import math
import os
import platform
import signal
import time
import traceback
import warnings
from pathlib import Path
from typing import Any, Callable, Iterator

import torch
import yaml
from tensordict.nn import CudaGraphModule, ProbabilisticTensorDictModule
from torchrl.data import PrioritizedSampler
from torchrl.objectives import LossModule, SACLoss, SoftUpdate

from bench_losses import ACT, OBS, SPEC, Update, batch, matmul_peak_gflops, synchronize, time_pair, update_flops
from bench_scaling import crail_loop, torchrl_sac_loop
from crail_torchrl.learner.crail import SAC2_DEFAULTS
from crail_torchrl.modules import make_actor, make_critic
from crail_torchrl.objectives import SACBCLoss

warnings.filterwarnings("ignore")
for library in ("torchrl", "tensordict"):  # their INFO lines (storage created, CUDA graph set up) drown the report
    logging.getLogger(library).setLevel(logging.WARNING)
ROOT = Path(__file__).resolve().parents[1]

# LeanRL's SAC (HalfCheetah-v4, (256, 256) networks, models on one H100, the env on the CPU),
# frames/s from its README: published figures, not measured here
LEANRL_SAC_H100 = {"CleanRL": 127.0, "LeanRL eager": 130.0, "LeanRL compile": 255.0, "LeanRL compile + CUDA graphs": 725.0}

# the two SAC modules of (a), as CRAIL.build makes "sac-nn" and "sac2-nn256"
SAC_MODULES: dict[str, dict[str, Any]] = {
    "sac-nn": {"preset": "NN", "actor": "stochastic", "value_network": True, "loss": {"num_qvalue_nets": 1}},
    "sac2-nn256": {"preset": "NN256", "actor": "state_dependent", "value_network": False, "loss": dict(SAC2_DEFAULTS)},
}
MODES = ("eager", "cudagraphs", "compiled", "compiled+cudagraphs")
PARTS = ("peak", "updates_eager", "loop_single", "loop_six", "updates_cudagraphs", "updates_compiled", "loop_single_compiled")
SIDES = ("torchrl", "ours")


# ---------------------------------------------------------------- settings
def recipe_defaults() -> dict[str, Any]:
    """What the six-module loop takes from the recipe's defaults (``recipes/config/config.yaml``,
    ``experiment=crail``): the modules, the ``CRAIL.build`` arguments and the loop's sizes."""
    config = yaml.safe_load((ROOT / "recipes" / "config" / "config.yaml").read_text())
    experiment = yaml.safe_load((ROOT / "recipes" / "config" / "experiment" / "crail.yaml").read_text())
    agent = config["agent"]
    by_module = {"lr": agent["lr"], "max_grad_norm": agent["max_grad_norm"]}  # keys sac_rbf -> "sac-rbf", as the recipe
    build = {
        "beta": agent["beta"], "bc_coef": agent["bc_coef"], "gamma": agent["gamma"], "tau": agent["tau"],
        "exploration_scale": agent["exploration_scale"], "mixing_value": agent["mixing_value"],
        "sac_kwargs": {"num_qvalue_nets": agent["num_qvalue_nets"]},
        "reinforce_kwargs": {"weighting": agent["weighting"], "truncation": agent["truncation"], "value_loss": agent["value_loss"]},
        **{name: {k.replace("_", "-"): v for k, v in table.items()} for name, table in by_module.items()},
    }
    return {
        "modules": list(experiment["modules"]), "build": build, "seq_len": agent["seq_len"],
        "num_sequences": agent["num_sequences"], "bc_states": agent["bc_states"], "batch": config["buffer"]["batch_size"],
        "frames_per_batch": config["collector"]["frames_per_batch"], "updates_per_frame": config["collector"]["updates_per_frame"],
    }


def sizes(args: argparse.Namespace) -> dict[str, Any]:
    """Reps and frames: full on a GPU, fewer on the CPU, a few with ``--tiny``."""
    cuda = torch.device(args.device).type == "cuda"
    if args.tiny:
        return {"batch": 32, "reps": 3, "warm_calls": 2, "matmul_reps": 10, "fpb": 10, "single_warmup": 20,
                "single_frames": 20, "six_warmup": 30, "six_frames": 20, "seq_len": 20, "num_sequences": 2}
    return {"batch": args.batch, "reps": 100 if cuda else 20, "warm_calls": 6, "matmul_reps": 20 if cuda else 100,
            "fpb": None, "single_warmup": 300, "single_frames": 20_000, "six_warmup": None, "six_frames": 5_000,
            "seq_len": None, "num_sequences": None}


# ---------------------------------------------------------------- the report
class Report:
    """Every part's status and figures; printed as it goes, saved as JSON and CSV after every part."""

    def __init__(self, out: Path | None, budget_s: float) -> None:
        self.out, self.budget_s, self.t0 = out, budget_s, time.monotonic() - process_age_s()
        self.data: dict[str, Any] = {"parts": {}}
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)

    def elapsed(self) -> float:
        return time.monotonic() - self.t0

    def left(self) -> float:
        return self.budget_s - self.elapsed()

    def run(self, part: str, needs_s: float, fn: Callable[[], dict[str, Any]], skip: str | None = None) -> dict[str, Any] | None:
        """Runs ``fn`` as ``part`` unless ``skip`` says why not or fewer than ``needs_s`` seconds are left
        (a part that needs 0 s always runs)."""
        if skip is None and needs_s > 0 and self.left() < needs_s:
            skip = f"{self.left():.0f} s of the {self.budget_s:.0f} s budget left, this part needs about {needs_s:.0f} s"
        print(f"\n== {part} ({self.elapsed():.0f} s into the run)", flush=True)
        if skip is not None:
            print(f"   skipped: {skip}", flush=True)
            self.data["parts"][part] = {"status": "skipped", "reason": skip}
            self.save()
            return None
        t0 = time.monotonic()
        try:
            with deadline(self.left() if needs_s > 0 else None):
                result = fn()
        except OutOfTime as err:  # a compilation or a warm-up that ran past the budget; what it wrote stays
            print(f"   stopped: {err}", flush=True)
            self.data["parts"][part] = {"status": "stopped", "reason": str(err)}
            self.save()
            return None
        except Exception as err:  # one part's failure (a CUDA graph capture, say) must not cost the others
            traceback.print_exc()
            self.data["parts"][part] = {"status": "failed", "error": f"{type(err).__name__}: {err}".splitlines()[0][:500]}
            self.save()
            return None
        self.data["parts"][part] = {"status": "done", "seconds": round(time.monotonic() - t0, 1)}
        self.data[part] = result
        self.save()
        return result

    def save(self) -> None:
        if self.out is None:
            return
        self.data["elapsed_s"] = round(self.elapsed(), 1)
        tmp = self.out / "device_report.json.tmp"
        tmp.write_text(json.dumps(self.data, indent=1))
        tmp.replace(self.out / "device_report.json")
        with (self.out / "device_report.csv").open("w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["key", "value"])
            writer.writerows(flatten(self.data))


class OutOfTime(BaseException):
    """The budget ran out inside a part (a ``BaseException``, so that no ``except Exception`` inside the part
    takes it for that part's own failure and goes on)."""


@contextlib.contextmanager
def deadline(seconds: float | None) -> Iterator[None]:
    """Raises :class:`OutOfTime` in the block once ``seconds`` have passed (a timer signal, on Linux;
    ``None``: no limit)."""
    if seconds is None or not hasattr(signal, "setitimer"):
        yield
        return

    def out_of_time(signum: int, frame: Any) -> None:
        raise OutOfTime(f"the budget ran out after {seconds:.0f} s in this part")

    before = signal.signal(signal.SIGALRM, out_of_time)
    signal.setitimer(signal.ITIMER_REAL, max(seconds, 0.01))
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, before)


def process_age_s() -> float:
    """Seconds since this process started, imports included (Linux ``/proc``; 0 elsewhere)."""
    try:
        ticks = int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])  # field 22, starttime
        return float(Path("/proc/uptime").read_text().split()[0]) - ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return 0.0


def flatten(tree: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """``("a.b.c", leaf)`` for every leaf of nested dicts."""
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from flatten(v, f"{prefix}.{k}" if prefix else str(k))
    else:
        yield prefix, tree


def ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None or not b > 0 else a / b


# ---------------------------------------------------------------- the machine
def machine(args: argparse.Namespace) -> dict[str, Any]:
    import gymnasium
    import mujoco
    import numpy
    import tensordict
    import torchrl

    info: dict[str, Any] = {
        "device": args.device, "torch": torch.__version__, "cuda": torch.version.cuda, "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__, "gymnasium": gymnasium.__version__, "mujoco": mujoco.__version__,
        "numpy": numpy.__version__, "python": platform.python_version(), "cpu": cpu_model(), "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(), "float32_matmul_precision": torch.get_float32_matmul_precision(),
    }
    try:  # torchrl's C++ extension, built against one torch version: only prioritized replay needs it
        PrioritizedSampler(max_capacity=8, alpha=0.6, beta=0.4)
        info["torchrl_extension"] = "loaded"
    except Exception as err:
        info["torchrl_extension"] = f"not loaded ({type(err).__name__}: {str(err).splitlines()[0][:200]})"
    if torch.device(args.device).type == "cuda":
        props = torch.cuda.get_device_properties(args.device)
        info.update({"gpu": torch.cuda.get_device_name(args.device), "gpu_memory_gib": round(props.total_memory / 2**30, 1),
                     "multiprocessors": props.multi_processor_count, "capability": f"{props.major}.{props.minor}"})
    for k, v in info.items():
        print(f"   {k:<26}{v}")
    return info


def cpu_model() -> str:
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        return next(line.split(":", 1)[1].strip() for line in lines if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


# ---------------------------------------------------------------- the matmul peak
@contextlib.contextmanager
def float32_matmul_precision(precision: str) -> Iterator[None]:
    before = torch.get_float32_matmul_precision()
    torch.set_float32_matmul_precision(precision)
    try:
        yield
    finally:
        torch.set_float32_matmul_precision(before)


def peaks(args: argparse.Namespace, size: dict[str, Any]) -> dict[str, dict[str, float]]:
    """GFLOP/s by precision and shape; float32 is "highest" (no TF32), as the updates below run."""
    cuda = torch.device(args.device).type == "cuda"
    big = 8192 if cuda else 1024
    # products per timing: enough to hide launch latency at the small shape, few at the big one
    # (an 8192^3 float32 product takes about 20 ms on an H100)
    shapes = {"256x400x300": ((256, 400, 300), 50 if cuda else 1), f"{big}x{big}x{big}": ((big, big, big), 5 if cuda else 1)}
    precisions = [("float32", torch.float32, "highest")]
    if cuda:
        precisions += [("tf32", torch.float32, "high"), ("bfloat16", torch.bfloat16, "highest")]
    out = {}
    for name, dtype, precision in precisions:
        out[name] = {}
        with float32_matmul_precision(precision):
            for shape, (mkn, per_timing) in shapes.items():
                rate = matmul_peak_gflops(size["matmul_reps"], args.device, dtype, {shape: mkn}, per_timing)[shape]
                out[name][shape] = round(rate, 1)
        print(f"   {name:<10}" + ", ".join(f"{k} {v:,.0f} GFLOP/s" for k, v in out[name].items()), flush=True)
    return out


# ---------------------------------------------------------------- (a) one update
class UpdateBench:
    """Both sides of one SAC module, in every mode, on copies of the same networks and one batch.

    Variants are built on first use and kept, so that later phases time them again beside new
    ones; ``compiled+cudagraphs`` captures the same compiled update as ``compiled`` (one
    compilation for both). A compiled variant is built only while ``left()`` seconds exceed
    ``compile_estimate["s"]``, which the compilations seen so far update.
    """

    def __init__(self, module: str, args: argparse.Namespace, size: dict[str, Any], left: Callable[[], float],
                 compile_estimate: dict[str, float]) -> None:
        spec = SAC_MODULES[module]
        self.module, self.device, self.size = module, torch.device(args.device), size
        self.left, self.compile_estimate = left, compile_estimate
        self.nets = (
            make_actor(spec["preset"], spec["actor"], OBS, SPEC),
            make_critic(spec["preset"], "Q", OBS, ACT),
            make_critic(spec["preset"], "V", OBS) if spec["value_network"] else None,
        )
        self.data = batch(size["batch"]).to(self.device)
        self.variants: dict[str, Callable[..., Any]] = {}
        self.errors: dict[str, str] = {}
        self.first_call_s: dict[str, float] = {}
        self.gflop: dict[str, float] = {}

    def loss(self, side: str) -> LossModule:
        actor, q, v = (copy.deepcopy(n) for n in self.nets)
        kwargs = SAC_MODULES[self.module]["loss"]
        if side == "ours":
            loss: LossModule = SACBCLoss(actor, q, v, bc_coef=0.0, **kwargs)
            loss.check_inputs = False  # as CRAIL.build: the replay buffer checks the data it stores
        else:
            loss = SACLoss(actor, q, v, **kwargs)
        loss.to(self.device)
        loss.make_value_estimator(gamma=0.99)
        if side == "torchrl" and self.device.type == "cuda":  # its actor samples through TanhNormal: bounds on the device
            bounds = {"low": SPEC.space.low.to(self.device), "high": SPEC.space.high.to(self.device)}
            for module in loss.actor_network.modules():
                if isinstance(module, ProbabilisticTensorDictModule):
                    module.distribution_kwargs = {**module.distribution_kwargs, **bounds}
        return loss

    def update(self, side: str, compile: bool) -> Update:
        loss = self.loss(side)
        return Update(loss, compile=compile, updater=SoftUpdate(loss, tau=0.005))

    def variant(self, side: str, mode: str) -> Callable[..., Any]:
        name = f"{side}/{mode}"
        if name not in self.variants:
            if mode == "compiled+cudagraphs":
                step: Callable[..., Any] = CudaGraphModule(self.variant(side, "compiled"), in_keys=[], out_keys=[], warmup=3)
            elif mode == "cudagraphs":  # a copy of its own: the graph holds its parameters and optimiser state
                update = self.update(side, compile=False)
                step = CudaGraphModule(update, in_keys=[], out_keys=[], warmup=2)
            else:
                step = self.update(side, compile=mode == "compiled")
            self.variants[name] = step
        return self.variants[name]

    def time(self, modes: tuple[str, ...]) -> dict[str, Any]:
        """Median ms of every variant of ``modes``, interleaved; a variant that fails is reported, not timed."""
        fns = {}
        for mode in modes:
            for side in SIDES:
                name = f"{side}/{mode}"
                if name in self.errors:
                    continue
                if mode == "compiled+cudagraphs" and (f"{side}/compiled" in self.errors or f"{side}/compiled" not in self.variants):
                    self.errors[name] = f"skipped: needs {side}/compiled, which did not run"
                    print(f"   {name}: {self.errors[name]}", flush=True)
                    continue
                compiles = mode == "compiled" and name not in self.variants
                if compiles and self.left() < self.compile_estimate["s"]:
                    self.errors[name] = (f"skipped: {self.left():.0f} s left, a compilation takes about "
                                         f"{self.compile_estimate['s']:.0f} s here")
                    print(f"   {name}: {self.errors[name]}", flush=True)
                    continue
                try:
                    fn = self.variant(side, mode)
                    if name not in self.first_call_s:  # warm-up: compilation, CUDA graph capture
                        t0 = time.perf_counter()
                        fn(self.data.clone())
                        synchronize(self.device)
                        self.first_call_s[name] = round(time.perf_counter() - t0, 2)
                        if compiles:  # the next compilation should take about as long, with room to time it
                            self.compile_estimate["s"] = 1.3 * self.first_call_s[name] + 15
                        for _ in range(self.size["warm_calls"]):
                            fn(self.data.clone())
                        synchronize(self.device)
                    fns[name] = fn
                except Exception as err:
                    self.errors[name] = f"{type(err).__name__}: {err}".splitlines()[0][:300]
                    print(f"   {name}: failed, {self.errors[name]}", flush=True)
        for side in SIDES:  # FLOPs of one eager update, counted at dispatch
            if f"{side}/eager" in fns and side not in self.gflop:
                self.gflop[side] = round(update_flops(fns[f"{side}/eager"], self.data) / 1e9, 3)
        ms = time_pair(fns, self.data, self.size["reps"], warmup=0) if fns else {}
        return self.summary(modes, ms)

    def summary(self, modes: tuple[str, ...], ms: dict[str, float]) -> dict[str, Any]:
        eager_ref = ms.get("torchrl/eager")
        out = {
            "modes": list(modes), "batch": self.size["batch"], "reps": self.size["reps"],
            "ms": {k: round(v, 3) for k, v in ms.items()},
            "speedup_same_mode": {m: ratio(ms.get(f"torchrl/{m}"), ms.get(f"ours/{m}")) for m in modes},
            "speedup_vs_torchrl_eager": {k: ratio(eager_ref, v) for k, v in ms.items()},
            "gflop_per_update": dict(self.gflop), "first_call_s": dict(self.first_call_s), "errors": dict(self.errors),
            "cuda_graph_captured": self.device.type == "cuda",
        }
        print(f"   {self.module}, batch {self.size['batch']}, {self.size['reps']} interleaved reps (median ms per update)")
        print(f"   {'mode':<22}{'torchrl':>10}{'ours':>10}{'speed-up':>10}{'ours vs torchrl eager':>24}")
        for m in modes:
            t, o = ms.get(f"torchrl/{m}"), ms.get(f"ours/{m}")
            cells = [f"{x:>10.3f}" if x is not None else f"{'-':>10}" for x in (t, o)]
            same, best = out["speedup_same_mode"][m], ratio(eager_ref, o)
            print(f"   {m:<22}{''.join(cells)}{fmt_x(same):>10}{fmt_x(best):>24}")
        if not out["cuda_graph_captured"] and any("cudagraphs" in m for m in modes):
            print("   (no CUDA device: CudaGraphModule runs the update as it is, without a graph)")
        return out


def fmt_x(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}x"


def add_flop_rates(result: dict[str, Any], peak: dict[str, dict[str, float]] | None) -> None:
    """GFLOP/s of each timed variant and its share of the float32 peak measured in this run."""
    if not peak or not result.get("gflop_per_update"):
        return
    fp32 = peak["float32"]
    rates = {}
    for name, ms in result["ms"].items():
        gflop = result["gflop_per_update"].get(name.split("/")[0])
        if gflop:
            achieved = gflop / (ms / 1e3)
            rates[name] = {"gflop_s": round(achieved, 1), **{f"share_of_float32_{k}": round(achieved / v, 4) for k, v in fp32.items()}}
    result["flop_rates"] = rates
    for name, r in rates.items():
        shares = ", ".join(f"{v:.1%} of {k.removeprefix('share_of_float32_')}" for k, v in r.items() if k != "gflop_s")
        print(f"   {name:<30}{r['gflop_s']:>10,.1f} GFLOP/s = {shares} (float32 peak)")


# ---------------------------------------------------------------- (b), (c) the loops
def loop_args(args: argparse.Namespace, size: dict[str, Any], warmup: int, frames: int, **over: Any) -> argparse.Namespace:
    """The settings ``bench_scaling``'s loops read."""
    recipe = recipe_defaults()
    ns = argparse.Namespace(
        frames=frames, warmup=warmup, frames_per_batch=size["fpb"] or recipe["frames_per_batch"],
        updates_per_frame=recipe["updates_per_frame"], batch=size["batch"], seq_len=size["seq_len"] or recipe["seq_len"],
        num_sequences=size["num_sequences"] or recipe["num_sequences"], bc_states=recipe["bc_states"],
        device=args.device, max_seconds=args.loop_seconds,
    )
    for k, v in over.items():
        setattr(ns, k, v)
    return ns


def loop_single(args: argparse.Namespace, size: dict[str, Any], compile: bool = False) -> dict[str, Any]:
    ns = loop_args(args, size, size["single_warmup"], size["single_frames"])
    ref = torchrl_sac_loop(ns, compile=compile, num_cells=(256, 256))
    ours = crail_loop(["sac2-nn256"], ns, compile=compile, bc_coef=0.0)
    out = {"frames_per_s": round(ours, 2), "torchrl_sac_256x256_frames_per_s": round(ref, 2),
           "ours_vs_torchrl": ratio(ours, ref), "compiled": compile, "warmup_frames": ns.warmup,
           "frames_per_batch": ns.frames_per_batch, "batch": ns.batch, "leanrl_h100_published": LEANRL_SAC_H100}
    print(f"   sac2-nn256 alone{' (compiled)' if compile else ''}: {ours:,.1f} frames/s; torchrl SACLoss loop (256, 256): "
          f"{ref:,.1f} frames/s (ours / torchrl {ours / ref:.2f})")
    print("   LeanRL's SAC, published, on an H100 (not measured here): "
          + ", ".join(f"{k} {v:.0f}" for k, v in LEANRL_SAC_H100.items()) + " frames/s")
    return out


def loop_six(args: argparse.Namespace, size: dict[str, Any], single: dict[str, Any] | None) -> dict[str, Any]:
    recipe = recipe_defaults()
    warmup = size["six_warmup"] or recipe["seq_len"] + recipe["frames_per_batch"]  # REINFORCE needs T stored steps
    ns = loop_args(args, size, warmup, size["six_frames"])
    ref = torchrl_sac_loop(ns)
    six = crail_loop(recipe["modules"], ns, **recipe["build"])
    single_fps = single["frames_per_s"] if single else None
    out = {"modules": recipe["modules"], "frames_per_s": round(six, 2), "torchrl_sac_400x300_frames_per_s": round(ref, 2),
           "cost_vs_torchrl": ratio(ref, six), "cost_vs_single": ratio(single_fps, six), "seq_len": ns.seq_len,
           "num_sequences": ns.num_sequences, "warmup_frames": ns.warmup, "batch": ns.batch}
    print(f"   six modules (T={ns.seq_len}, K={ns.num_sequences}): {six:,.1f} frames/s; torchrl SACLoss loop (400, 300): "
          f"{ref:,.1f} frames/s, cost {fmt_x(out['cost_vs_torchrl'])}; against the single sac2-nn256 loop: "
          f"{fmt_x(out['cost_vs_single'])}")
    return out


# ---------------------------------------------------------------- main
def parse(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu",
                        help="networks, replay storage and updates (the envs stay on the CPU); default: cuda if available")
    parser.add_argument("--out", type=Path, default=None, help="folder for device_report.json and device_report.csv")
    parser.add_argument("--budget-s", type=float, default=330.0, help="wall-clock budget of the run, from the start of the process")
    parser.add_argument("--tiny", action="store_true", help="a few reps and frames: every part in seconds (for a test)")
    parser.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS), metavar="PART",
                        help=f"the parts to run, always in this order (default: all): {', '.join(PARTS)}; the machine's "
                             "description is always printed")
    parser.add_argument("--compile", action=argparse.BooleanOptionalAction, default=None,
                        help="the compiled parts (default: on a CUDA device, and not with --tiny)")
    parser.add_argument("--batch", type=int, default=256, help="transitions per SAC update")
    parser.add_argument("--loop-seconds", type=float, default=15.0, help="timed seconds of each loop at most, after its warm-up")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--seed", type=int, default=0, help="torch seed")
    args = parser.parse_args(argv)
    if args.compile is None:
        args.compile = torch.device(args.device).type == "cuda" and not args.tiny
    return args


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse(argv)
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # as the recipe does
    torch.manual_seed(args.seed)
    size = sizes(args)
    report = Report(args.out, args.budget_s)
    report.data["settings"] = {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}
    cuda = torch.device(args.device).type == "cuda"
    no_compile = None if args.compile else "compiled parts are off (--no-compile, or --tiny, or no CUDA device)"

    def skip(part: str, reason: str | None = None) -> str | None:
        return reason if part in args.parts else "not in --parts"

    report.run("machine", 0, lambda: machine(args))
    peak = report.run("peak", 10, lambda: peaks(args, size), skip=skip("peak"))
    compile_estimate = {"s": 60.0 if cuda else 300.0}  # seconds one compilation needs, updated as they happen
    benches = {m: UpdateBench(m, args, size, report.left, compile_estimate) for m in SAC_MODULES}

    def updates(part: str, modes: tuple[str, ...]) -> dict[str, Any]:
        out = report.data.setdefault(part, {})  # module by module: a part stopped by the budget keeps the modules it finished
        for module, bench in benches.items():
            out[module] = bench.time(modes)
            add_flop_rates(out[module], peak)
            report.save()
        return out

    report.run("updates_eager", 20, lambda: updates("updates_eager", ("eager",)), skip=skip("updates_eager"))
    single = report.run("loop_single", 2 * args.loop_seconds + 30, lambda: loop_single(args, size), skip=skip("loop_single"))
    report.run("loop_six", 2 * args.loop_seconds + 60, lambda: loop_six(args, size, single), skip=skip("loop_six"))
    # CUDA graphs after the loops: a failed capture must not cost (b) and (c)
    report.run("updates_cudagraphs", 20, lambda: updates("updates_cudagraphs", ("eager", "cudagraphs")), skip=skip("updates_cudagraphs"))
    report.run("updates_compiled", compile_estimate["s"], lambda: updates("updates_compiled", MODES),
               skip=skip("updates_compiled", no_compile))
    report.run("loop_single_compiled", 2 * args.loop_seconds + 2 * compile_estimate["s"] + 30,
               lambda: loop_single(args, size, compile=True), skip=skip("loop_single_compiled", no_compile))
    summary(report)
    return report.data


def summary(report: Report) -> None:
    data = report.data
    print(f"\n== summary ({report.elapsed():.0f} s)")
    info = data.get("machine", {})
    print(f"   {info.get('gpu', info.get('cpu'))}; torch {info.get('torch')}, torchrl {info.get('torchrl')}, "
          f"tensordict {info.get('tensordict')}")
    for part, status in data["parts"].items():
        why = status.get("reason") or status.get("error")
        print(f"   {part:<24}{status['status']}" + (f": {why}" if why else ""))
    for part in ("updates_compiled", "updates_cudagraphs", "updates_eager"):  # the fullest table of (a)
        if part in data:
            for module, r in data[part].items():
                best = {k: v for k, v in r["speedup_vs_torchrl_eager"].items() if k.startswith("ours/") and v
                        and (r["cuda_graph_captured"] or "cudagraphs" not in k)}  # no graph on the CPU: not a mode of its own
                if best:
                    k = max(best, key=lambda name: best[name])
                    print(f"   (a) {module}: torchrl eager {r['ms'].get('torchrl/eager', math.nan):.3f} ms; "
                          f"fastest of ours {k} {r['ms'][k]:.3f} ms ({best[k]:.2f}x)")
            break
    if "loop_single" in data:
        print(f"   (b) sac2-nn256 loop {data['loop_single']['frames_per_s']:,.1f} frames/s "
              f"(LeanRL's published H100 figure with compile + CUDA graphs: {LEANRL_SAC_H100['LeanRL compile + CUDA graphs']:.0f})")
    if "loop_six" in data:
        r = data["loop_six"]
        print(f"   (c) six-module loop {r['frames_per_s']:,.1f} frames/s: {fmt_x(r['cost_vs_single'])} the cost of (b), "
              f"{fmt_x(r['cost_vs_torchrl'])} that of torchrl's SAC loop")
    if report.out is not None:
        print(f"   written: {report.out / 'device_report.json'}, {report.out / 'device_report.csv'}")


if __name__ == "__main__":
    main()
