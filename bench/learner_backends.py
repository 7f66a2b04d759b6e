"""Learners beside the collector: a thread of the main process or a process of its own, on this machine's cores.

The paper's six-module mixture collects on HalfCheetah-v5 while one module (the
paper's NN x SAC, batch 256, BC targets from the mixture) trains without pause.
Four settings, each ``--seconds`` long, one thread of torch each:

- ``collect``: the collector alone (env steps/s);
- ``learn``: the updates alone (updates/s);
- ``thread``: both at once, the learner in a thread of the collector's process;
- ``process``: both at once, the learner in a process of its own (forked from a
  server process, as ``learner.backend=processes``).

    python bench/learner_backends.py --seconds 8

``cores used`` is the CPU time of the setting's processes over its wall time.
Where the learner in a thread leaves both rates near their ``collect`` and
``learn`` values, threads would do; where it slows them and its process stays
near one core (both run Python code under one interpreter lock), the learner
belongs in a process.
"""
from __future__ import annotations

import argparse
import io
import resource
import threading
import time
import warnings

import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType

from crail_torchrl.envs import make_env
from crail_torchrl.learner import CRAIL, PAPER_MODULES, make_replay_buffers

warnings.filterwarnings("ignore")
MODULE = "sac_nn"


def collect(crail: CRAIL, env, seconds: float) -> float:
    """Env steps per second of the mixture acting for ``seconds``."""
    collector = Collector(env, crail.mixture, frames_per_batch=50, total_frames=-1, exploration_type=ExplorationType.RANDOM)
    frames, start = 0, time.perf_counter()
    for data in collector:
        frames += data.numel()
        if time.perf_counter() - start > seconds:
            break
    rate = frames / (time.perf_counter() - start)
    collector.shutdown()
    return rate


def learn(blob: bytes, batch, seconds: float, out=None, ready=None) -> float:
    """Updates per second of ``MODULE`` of the learner saved in ``blob``, for ``seconds``."""
    torch.set_num_threads(1)
    crail = torch.load(io.BytesIO(blob), weights_only=False)
    if ready is not None:
        ready.set()
    updates, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        crail.update_module(MODULE, crail.add_bc_targets(batch, "transitions"))
        updates += 1
    rate = updates / (time.perf_counter() - start)
    if out is not None:
        out.put((rate, cpu_seconds()))
    return rate


def cpu_seconds() -> float:
    """CPU seconds (user and system) this process has used."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=8.0, help="length of each setting")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    env = make_env("halfcheetah", seed=0)
    crail = CRAIL.build(list(PAPER_MODULES), 17, env.full_action_spec["action"], beta=0.05, bc_coef=0.1, seq_len=50)
    transitions, _ = make_replay_buffers(10_000, 256, 1, 50)
    collector = Collector(env, crail.mixture, frames_per_batch=500, total_frames=500, exploration_type=ExplorationType.RANDOM)
    for data in collector:
        transitions.extend(data.reshape(-1))
    collector.shutdown()
    batch = transitions.sample()
    buf = io.BytesIO()
    torch.save(crail, buf)
    blob = buf.getvalue()
    context = torch.multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(["crail_torchrl.learner"])

    rows = {}  # setting -> (env steps/s, updates/s, cores used: CPU seconds / wall seconds)
    cpu, wall = cpu_seconds(), time.perf_counter()
    rows["collect"] = (collect(crail, env, args.seconds), None, (cpu_seconds() - cpu) / (time.perf_counter() - wall))
    cpu, wall = cpu_seconds(), time.perf_counter()
    rows["learn"] = (None, learn(blob, batch, args.seconds), (cpu_seconds() - cpu) / (time.perf_counter() - wall))
    rates: list[float] = []
    learner = threading.Thread(target=lambda: rates.append(learn(blob, batch, args.seconds)))
    cpu, wall = cpu_seconds(), time.perf_counter()
    learner.start()
    steps = collect(crail, env, args.seconds)
    learner.join()
    rows["thread"] = (steps, rates[0], (cpu_seconds() - cpu) / (time.perf_counter() - wall))
    out, ready = context.Queue(), context.Event()
    worker = context.Process(target=learn, args=(blob, batch, args.seconds, out, ready))
    worker.start()
    ready.wait()  # the process's start-up is not timed
    cpu, wall = cpu_seconds(), time.perf_counter()
    steps = collect(crail, env, args.seconds)
    rate, worker_cpu = out.get()
    worker.join()
    rows["process"] = (steps, rate, (cpu_seconds() - cpu + worker_cpu) / (time.perf_counter() - wall))
    print(f"{'setting':<10}{'env steps/s':>14}{f'{MODULE} updates/s':>20}{'cores used':>12}")
    for name, (steps, updates, cores) in rows.items():
        print(f"{name:<10}{'-' if steps is None else f'{steps:.1f}':>14}{'-' if updates is None else f'{updates:.1f}':>20}"
              f"{cores:>12.2f}")


if __name__ == "__main__":
    main()
