"""Kills tiny recipe runs with SIGKILL at random points, resumes them, and checks that nothing is lost.

    python bench/fault_injection.py --points 20 --seed 0            # the check of docs/reliability.md
    python bench/fault_injection.py --points 4 --out /tmp/faults    # a quicker one

A reference run is made first, uninterrupted, with the same overrides. Each
trial then starts a fresh run folder, kills the run at one point (SIGKILL, so
nothing is flushed or cleaned up), reruns the same command until it finishes,
and checks the invariants against the reference:

- every CSV log holds the same steps as the reference's, each exactly once;
- the buffer holds as many frames, and the counters (frames, updates, the next
  evaluation and checkpoint, each module's update count) are equal;
- the checkpoint passes its manifest check and loads, and no ``checkpoint.tmp``
  or ``checkpoint.old`` is left;
- a resumed run's first line names the frame it resumes from and the checkpoint.

Kill points are drawn at random from two kinds: an event of the run (the n-th
call of a checkpoint ``torch.save``, of a rename between the checkpoint's
folders, of an evaluation episode, of a CSV row write, of a replay-buffer
extend, counted in the reference run) where the child kills itself, and a
wall-clock delay after which this script kills the child. A last trial reruns
a finished run. The exit status is 1 if any invariant fails.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TRAIN = ROOT / "recipes" / "train.py"
TINY = [
    "experiment=crail",
    "experiment.modules=[sac-rbf,reinforce-rbf]",
    "collector.total_frames=60",
    "collector.frames_per_batch=20",
    "collector.updates_per_frame=0.1",
    "agent.rbf_fit_frames=20",
    "buffer.batch_size=16",
    "agent.seq_len=10",
    "agent.num_sequences=2",
    "eval.every_frames=20",
    "eval.episodes=1",
    "eval.max_episode_steps=10",
    "checkpoint.every_frames=40",
    "buffer.capacity=1000",
    "logger.progress=false",
]
EVENTS = ("save", "rename", "evaluate", "log", "extend")


# ----------------------------------------------------------------------------- the child
def child(kill_at: str | None, count_to: str | None, overrides: list[str]) -> None:
    """Runs ``recipes/train.py`` in this process with instrumented events; SIGKILLs itself at
    ``kill_at`` (``"<event>:<n>"``, the n-th occurrence, from 1), or writes the event counts to ``count_to``."""
    import runpy

    import torch
    from torchrl.envs import EnvBase
    from torchrl.record.loggers.csv import CSVExperiment

    from crail_torchrl.learner import checkpoint as ckpt

    counts: Counter = Counter()
    target = None
    if kill_at:
        event, n = kill_at.split(":")
        target = (event, int(n))

    def hit(event: str) -> None:
        counts[event] += 1
        if target == (event, counts[event]):
            os.kill(os.getpid(), signal.SIGKILL)

    def wrap(owner, name, event):
        real = getattr(owner, name)

        def wrapped(*args, **kwargs):
            hit(event)
            return real(*args, **kwargs)

        setattr(owner, name, wrapped)

    class _Torch:  # the checkpoint module's view of torch: its torch.save calls are events
        def __getattr__(self, name):
            return getattr(torch, name)

        @staticmethod
        def save(*args, **kwargs):
            hit("save")
            return torch.save(*args, **kwargs)

    ckpt.torch = _Torch()
    wrap(Path, "rename", "rename")
    wrap(EnvBase, "rollout", "evaluate")  # the recipe's evaluation episodes (collectors do not call rollout)
    wrap(CSVExperiment, "add_scalar", "log")
    from torchrl.data import TensorDictReplayBuffer

    wrap(TensorDictReplayBuffer, "extend", "extend")
    sys.argv = [str(TRAIN), *overrides]
    try:
        runpy.run_path(str(TRAIN), run_name="__main__")  # as ``python recipes/train.py``: hydra finds its config
    finally:
        if count_to:
            Path(count_to).write_text(json.dumps(dict(counts)))


# ----------------------------------------------------------------------------- the parent
def run_child(run_dir: Path, overrides: list[str], kill_at: str | None = None, count_to: str | None = None,
              kill_after: float | None = None, timeout: float = 600) -> tuple[int, str]:
    """Runs one child; returns its exit status (-9 when killed) and its output."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "child"]
    if kill_at:
        cmd += ["--kill-at", kill_at]
    if count_to:
        cmd += ["--count-to", count_to]
    cmd += ["--", f"run_dir={run_dir}", *overrides]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "1"}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=ROOT)
    try:
        out, _ = proc.communicate(timeout=kill_after if kill_after is not None else timeout)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGKILL)
        out, _ = proc.communicate()
    return proc.returncode, out


def snapshot(run_dir: Path) -> dict:
    """What the invariants compare: the steps of every CSV log, the buffer size, the counters, the checkpoint."""
    from crail_torchrl.learner.checkpoint import load_checkpoint_files

    scalars = run_dir / "logs" / "scalars"
    logs = {}
    for path in sorted(scalars.rglob("*.csv")):
        text = path.read_text()
        logs[str(path.relative_to(scalars))] = [int(r.split(",")[0]) for r in text.splitlines()]
        if text and not text.endswith("\n"):
            logs[str(path.relative_to(scalars))].append("<cut row>")
    files = load_checkpoint_files(run_dir / "checkpoint", ("state.pt", "buffer.pt"))
    state, buffer = files["state.pt"], files["buffer.pt"]
    counters = {k: v for k, v in state["counters"].items() if k != "seconds"}  # wall-clock time differs run to run
    if "schedule" in counters:  # agent.schedule: its decisions and the frames it saw (a resumed episode's weights differ)
        schedule = counters["schedule"]
        counters["schedule"] = {**schedule, "history": {n: [f for f, _ in h] for n, h in schedule["history"].items()}}
    updates = {n: m["num_updates"] for n, m in state["learner"]["modules"].items()}
    data = buffer["data"]
    return {
        "logs": logs,
        "stored": 0 if data is None else int(data.numel()),
        "counters": counters,
        "module_updates": updates,
        "leftovers": sorted(p.name for p in run_dir.iterdir() if p.name.startswith("checkpoint.")),
        "checkpoint_bytes": sum(p.stat().st_size for p in (run_dir / "checkpoint").iterdir()),
        "buffer_bytes": (run_dir / "checkpoint" / "buffer.pt").stat().st_size,
    }


def compare(reference: dict, got: dict) -> list[str]:
    """The invariants that fail, in words."""
    problems = []
    if set(got["logs"]) != set(reference["logs"]):
        problems.append(f"log files differ: {sorted(set(got['logs']) ^ set(reference['logs']))}")
    for name, steps in reference["logs"].items():
        if name in got["logs"] and got["logs"][name] != steps:
            problems.append(f"{name}: steps {got['logs'][name]}, expected {steps}")
    for key in ("stored", "counters", "module_updates"):
        if got[key] != reference[key]:
            problems.append(f"{key}: {got[key]}, expected {reference[key]}")
    if got["leftovers"]:
        problems.append(f"leftover folders {got['leftovers']}")
    return problems


def buffer_sizes(run_dir: Path, fills: tuple[int, ...]) -> dict[int, int]:
    """Bytes of ``buffer.pt`` for the recipe's frame layout at each fill, in a storage of capacity 1e6
    (the recipe's default): the reference run's frames, repeated."""
    import tempfile

    import torch

    from crail_torchrl.learner import make_replay_buffers
    from crail_torchrl.learner.checkpoint import buffer_state, load_checkpoint_files, save_checkpoint

    data = load_checkpoint_files(run_dir / "checkpoint", ("buffer.pt",))["buffer.pt"]["data"]
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in fills:
            transitions, _ = make_replay_buffers(1_000_000, 16, 1, 2)
            reps = -(-n // data.numel())
            transitions.extend(torch.cat([data] * reps)[:n])
            out[n] = save_checkpoint(Path(tmp) / f"c{n}", {"buffer.pt": buffer_state(transitions)})["buffer.pt"]
    return out


def trial(out: Path, name: str, overrides: list[str], reference: dict, kill_at=None, kill_after=None, max_reruns=3) -> dict:
    run_dir = out / name
    code, _ = run_child(run_dir, overrides, kill_at=kill_at, kill_after=kill_after)
    killed = code == -signal.SIGKILL
    from crail_torchrl.learner.checkpoint import find_checkpoint

    resumable = find_checkpoint(run_dir / "checkpoint")[0] is not None
    problems, reruns, first = [], 0, ""
    while True:
        reruns += 1
        code, text = run_child(run_dir, overrides)
        first = first or (text.splitlines()[0] if text else "")
        if code == 0 or reruns >= max_reruns:
            break
    if code != 0:
        problems.append(f"the rerun failed (status {code}): {text[-2000:]}")
    else:
        problems += compare(reference, snapshot(run_dir))
        says = first.startswith(f"resuming {run_dir} from frame ") and " checkpoint " in first
        if resumable and not says:
            problems.append(f"the resumed run's first line does not say where it resumes: {first!r}")
    return {"name": name, "kill_at": kill_at, "kill_after": kill_after, "killed": killed, "from_checkpoint": resumable,
            "first_line": first, "problems": problems}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command")
    c = sub.add_parser("child", help="(internal) one instrumented run")
    c.add_argument("--kill-at", default=None)
    c.add_argument("--count-to", default=None)
    c.add_argument("overrides", nargs="*")
    parser.add_argument("--points", type=int, default=20, help="kill points to try (default 20)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the kill points")
    parser.add_argument("--out", type=Path, default=Path("runs/fault_injection"),
                        help="where the run folders go (emptied first; refused if another program's folder)")
    parser.add_argument("--report", type=Path, default=None, help="write the trials and the figures as JSON here")
    args = parser.parse_args(argv)
    if args.command == "child":
        child(args.kill_at, args.count_to, args.overrides)
        return 0

    import shutil

    rng = random.Random(args.seed)
    marker = args.out / ".fault_injection"
    if args.out.exists() and any(args.out.iterdir()) and not marker.exists():
        parser.error(f"--out {args.out} is a folder this script did not make; it would be emptied. Choose another.")
    shutil.rmtree(args.out, ignore_errors=True)  # the previous check's run folders
    args.out.mkdir(parents=True)
    marker.touch()
    t0 = time.perf_counter()
    counts_file = args.out / "counts.json"
    code, text = run_child(args.out / "reference", TINY, count_to=str(counts_file))
    if code != 0:
        print(text)
        return 1
    reference_time = time.perf_counter() - t0
    reference = snapshot(args.out / "reference")
    counts = json.loads(counts_file.read_text())
    print(f"reference run: {reference_time:.1f} s, events {counts}, {reference['stored']} frames stored, "
          f"buffer.pt {reference['buffer_bytes']} bytes")
    trials = []
    for i in range(args.points):
        if i % 4 == 3:  # one in four: a wall-clock kill, anywhere in the run (start-up included)
            kill_after = round(rng.uniform(1.0, reference_time), 2)
            result = trial(args.out, f"t{i:02d}_time{kill_after}", TINY, reference, kill_after=kill_after)
        else:  # an event kind first (each equally likely), then one of its occurrences in the run
            event = rng.choice([e for e in EVENTS if counts.get(e)])
            n = rng.randint(1, counts[event])
            result = trial(args.out, f"t{i:02d}_{event}{n}", TINY, reference, kill_at=f"{event}:{n}")
        trials.append(result)
        status = "ok" if not result["problems"] else "FAIL: " + "; ".join(result["problems"])
        print(f"{result['name']:<24} killed={result['killed']!s:<5} {status}", flush=True)
    # a finished run, rerun: nothing is logged twice
    result = trial(args.out, "finished_rerun", TINY, reference, kill_at=None)
    result["name"] = "finished_rerun"
    trials.append(result)
    print(f"{'finished_rerun':<24} {'ok' if not result['problems'] else 'FAIL: ' + '; '.join(result['problems'])}")
    failed = [t for t in trials if t["problems"]]
    sizes = buffer_sizes(args.out / "reference", (1_000, 10_000))
    summary = {
        "kill_points": args.points, "killed": sum(t["killed"] for t in trials), "runs_resumed": len(trials),
        "resumed_from_a_checkpoint": sum(t["from_checkpoint"] for t in trials),
        "kills_by_kind": dict(Counter(t["name"].split("_")[1].rstrip("0123456789.") for t in trials[:-1])),
        "failed": len(failed), "frames_stored": reference["stored"], "checkpoint_bytes": reference["checkpoint_bytes"],
        "buffer_bytes": reference["buffer_bytes"], "buffer_bytes_at_capacity_1e6": sizes,
        "buffer_bytes_per_1k_frames": round((sizes[10_000] - sizes[1_000]) / 9),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    print(json.dumps(summary))
    if args.report:
        args.report.write_text(json.dumps({"summary": summary, "trials": trials}, indent=1))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
