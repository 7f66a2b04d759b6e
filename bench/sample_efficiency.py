"""Sample efficiency: crail, clis and each of the six modules alone, run by the recipe.

Runs ``recipes/train.py`` once per (task, configuration, seed), one after the
other, then ``recipes/plot.py`` over all of them. The summary CSV it writes
holds the return at the last frame and the area under the curve (the mean
evaluation return over training) per configuration; ``--at`` also prints the
mixture's (or the single module's) return at fixed frame counts.

    python bench/sample_efficiency.py --tasks halfcheetah hopper --frames 10000 --seeds 0
    python bench/sample_efficiency.py --tasks halfcheetah --backend dm_control --frames 10000 --seeds 0

Runs already finished are resumed as no-ops (the recipe's checkpoint), so an
interrupted sweep continues where it stopped. ``--report-only`` runs nothing
and prints, from the run folders already there, each configuration's area
under the curve per seed, its mean and std over seeds, and the mean return
at the ``--at`` frames:

    python bench/sample_efficiency.py --tasks hopper --seeds 0 1 2 --report-only --at 2100 6100 10000
"""
from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SINGLES = ["sac-nn", "sac-rbf", "dpg-nn", "dpg-rbf", "reinforce-nn", "reinforce-rbf"]


def configurations(which: list[str]) -> list[tuple[str, list[str]]]:
    out = []
    for name in which:
        if name == "singles":
            out += [(f"single_{m}", ["experiment=single", f"experiment.module={m}"]) for m in SINGLES]
        else:
            out.append((name, [f"experiment={name}"]))
    return out


def value_at(path: Path, frame: int) -> float | None:
    """The logged value at the last step <= frame."""
    best = None
    for row in csv.reader(path.read_text().splitlines()):
        if len(row) == 2 and int(row[0]) <= frame:
            best = float(row[1])
    return best


def read_curve(path: Path) -> tuple[np.ndarray, np.ndarray]:
    rows = [r for r in csv.reader(path.read_text().splitlines()) if len(r) == 2]
    return np.array([float(r[0]) for r in rows]), np.array([float(r[1]) for r in rows])


def report(folder: Path, labels: list[str], seeds: list[int], at: list[int]) -> None:
    """Per-seed AUC (trapezoid area / frame span = mean eval return over training) and returns at fixed frames."""
    print(f"{folder.name}: AUC per seed, mean +- std over seeds; mean return at frames {at}")
    for label in labels:
        aucs, returns_at = [], []
        for seed in seeds:
            run = folder / f"{label}_s{seed}"
            if not (run / "run.json").exists():
                continue
            meta = json.loads((run / "run.json").read_text())
            evals = run / "logs" / "scalars" / "eval"
            curve = "mixture" if len(meta["modules"]) > 1 else meta["modules"][0]
            frames, values = read_curve(evals / curve / "return.csv")
            aucs.append(float(np.sum(np.diff(frames) * (values[1:] + values[:-1]) / 2) / (frames[-1] - frames[0])))
            returns_at.append([value_at(evals / curve / "return.csv", f) for f in at])
        if aucs:
            mean_at = np.mean(np.array(returns_at, dtype=float), 0) if at else []
            print(f"  {label:24s} seeds={len(aucs)}  AUC " + " ".join(f"{a:8.1f}" for a in aucs)
                  + f"  mean {np.mean(aucs):8.1f} +- {np.std(aucs):6.1f}  at: " + " ".join(f"{v:8.1f}" for v in mean_at))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["halfcheetah", "hopper"], help="task families")
    parser.add_argument("--backend", default="gymnasium", help="gymnasium | dm_control")
    parser.add_argument("--configs", nargs="+", default=["crail", "clis", "singles"], help="crail, clis, singles, ...")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="seeds per configuration")
    parser.add_argument("--frames", type=int, default=10000, help="collector.total_frames of every run")
    parser.add_argument("--eval-every", type=int, default=2000, help="eval.every_frames")
    parser.add_argument("--eval-episodes", type=int, default=2, help="eval.episodes")
    parser.add_argument("--updates-per-frame", type=float, default=0.5, help="collector.updates_per_frame")
    parser.add_argument("--at", type=int, nargs="*", default=[], help="frames at which to report the return")
    parser.add_argument("--out", default="runs/sample_efficiency", help="parent folder of the runs")
    parser.add_argument("--report-only", action="store_true", help="run nothing; summarise the runs already there")
    parser.add_argument("--override", nargs="*", default=[], help="extra recipe overrides, e.g. agent.sequence_sampler=window")
    args = parser.parse_args()
    out = ROOT / args.out
    if args.report_only:
        for task in args.tasks:
            report(out / f"{task}_{args.backend}", [label for label, _ in configurations(args.configs)], args.seeds, args.at)
        return
    for task in args.tasks:
        for label, overrides in configurations(args.configs):
            for seed in args.seeds:
                run_dir = out / f"{task}_{args.backend}" / f"{label}_s{seed}"
                cmd = [sys.executable, str(ROOT / "recipes" / "train.py"), *overrides, f"env.task={task}",
                       f"env.backend={args.backend}", f"seed={seed}", f"run_dir={run_dir}",
                       f"collector.total_frames={args.frames}", f"eval.every_frames={args.eval_every}",
                       f"eval.episodes={args.eval_episodes}", f"collector.updates_per_frame={args.updates_per_frame}",
                       f"checkpoint.every_frames={args.eval_every}", "logger.progress=false", *args.override]
                print(" ".join(cmd[1:]), flush=True)
                subprocess.run(cmd, check=True, cwd=ROOT)
        figures = out / f"{task}_{args.backend}" / "figures"
        subprocess.run([sys.executable, str(ROOT / "recipes" / "plot.py"), str(figures.parent), "--out", str(figures)],
                       check=True, cwd=ROOT)
        for frame in args.at:
            for run in sorted(figures.parent.glob("*_s*")):
                meta = (run / "run.json").read_text()
                curve = "mixture" if '"label": "crail"' in meta or '"label": "clis"' in meta else None
                evals = run / "logs" / "scalars" / "eval"
                path = (evals / "mixture" / "return.csv" if curve
                        else next(p for p in evals.glob("*/return.csv") if p.parent.name != "mixture"))
                print(f"{task} {run.name} return at {frame}: {value_at(path, frame)}")


if __name__ == "__main__":
    main()
