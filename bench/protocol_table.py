"""The like-for-like table: every policy's AUC and final return over seeds, from run folders.

AUC is the mean of a policy's evaluations from ``--from`` frames to ``--to`` frames (both included;
5k to 20k by default: 5k, 10k, 15k and 20k with ``eval.every_frames=5000``). Runs are grouped by
their folder name less its ``_s<seed>`` suffix; each row gives the AUC of every seed, their mean
and their range (min to max), and the mean return at ``--to``. Policies, from the run's
``logs/scalars/eval/``: ``mixture`` (the greedy evaluator, our addition), ``mixture_stochastic``
(pi_bar of Eq. 1, the paper's CRAIL policy), and each module inside the mixture, greedy
(``<module>``) and stochastic (``<module> (stochastic)``). For a module trained alone (a one-module
run), pi_bar is that module's own stochastic policy.

    python bench/protocol_table.py runs/protocol/*
    python bench/protocol_table.py docs/protocol/* --from 5000 --to 20000 --policies mixture mixture_stochastic
"""
from __future__ import annotations

import argparse
import csv
import re
from collections import defaultdict
from pathlib import Path
from statistics import mean


def read_csv(path: Path) -> dict[float, float]:
    with open(path, newline="") as f:
        return {float(step): float(value) for step, value in csv.reader(f) if step}


def policies(run: Path) -> dict[str, dict[float, float]]:
    """policy -> {frame: mean return} of one run folder."""
    out = {}
    for folder in sorted((run / "logs" / "scalars" / "eval").iterdir()):
        for name, label in (("return.csv", folder.name), ("return_stochastic.csv", f"{folder.name} (stochastic)")):
            if (folder / name).is_file():
                out[label] = read_csv(folder / name)
    return out


def group_of(run: Path) -> tuple[str, int]:
    match = re.fullmatch(r"(.*)_s(\d+)", run.name)
    if match is None:
        raise SystemExit(f"{run}: the folder name must end in _s<seed>, got {run.name!r}.")
    return match.group(1), int(match.group(2))


def table(runs: list[Path], start: float, end: float, wanted: list[str] | None) -> list[dict]:
    by_group: dict[tuple[str, str], dict[int, dict[float, float]]] = defaultdict(dict)
    for run in runs:
        group, seed = group_of(run)
        for policy, curve in policies(run).items():
            if wanted is None or policy in wanted:
                by_group[group, policy][seed] = curve
    rows = []
    for (group, policy), seeds in sorted(by_group.items()):
        aucs, finals, missing = {}, {}, []
        for seed, curve in sorted(seeds.items()):
            points = [v for f, v in curve.items() if start <= f <= end]
            if end not in curve:
                missing.append(seed)
                continue
            aucs[seed], finals[seed] = mean(points), curve[end]
        if aucs:
            rows.append({"group": group, "policy": policy, "aucs": aucs, "finals": finals, "missing": missing})
    return rows


def markdown(rows: list[dict], start: float, end: float) -> list[str]:
    """The rows of :func:`table` as a markdown table, with the line that defines its columns."""
    lines = [f"AUC = mean of the evaluations from {start:.0f} to {end:.0f} frames; final = the evaluation at {end:.0f}",
             "| run | policy | AUC by seed | AUC mean (min to max) | final mean (min to max) |", "|---|---|---|---|---|"]
    for r in rows:
        aucs, finals = list(r["aucs"].values()), list(r["finals"].values())
        by_seed = ", ".join(f"s{s} {v:.0f}" for s, v in r["aucs"].items())
        note = f" (no {end:.0f} evaluation yet: seeds {r['missing']})" if r["missing"] else ""
        lines.append(f"| {r['group']} | {r['policy']} | {by_seed}{note} | {mean(aucs):.0f} ({min(aucs):.0f} to "
                     f"{max(aucs):.0f}) | {mean(finals):.0f} ({min(finals):.0f} to {max(finals):.0f}) |")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--from", dest="start", type=float, default=5_000)
    parser.add_argument("--to", dest="end", type=float, default=20_000)
    parser.add_argument("--policies", nargs="*", default=None, help="only these policies (default: all)")
    args = parser.parse_args()
    print("\n".join(markdown(table(args.runs, args.start, args.end, args.policies), args.start, args.end)))


if __name__ == "__main__":
    main()
