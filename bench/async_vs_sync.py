"""Synchronous against asynchronous module learners, for equal training time on this machine's cores.

Runs ``recipes/train.py`` twice with the same seed and ``collector.max_seconds``:
``learner.mode=sync`` (every module updated in the training loop, ``threads``
intra-op threads) and ``learner.mode=async`` (each group of modules in a worker
of its own, one thread each). Training time is collection and updates;
evaluations and checkpoints do not count, and the asynchronous learners pause
during them. Then it prints, per mode, the frames and env steps/s, each
module's updates and updates/s, and the evaluation curve (greedy and stochastic
mixture) against frames and training seconds.

    python bench/async_vs_sync.py --seconds 1800                       # the paper's six modules, 30 minutes each
    python bench/async_vs_sync.py --seconds 20 --eval-every 200 --eval-steps 100 --out runs/async_smoke   # a smoke run

Rerunning the same command resumes both runs (each is a recipe run folder under
``--out``) and prints the figures again; a finished run trains nothing more.
``--sync-threads 2`` (the default) gives the synchronous updates both cores, which
pays only when the run has them to itself: with other processes on the cores,
two intra-op threads slow every update down many times over (use 1 then).
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TRAIN = ROOT / "recipes" / "train.py"
MODES = ("sync", "async")


def read_scalar(run_dir: Path, name: str) -> dict[int, float]:
    """Step -> value of one CSV log of a run."""
    path = run_dir / "logs" / "scalars" / f"{name}.csv"
    if not path.exists():
        return {}
    rows = (line.split(",") for line in path.read_text().splitlines() if line)
    return {int(step): float(value) for step, value in rows}


def run(mode: str, args: argparse.Namespace) -> Path:
    """One recipe run of ``mode``; returns its folder."""
    run_dir = Path(args.out).resolve() / mode
    overrides = [
        f"run_dir={run_dir}", f"experiment={args.experiment}", f"env.task={args.task}", f"seed={args.seed}",
        "collector.total_frames=1000000000", f"collector.max_seconds={args.seconds}",
        f"eval.every_frames={args.eval_every}", f"eval.episodes={args.eval_episodes}", f"eval.max_episode_steps={args.eval_steps}",
        f"checkpoint.every_frames={args.checkpoint_every}", "logger.progress=false", f"learner.mode={mode}",
        f"threads={args.sync_threads if mode == 'sync' else 1}", *args.override,
    ]
    if mode == "async":
        overrides += [f"learner.backend={args.backend}", f"learner.groups={args.groups}", f"learner.sync_every={args.sync_every}"]
    print(f"== {mode}: python recipes/train.py {' '.join(overrides)}", flush=True)
    out = subprocess.run([sys.executable, str(TRAIN), *overrides], cwd=ROOT, capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"the {mode} run failed:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}")
    return run_dir


def report(mode: str, run_dir: Path) -> None:
    from crail_torchrl.learner.checkpoint import load_checkpoint_files

    state = load_checkpoint_files(run_dir / "checkpoint", ("state.pt",))["state.pt"]
    frames, seconds = state["counters"]["frames"], state["counters"]["seconds"]
    print(f"\n{mode}: {frames} frames in {seconds:.1f} s of training: {frames / seconds:.1f} env steps/s")
    print(f"  {'module':<16}{'updates':>10}{'updates/s':>12}")
    for name, module in state["learner"]["modules"].items():
        print(f"  {name:<16}{module['num_updates']:>10}{module['num_updates'] / seconds:>12.1f}")
    clock = read_scalar(run_dir, "train/seconds")
    greedy, stochastic = read_scalar(run_dir, "eval/mixture/return"), read_scalar(run_dir, "eval/mixture_stochastic/return")
    print(f"  {'frame':>10}{'seconds':>10}{'mixture':>12}{'stochastic':>12}")
    for step in sorted(greedy):
        print(f"  {step:>10}{clock.get(step, float('nan')):>10.1f}{greedy[step]:>12.1f}{stochastic.get(step, float('nan')):>12.1f}")


def against_seconds(curve: dict[int, float], clock: dict[int, float]) -> tuple[list[float], list[float]]:
    """A logged curve (frame -> value) against the training seconds at those frames."""
    steps = [s for s in sorted(curve) if s in clock]
    return [clock[s] for s in steps], [curve[s] for s in steps]


def figure(folders: dict[str, Path], path: Path) -> None:
    """The two runs side by side against training seconds, from their CSV logs only: the evaluations of the
    greedy and stochastic mixture with the training episodes' returns, and every module's updates (its
    published version when asynchronous; frames past the first update when synchronous)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (returns, updates) = plt.subplots(1, 2, figsize=(11, 4))
    for (mode, run_dir), color in zip(folders.items(), ("tab:blue", "tab:red")):
        clock = read_scalar(run_dir, "train/seconds")
        for name, style in (("eval/mixture/return", "o-"), ("eval/mixture_stochastic/return", "s--")):
            returns.plot(*against_seconds(read_scalar(run_dir, name), clock), style, color=color,
                         label=f"{mode}: mixture, {'greedy' if name == 'eval/mixture/return' else 'stochastic'}")
        returns.plot(*against_seconds(read_scalar(run_dir, "train/episode_return"), clock), ".", color=color, alpha=0.4,
                     label=f"{mode}: training episodes")
        versions = sorted((run_dir / "logs" / "scalars" / "learner").glob("*/version.csv"))
        if versions:
            for path_ in versions:
                updates.plot(*against_seconds(read_scalar(run_dir, f"learner/{path_.parent.name}/version"), clock), color=color,
                             linestyle="-" if path_.parent.name.endswith("_nn") else ":",
                             label=f"{mode}: {path_.parent.name}")
        else:  # every module updated updates_per_frame times per frame from the first logged update phase on
            from omegaconf import OmegaConf

            per_frame = OmegaConf.load(run_dir / "config.yaml").collector.updates_per_frame
            actor_log = sorted((run_dir / "logs" / "scalars" / "loss").glob("*/loss_actor.csv"))[0]
            logged = sorted(read_scalar(run_dir, f"loss/{actor_log.parent.name}/loss_actor"))
            begin = logged[0] - (logged[1] - logged[0])  # the frame before the first update phase's batch
            steps = sorted(clock)
            updates.plot([clock[s] for s in steps], [per_frame * max(0, s - begin) for s in steps], color=color,
                         label=f"{mode}: every module")
    returns.set(xlabel="training seconds", ylabel="return (HalfCheetah-v5)", title="returns")
    updates.set(xlabel="training seconds", ylabel="updates of a module", title="updates")
    returns.legend(fontsize=7)
    updates.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1800.0, help="training seconds of each run (collector.max_seconds)")
    parser.add_argument("--experiment", default="crail", help="the recipe's experiment (crail: the paper's six modules)")
    parser.add_argument("--task", default="halfcheetah", help="env.task")
    parser.add_argument("--seed", type=int, default=0, help="the seed of both runs")
    parser.add_argument("--eval-every", type=int, default=5000, help="frames between evaluations (eval.every_frames)")
    parser.add_argument("--eval-episodes", type=int, default=3, help="episodes per evaluation (eval.episodes)")
    parser.add_argument("--eval-steps", type=int, default=1000, help="steps per evaluation episode (eval.max_episode_steps)")
    parser.add_argument("--checkpoint-every", type=int, default=50000, help="frames between checkpoints (checkpoint.every_frames)")
    parser.add_argument("--sync-threads", type=int, default=2, help="torch threads of the synchronous run (all the cores)")
    parser.add_argument("--backend", default="processes", help="learner.backend of the asynchronous run")
    parser.add_argument("--groups", default="approximator", help="learner.groups of the asynchronous run")
    parser.add_argument("--sync-every", type=int, default=50, help="learner.sync_every of the asynchronous run")
    parser.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES, help="which runs to make")
    parser.add_argument("--override", nargs="*", default=[], help="more recipe overrides for both runs (key=value)")
    parser.add_argument("--out", default="runs/async_vs_sync", help="folder of the two run folders")
    parser.add_argument("--figure", default=None, help="draw the two runs' curves from the CSV logs under --out into this "
                        "PNG file, and run nothing (the logs may be a summary without checkpoints, e.g. docs/async_vs_sync)")
    args = parser.parse_args()
    if args.figure:
        figure({mode: Path(args.out) / mode for mode in args.modes}, Path(args.figure))
        return
    folders = {mode: run(mode, args) for mode in args.modes}
    for mode, run_dir in folders.items():
        report(mode, run_dir)


if __name__ == "__main__":
    main()
