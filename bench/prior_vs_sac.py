"""A prior and a learner against the user's alternative: the cpg_sac mixture against torchrl's stock SAC.

Every side is scored by one function (``crail_torchrl.recipe.evaluation.evaluate``, its episodes side by side in an
``EpisodeBatch`` as the recipe's ``eval.batched``) on one evaluation env
(HalfCheetah-v5, or cheetah-run with ``--backend dm_control``; seed ``seed + 1000``), every policy of a seed from the same initial states
(``episode_seeds``): ``--episodes`` deterministic episodes every ``--every`` frames, and the same episodes
with each policy's exploration (pi_bar for the mixture, the CPG with its noise, stock SAC's stochastic
actor). The sides, HalfCheetah-v5, ``--frames`` frames (100k), batches of 1,000 frames, one update per frame:

- ``mixture``: ``recipes/train.py experiment=cpg_sac`` (the shipped CPG beside the modern SAC module) with
  ``KEPT``, the configuration docs/results.md reports (one module per episode, Alg. 2, scored by the arbiter
  with its scale-free beta; ``--preset none``: the experiment's own defaults, stepwise with the paper's
  Eq. 2), resumable, in ``runs/prior/<task>/<label>_s<seed>``; hydra overrides after ``--`` win over the
  preset (for example ``-- agent.beta=0.5``). Its run logs the mixture (greedy and pi_bar), the SAC module
  inside it and the CPG alone.
- ``alone``: the same SAC module trained alone (``experiment=single``), 10k uniform random frames first.
- ``stock``: torchrl's ``sota-implementations/sac`` (``bench/sac_parity.py``'s loop, 10k random frames
  first); it does not resume. Writes ``docs/prior/<task>/stock_s<seed>.csv``.
- ``report``: per curve, the mean over seeds at every evaluation, the AUC (mean of the evaluations from
  ``--every`` frames to ``--frames``) of every seed with its mean and range, the first frame and training
  seconds at which each seed's mean return reaches ``--reach``, the targets, and a figure with seed bands.
  On cheetah-run the table has a row of the published state-based SAC (``PUBLISHED``: TD-MPC2's, whose
  100k steps are 200k control steps, as its wrapper repeats each action twice), compared at 100k frames.
- ``sweep``: the whole comparison in one command. For each of ``--seeds`` (in order) each of ``--sides``
  (mixture, alone, stock) runs as its own process of this script, ``--jobs`` at a time, one thread each,
  its output in ``<runs>/logs/<side>_s<seed>.log``; a finished run (its ``baselines.json``, in its folder or
  in its summary under ``--export``, or the stock side's CSV) is skipped, an unfinished one resumes; then
  ``report`` over everything under ``--export`` (or ``--runs``) and ``--stock-dir``. Hydra overrides after
  ``--`` go to every recipe run, ``--mixture KEY=VALUE ...`` to the mixture's only.

    python bench/prior_vs_sac.py mixture --seed 0
    python bench/prior_vs_sac.py alone --seed 0
    python bench/prior_vs_sac.py stock --seed 0 --rl-repo PATH      # a checkout of pytorch/rl
    python bench/prior_vs_sac.py report --figure prior_vs_sac.png   # every run under runs/prior/<task>
    python bench/prior_vs_sac.py sweep --seeds 0 1 2 --jobs 2 --rl-repo PATH --export docs/prior/HalfCheetah-v5

Training seconds are collection and updates on this machine (``train/seconds`` of a run; the stock loop
timed the same way), evaluations excluded. ``--export docs/prior/HalfCheetah-v5`` copies each run's summary
(``export_summary``) for the docs.
"""
from __future__ import annotations

import argparse
import csv
import functools
import re
import statistics
import sys
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
from jobs import Job, finished_here_or_exported, run_jobs, split_overrides  # noqa: E402
RUNS = ROOT / "runs" / "prior"
DOCS = ROOT / "docs" / "prior"
TASKS = {"gymnasium": "HalfCheetah-v5", "dm_control": "cheetah-run"}
MODULE = "sac2_nn256"
# curve label -> (run kind, the run's eval folder, the file)
CURVES = {
    "mixture (greedy)": ("mixture", "mixture", "return.csv"),
    "pi_bar (Eq. 1)": ("mixture", "mixture_stochastic", "return.csv"),
    "SAC inside the mixture": ("mixture", MODULE, "return.csv"),
    "CPG alone": ("mixture", "cpg", "return.csv"),
    "CPG alone, with its noise": ("mixture", "cpg", "return_stochastic.csv"),
    "SAC alone": ("alone", MODULE, "return.csv"),
}
# the curves drawn in the figure's second panel: each policy with its own exploration
EXPLORING = ("pi_bar (Eq. 1)", "CPG alone, with its noise", "stock SAC, stochastic")
# one colour per policy in both panels: the mixture (greedy | pi_bar), the CPG, stock SAC
COLOURS = {"mixture (greedy)": "C0", "pi_bar (Eq. 1)": "C0", "SAC inside the mixture": "C1", "CPG alone": "C2",
           "CPG alone, with its noise": "C2", "SAC alone": "C3", "stock SAC": "C4", "stock SAC, stochastic": "C4"}

# The mixture's configuration (docs/results.md, "cpg_sac, the kept configuration"): Alg. 2's selection, one module
# per episode; Eq. 2's values from the arbiter, 50-step targets, twin heads, trained on the windows its module acted
# on among the newest 20k frames; weights over the gaps to the mean, divided by their running scale, beta 0.25.
KEPT = ["experiment.mode=episodic", "agent.mixing_source=arbiter", "agent.arbiter.scale=gap", "agent.beta=0.25",
        "agent.arbiter.n_steps=50", "agent.arbiter.num_qvalue_nets=2", "agent.arbiter.acted_only=true",
        "agent.arbiter.recent_frames=20000"]
PRESETS = {"kept": KEPT, "none": []}  # --preset: what the mixture's overrides start from

# A published figure to compare against, by task: its curve name, {seed: {its steps: mean return}} and a note.
# TD-MPC2's SAC baseline (github.com/nicklashansen/tdmpc2, results/sac/cheetah-run.csv, seeds 1 to 3): its
# dm_control wrapper repeats each action for 2 control steps and its trainer counts one step per action, so its
# 100k steps are 200k control steps (1,000-step episodes of 500 actions); our frames are control steps.
PUBLISHED = {
    "cheetah-run": ("published SAC (TD-MPC2), 100k of its steps = 200k control steps",
                    {1: {100_000: 362.4}, 2: {100_000: 236.9}, 3: {100_000: 331.1}},
                    "at twice the control steps of our 100k frames"),
}


def protocol(args) -> list[str]:
    return [f"env.task={args.task}", f"env.backend={args.backend}", f"seed={args.seed}", f"collector.total_frames={args.frames}",
            "collector.frames_per_batch=1000", "collector.updates_per_frame=1", f"eval.every_frames={args.every}",
            f"eval.episodes={args.episodes}", "eval.same_initial_states=true", "eval.stochastic_modules=true",
            f"checkpoint.every_frames={args.every}", f"threads={args.threads}", "logger.progress=false"]


def run_recipe(overrides: list[str]) -> None:
    from hydra import compose, initialize_config_dir

    from crail_torchrl.recipe import CONFIG_DIR, run

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("config", overrides=overrides)
    run(cfg)


def default_label(kind: str) -> str:
    return "cpg_sac" if kind == "mixture" else f"single_{MODULE}"


def run_dir(args, kind: str) -> Path:
    return Path(args.runs) / f"{args.label or default_label(kind)}_s{args.seed}"


def run_mixture(args) -> None:
    run_recipe(["experiment=cpg_sac", *PRESETS[args.preset], f"run_dir={run_dir(args, 'mixture')}", *protocol(args),
                *args.overrides])


def run_alone(args) -> None:
    run_recipe(["experiment=single", "experiment.module=sac2-nn256", "collector.init_random_frames=10000",
                f"run_dir={run_dir(args, 'alone')}", *protocol(args), *args.overrides])


def run_stock(args) -> Path:
    from torchrl.envs.utils import ExplorationType

    from crail_torchrl.envs import make_env
    from crail_torchrl.recipe.evaluation import EpisodeBatch, episode_seeds, evaluate
    from sac_parity import stock_sac

    make_eval_env = functools.partial(make_env, args.task, args.backend, seed=args.seed + 1000, max_episode_steps=1000)
    eval_env = make_eval_env()  # the recipe's
    seeds = episode_seeds(args.seed, args.episodes)
    batch = EpisodeBatch(make_eval_env, seeds) if len(seeds) > 1 else None  # as the recipe's eval.batched
    rows = []

    def on_eval(frames, seconds, actor):
        greedy = evaluate(actor, eval_env, args.episodes, 1000, ExplorationType.DETERMINISTIC, seeds=seeds, batch=batch)
        stochastic = evaluate(actor, eval_env, args.episodes, 1000, ExplorationType.RANDOM, seeds=seeds, batch=batch)
        rows.append((frames, greedy, stochastic, seconds))
        print(f"stock s{args.seed} {frames} frames: {greedy:.1f} (stochastic {stochastic:.1f}), {seconds:.0f} s",
              flush=True)

    stock_sac(args.rl_repo, args.seed, args.frames, on_eval, args.task, args.backend, every=args.every)
    path = Path(args.stock_dir) / f"stock_s{args.seed}.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["frames", "return", "return_stochastic", "seconds"])
        writer.writerows(rows)
    return path


# ----------------------------------------------------------------------------- sweep
SIDES = ("mixture", "alone", "stock")


def finished(args, side: str, seed: int) -> bool:
    """Whether the side has finished: the stock CSV, or the run's ``baselines.json`` in its folder or in its
    summary under ``--export`` (a run of another machine, whose folder is not here). A run finished here
    whose summary is not there yet is copied there."""
    if side == "stock":
        return (Path(args.stock_dir) / f"stock_s{seed}.csv").is_file()
    label = (args.label if side == "mixture" else None) or default_label(side)  # the sweep labels the mixture only
    return finished_here_or_exported(Path(args.runs) / f"{label}_s{seed}", Path(args.export) if args.export else None,
                                     export)


def export(run: Path, dest: Path) -> None:
    """The run's summary (evaluations, weights, train scalars with their seconds) in ``dest/<run name>``."""
    from crail_torchrl.recipe.run_dir import export_summary

    written = export_summary(run, dest / run.name)
    print(f"copied {len(written)} files of {run} to {dest / run.name}", flush=True)


def side_command(args, side: str, seed: int) -> list[str]:
    """This script's command line for one side and seed, with the sweep's protocol."""
    cmd = [sys.executable, str(Path(__file__).resolve()), side, "--seed", str(seed), "--backend", args.backend,
           "--frames", str(args.frames), "--every", str(args.every), "--episodes", str(args.episodes),
           "--runs", args.runs, "--stock-dir", args.stock_dir, "--threads", str(args.threads)]
    if side == "stock":
        return [*cmd, "--rl-repo", args.rl_repo]
    if side == "mixture":
        cmd += ["--preset", args.preset, *(["--label", args.label] if args.label else [])]
    if args.export:
        cmd += ["--export", args.export]
    return [*cmd, "--", *args.overrides, *(args.mixture if side == "mixture" else [])]


def sweep(args) -> list[str]:
    """Every side of every seed, ``--jobs`` processes at a time; then the report. Returns the failed jobs."""
    unknown = [side for side in args.sides if side not in SIDES]
    if unknown:
        raise SystemExit(f"unknown sides {unknown}; valid: {list(SIDES)}.")
    if "stock" in args.sides and not (Path(args.rl_repo or "") / "sota-implementations" / "sac" / "utils.py").is_file():
        raise SystemExit(f"the stock side needs a checkout of pytorch/rl: no sota-implementations/sac under "
                         f"--rl-repo {args.rl_repo!r} (or leave stock out of --sides)")
    logs = Path(args.runs) / "logs"
    jobs = [Job(f"{side} s{seed}", side_command(args, side, seed), logs / f"{side}_s{seed}.log",
                functools.partial(finished, args, side, seed)) for seed in args.seeds for side in args.sides]
    failed = run_jobs(jobs, args.jobs)
    args.runs_to_report = [str(p) for p in sorted(Path(args.export).glob("*_s*"))] if args.export else []
    report(args)
    if failed:
        print(f"failed: {', '.join(failed)}", flush=True)
    return failed


# ----------------------------------------------------------------------------- report
def read_scalar(path: Path) -> dict[int, float]:
    if not path.is_file():
        return {}
    with path.open(newline="") as f:
        return {int(float(step)): float(value) for step, value in csv.reader(f) if step}


def seed_of(folder: Path) -> tuple[str, int]:
    match = re.fullmatch(r"(.*)_s(\d+)", folder.name)
    if match is None:
        raise SystemExit(f"{folder}: a run folder's name must end in _s<seed>, got {folder.name!r}.")
    return match.group(1), int(match.group(2))


def collect(folders: list[Path], stock_dir: Path) -> dict[str, dict[int, tuple[dict[int, float], dict[int, float]]]]:
    """curve -> seed -> ({frame: mean return}, {frame: training seconds})."""
    curves: dict[str, dict] = {}
    for folder in folders:
        if not (folder / "run.json").is_file():
            continue
        label, seed = seed_of(folder)
        kind = "alone" if label.startswith("single_") else "mixture"
        seconds = read_scalar(folder / "logs" / "scalars" / "train" / "seconds.csv")
        for curve, (want, policy, name) in CURVES.items():
            values = read_scalar(folder / "logs" / "scalars" / "eval" / policy / name)
            if want == kind and values:
                key = curve if kind == "alone" else f"{curve} [{label}]"
                curves.setdefault(key, {})[seed] = (values, seconds)
    for path in sorted(stock_dir.glob("stock_s*.csv")):
        seed = int(path.stem.rsplit("_s", 1)[1])
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
        for curve, column in (("stock SAC", "return"), ("stock SAC, stochastic", "return_stochastic")):
            curves.setdefault(curve, {})[seed] = ({int(r["frames"]): float(r[column]) for r in rows},
                                                 {int(r["frames"]): float(r["seconds"]) for r in rows})
    return curves


def auc(values: dict[int, float], every: int, frames: int) -> float | None:
    """The mean of the evaluations at every, 2 every, ..., frames; None if one is missing."""
    points = range(every, frames + 1, every)
    if any(f not in values for f in points):
        return None
    return statistics.mean(values[f] for f in points)


def first_reach(values: dict[int, float], seconds: dict[int, float], level: float) -> tuple[int, float | None] | None:
    """The first evaluation frame (after 0) whose mean return is >= level, and the training seconds then."""
    for frame in sorted(f for f in values if f > 0):
        if values[frame] >= level:
            logged = [s for f, s in seconds.items() if f <= frame]
            return frame, (seconds[max(f for f in seconds if f <= frame)] if logged else None)
    return None


def seed_mean(curve: dict[int, tuple[dict, dict]], frame: int) -> float | None:
    values = [v[frame] for v, _ in curve.values() if frame in v]
    return statistics.mean(values) if len(values) == len(curve) and values else None


def report_rows(curves: dict, every: int, frames: int, reach: float) -> list[dict]:
    rows = []
    for name, seeds in curves.items():
        aucs = {s: auc(v, every, frames) for s, (v, _) in sorted(seeds.items())}
        done = [a for a in aucs.values() if a is not None]
        rows.append({
            "curve": name, "seeds": sorted(seeds), "auc": aucs,
            "auc_mean": statistics.mean(done) if len(done) == len(aucs) else None,
            "auc_range": (min(done), max(done)) if done else None,
            "at_end": seed_mean(seeds, frames),
            "reach": {s: first_reach(v, t, reach) for s, (v, t) in sorted(seeds.items())},
            "means": {f: seed_mean(seeds, f) for f in range(every, frames + 1, every)},
        })
    return rows


def fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:,.0f}"


def targets(rows: dict[str, dict], label: str, every: int, frames: int) -> list[str]:
    """The comparison's targets for the mixture runs of one label."""
    out = []
    greedy, cpg, stock = rows.get(f"mixture (greedy) [{label}]"), rows.get(f"CPG alone [{label}]"), rows.get("stock SAC")
    if greedy and cpg:
        ratios = [(g / c, f) for f in greedy["means"] if (g := greedy["means"][f]) is not None and (c := cpg["means"][f])]
        if ratios:  # over the evaluations that every seed has reached (a run may still be under way)
            worst = min(ratios)
            out.append(f"greedy mixture / CPG alone, seed means from {every:,} frames on: lowest {worst[0]:.2f} "
                       f"(at {worst[1]:,}); target >= 0.9")
        else:
            out.append(f"greedy mixture / CPG alone: no evaluation from {every:,} frames on that every seed has reached")
    if greedy and stock and greedy["at_end"] is not None and stock["at_end"] is not None:
        out.append(f"at {frames:,} frames: greedy mixture {fmt(greedy['at_end'])}, stock SAC {fmt(stock['at_end'])}; "
                   f"target: at least stock's")
    if greedy and stock and greedy["auc_mean"] and stock["auc_mean"]:
        out.append(f"AUC greedy mixture / stock SAC: {greedy['auc_mean'] / stock['auc_mean']:.2f}; target >= 1.35 "
                   f"(stretch 1.5)")
    inside, alone = rows.get(f"SAC inside the mixture [{label}]"), rows.get("SAC alone")
    if inside and alone and inside["auc_mean"] is not None and alone["auc_mean"] is not None:
        out.append(f"AUC SAC inside the mixture {fmt(inside['auc_mean'])} against SAC alone {fmt(alone['auc_mean'])}; "
                   f"target: higher")
    return [f"{label}: {line}" for line in out]


def report(args) -> list[dict]:
    folders = [Path(p) for p in args.runs_to_report] or sorted(Path(args.runs).glob("*_s*"))
    curves = collect(folders, Path(args.stock_dir))
    if not curves:
        raise SystemExit(f"no runs under {[str(f) for f in folders]} and no stock_s*.csv under {args.stock_dir}.")
    published = PUBLISHED.get(args.task)
    in_table = dict(curves)
    if published is not None:  # in the table, not the figure, whose frames are control steps
        in_table[published[0]] = {seed: (values, {}) for seed, values in published[1].items()}
    rows = report_rows(in_table, args.every, args.frames, args.reach)
    print(f"AUC: the mean of the evaluations from {args.every:,} to {args.frames:,} frames "
          f"({args.episodes} episodes each); range over seeds; 'reach': first frame (training seconds) at >= {args.reach:,.0f}")
    print("| curve | seeds | AUC by seed | AUC mean (range) | at end | reach by seed |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        by_seed = ", ".join(f"s{s} {fmt(a)}" for s, a in r["auc"].items())
        span = "" if r["auc_range"] is None else f" ({fmt(r['auc_range'][0])} to {fmt(r['auc_range'][1])})"
        reach = ", ".join(f"s{s} " + ("not reached" if v is None else f"{v[0]:,} ({fmt(v[1])} s)")
                          for s, v in r["reach"].items())
        print(f"| {r['curve']} | {len(r['seeds'])} | {by_seed} | {fmt(r['auc_mean'])}{span} | {fmt(r['at_end'])} | {reach} |")
    labels = sorted({r["curve"].rsplit(" [", 1)[1][:-1] for r in rows if r["curve"].endswith("]")})
    by_name = {r["curve"]: r for r in rows}
    for label in labels:
        for line in targets(by_name, label, args.every, args.frames):
            print(line)
        greedy = by_name.get(f"mixture (greedy) [{label}]", {}).get("at_end")
        if published is not None and greedy is not None and by_name[published[0]]["at_end"] is not None:
            alone = by_name.get("SAC alone", {}).get("at_end")
            print(f"{label}: at {args.frames:,} frames: greedy mixture {fmt(greedy)}, SAC alone {fmt(alone)}, "
                  f"{published[0]} {fmt(by_name[published[0]]['at_end'])} ({published[2]})")
    if args.figure:
        figure(curves, args.figure, args.task)
    return rows


def figure(curves: dict, path: str, task: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 5), sharey=True)
    for name, seeds in curves.items():
        frames = sorted(set.intersection(*(set(v) for v, _ in seeds.values())))
        if not frames:
            continue
        base = name.split(" [")[0]
        ax = axes[1] if base in EXPLORING else axes[0]
        table = torch.tensor([[v[f] for f in frames] for v, _ in seeds.values()])
        # the greedy mixture acts as the CPG, then as its SAC module: drawn dashed on top so that it shows over both
        on_top = {"linestyle": "--", "linewidth": 2.5, "zorder": 5} if name.startswith("mixture (greedy)") else {}
        label = f"{name} ({len(seeds)} seed{'s' if len(seeds) > 1 else ''})"
        line, = ax.plot(frames, table.mean(0), marker=".", label=label, color=COLOURS.get(base), **on_top)
        ax.fill_between(frames, table.min(0).values, table.max(0).values, color=line.get_color(), alpha=0.15)
    for ax, title in zip(axes, ("deterministic: mean actions, the greedy mixture", "with each policy's exploration")):
        ax.set_xlabel("frames (env steps)")
        ax.set_title(title, fontsize=10)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("mean return")
    fig.suptitle(f"{task}: mean over seeds, band min to max")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


def main(argv: list[str] | None = None) -> None:
    argv, overrides = split_overrides(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("side", choices=["mixture", "alone", "stock", "report", "sweep"])
    parser.add_argument("runs_to_report", nargs="*", help="report: run folders (default: every one under --runs)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--backend", choices=sorted(TASKS), default="gymnasium",
                        help="gymnasium: HalfCheetah-v5; dm_control: cheetah-run")
    parser.add_argument("--frames", type=int, default=100_000)
    parser.add_argument("--every", type=int, default=10_000, help="frames between evaluations")
    parser.add_argument("--episodes", type=int, default=5, help="episodes per evaluation")
    parser.add_argument("--label", default=None, help="run folder name before _s<seed> (default: cpg_sac, single_sac2_nn256)")
    parser.add_argument("--runs", default=None, help="where the runs live (default: runs/prior/<task>)")
    parser.add_argument("--stock-dir", default=None,
                        help="where stock_s<seed>.csv are written and read (default: docs/prior/<task>)")
    parser.add_argument("--rl-repo", default=None, help="stock: a checkout of pytorch/rl")
    parser.add_argument("--reach", type=float, default=4000.0, help="report: the return to reach")
    parser.add_argument("--figure", default=None, help="report: write the figure here")
    parser.add_argument("--export", default=None, help="mixture, alone: copy the finished run's summary into this folder")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="sweep: the seeds, in order")
    parser.add_argument("--sides", nargs="+", default=list(SIDES), help=f"sweep: any of {list(SIDES)}")
    parser.add_argument("--jobs", type=int, default=1, help="sweep: processes at once (one core each)")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="kept",
                        help="mixture: kept (KEPT, the reported configuration) or none (experiment=cpg_sac's defaults); "
                             "overrides after -- win")
    parser.add_argument("--mixture", nargs="*", default=[], metavar="KEY=VALUE",
                        help="sweep: hydra overrides for the mixture's runs only")
    args = parser.parse_args(argv)
    args.overrides = overrides
    args.task = TASKS[args.backend]
    args.runs = args.runs or str(RUNS / args.task)
    args.stock_dir = args.stock_dir or str(DOCS / args.task)
    if args.side == "report":
        report(args)
        return
    if args.side == "sweep":
        if args.runs_to_report:
            parser.error(f"run folders are read by report only, got {args.runs_to_report}")
        if args.jobs < 1:
            parser.error(f"--jobs must be at least 1, got {args.jobs}")
        sys.exit(1 if sweep(args) else 0)
    if args.runs_to_report:
        parser.error(f"run folders are read by report only, got {args.runs_to_report}")
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    if args.side == "stock":
        print(f"wrote {run_stock(args)}")
        return
    (run_mixture if args.side == "mixture" else run_alone)(args)
    if args.export:
        export(run_dir(args, args.side), Path(args.export))


if __name__ == "__main__":
    main()
