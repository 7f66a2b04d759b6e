"""Does the mixture give its weight to its best modules? Rank agreement of the mixing weights with returns.

For every evaluation of a mixture run at ``--from`` frames or later: each module's mean mixing weight
over the collector batches of the ``--window`` frames up to that evaluation (``weights/<module>.csv``),
against that module's return when it acts alone at the same evaluation (``eval/<module>/return.csv``,
its greedy policy, or ``return_stochastic.csv`` with ``--returns stochastic``). The agreement is
Spearman's rho over the modules (ties take their mean rank). It prints one row per evaluation and
the mean per run, and with ``--figure`` draws each run's weights beside the modules' returns.

    python bench/rank_agreement.py docs/mixture/crail_HalfCheetah-v5_gymnasium_s0 docs/mixture/crail_HalfCheetah-v5_gymnasium_s1
    python bench/rank_agreement.py runs/protocol/* --from 10000 --figure figures/

A run folder is what ``recipes/train.py`` writes (or its summary under ``docs/``): ``run.json`` names
the modules, ``logs/scalars`` holds the CSVs (``step,value`` lines).
"""
from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path
from statistics import mean


def read_csv(path: Path) -> list[tuple[float, float]]:
    with open(path, newline="") as f:
        return [(float(step), float(value)) for step, value in csv.reader(f) if step]


def ranks(values: list[float]) -> list[float]:
    """1-based ranks, ties at their mean rank."""
    order = sorted(range(len(values)), key=lambda i: values[i])
    out = [0.0] * len(values)
    i = 0
    while i < len(order):
        j = i
        while j + 1 < len(order) and values[order[j + 1]] == values[order[i]]:
            j += 1
        for k in range(i, j + 1):
            out[order[k]] = (i + j) / 2 + 1
        i = j + 1
    return out


def spearman(x: list[float], y: list[float]) -> float:
    """Spearman's rho: Pearson's correlation of the ranks (NaN when either side is constant)."""
    if len(x) != len(y) or len(x) < 2:
        raise ValueError(f"spearman needs two lists of the same length >= 2, got {len(x)} and {len(y)}.")
    rx, ry = ranks(x), ranks(y)
    mx, my = mean(rx), mean(ry)
    cov = sum((a - mx) * (b - my) for a, b in zip(rx, ry))
    sx, sy = math.sqrt(sum((a - mx) ** 2 for a in rx)), math.sqrt(sum((b - my) ** 2 for b in ry))
    return cov / (sx * sy) if sx > 0 and sy > 0 else math.nan


def agreement(run_dir: Path, start: float, window: float, returns: str = "greedy") -> list[dict]:
    """One row per evaluation at ``start`` frames or later: the frame, rho, and each module's mean weight
    and return."""
    modules = json.loads((run_dir / "run.json").read_text())["modules"]
    scalars = run_dir / "logs" / "scalars"
    name = "return.csv" if returns == "greedy" else "return_stochastic.csv"
    weights = {m: read_csv(scalars / "weights" / f"{m}.csv") for m in modules}
    evals = {m: dict(read_csv(scalars / "eval" / m / name)) for m in modules}
    steps = sorted(set.intersection(*(set(e) for e in evals.values())))
    rows = []
    for step in steps:
        if step < start:
            continue
        w = [[v for s, v in weights[m] if step - window < s <= step] for m in modules]
        if any(not v for v in w):
            continue
        mean_w = [mean(v) for v in w]
        ret = [evals[m][step] for m in modules]
        rows.append({"frames": step, "rho": spearman(mean_w, ret), "weights": dict(zip(modules, mean_w)),
                     "returns": dict(zip(modules, ret))})
    return rows


def figure(run_dir: Path, out: Path, returns: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    modules = json.loads((run_dir / "run.json").read_text())["modules"]
    scalars = run_dir / "logs" / "scalars"
    name = "return.csv" if returns == "greedy" else "return_stochastic.csv"
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for m in modules:
        w = read_csv(scalars / "weights" / f"{m}.csv")
        (line,) = top.plot([s for s, _ in w], [v for _, v in w], label=m, lw=0.8)
        r = read_csv(scalars / "eval" / m / name)
        bottom.plot([s for s, _ in r], [v for _, v in r], "o-", color=line.get_color(), label=m)
    top.set_ylabel("mixing weight (batch mean)")
    bottom.set_ylabel(f"return alone ({returns})")
    bottom.set_xlabel("frames")
    top.legend(fontsize=7, ncol=3)
    top.set_title(run_dir.name, fontsize=9)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"rank_{run_dir.name}.png"
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders (with run.json)")
    parser.add_argument("--from", dest="start", type=float, default=10_000, help="first evaluation frame counted")
    parser.add_argument("--window", type=float, default=5_000, help="frames of weights averaged before an evaluation")
    parser.add_argument("--returns", choices=("greedy", "stochastic"), default="greedy")
    parser.add_argument("--figure", type=Path, default=None, help="folder for one weight-beside-return figure per run")
    args = parser.parse_args()
    print(f"Spearman's rho, mean weight over the {args.window:.0f} frames before each evaluation against each "
          f"module's {args.returns} return alone, from {args.start:.0f} frames")
    means = []
    for run in args.runs:
        missing = [p for p in ("run.json", "logs/scalars/weights") if not (run / p).exists()]
        if missing:
            raise SystemExit(f"{run}: not a mixture run folder (no {', '.join(missing)}).")
        rows = agreement(run, args.start, args.window, args.returns)
        for row in rows:
            order = sorted(row["weights"], key=row["weights"].get, reverse=True)
            top = ", ".join(f"{m} {row['weights'][m]:.2f}/{row['returns'][m]:.0f}" for m in order[:3])
            print(f"  {run.name}  {row['frames']:>7.0f}  rho {row['rho']:+.2f}   top weights (weight/return): {top}")
        rhos = [r["rho"] for r in rows if not math.isnan(r["rho"])]
        if rhos:
            means.append(mean(rhos))
            print(f"{run.name}: mean rho {means[-1]:+.2f} over {len(rhos)} evaluation(s)")
        if args.figure is not None:
            print(f"  figure: {figure(run, args.figure, args.returns)}")
    if len(means) > 1:
        print(f"mean over runs: {mean(means):+.2f} ({', '.join(f'{m:+.2f}' for m in means)})")


if __name__ == "__main__":
    main()
