"""The like-for-like protocol of the mixture, as one resumable sweep per task.

Every configuration is a run of ``recipes/train.py`` under one protocol: ``--frames`` frames (20k), ``--episodes``
episodes (10) every ``--every`` frames (5k), greedy and stochastic, every policy of one evaluation from the same
initial states (``eval.same_initial_states``), and no env step off the frames axis (nothing calibrates). Each run
lives in ``<runs>/<config>_<task>_s<seed>`` (``runs/protocol``), the folder name that ``bench/protocol_table.py``
and ``bench/rank_agreement.py`` group by.

- ``list``: the configurations and their overrides.
- ``sweep``: every ``--configs`` x ``--seeds`` (seed by seed, in order), ``--jobs`` runs at a time, one thread
  each, each run's output in ``<runs>/logs/``. A finished run (its ``baselines.json``, in its folder or in
  its summary under ``--export``) is skipped, an interrupted one resumes from its checkpoint; with
  ``--export``, each finished run's summary (evaluations, weights, mixing values and train scalars, without
  its checkpoint, losses or timings) is copied there. Then ``report``. Hydra overrides after ``--`` go to
  every run.
- ``report``: the table of every policy's AUC over seeds (``bench/protocol_table.py``) and the protocol's
  targets, computed from the runs' CSVs: pi_bar of ``--primary`` against the best module alone (stochastic),
  CLIS and Eq. 2; its greedy mixture against the best module of its own run at the last evaluation; the rank
  agreement of its weights (and Eq. 2's) from ``--rank-from`` frames; with ``--figure``, each mixture run's
  weights beside its modules' returns (``bench/rank_agreement.py``).

    python bench/protocol.py list
    python bench/protocol.py sweep --task HalfCheetah-v5 --seeds 0 1 2 --jobs 2 --export docs/protocol
    python bench/protocol.py report docs/protocol --task HalfCheetah-v5

AUC is the mean of a policy's evaluations from ``--every`` to ``--frames`` frames (5k, 10k, 15k, 20k). pi_bar
(``mixture_stochastic``, Eq. 1) is the paper's CRAIL policy; the greedy mixture (``mixture``, the top-weighted
module's mean action) is our addition. A module alone is scored by its own stochastic policy.
"""
from __future__ import annotations

import argparse
import functools
import json
import math
import re
import shutil
import sys
from pathlib import Path
from statistics import mean

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
from jobs import Job, finished_here_or_exported, run_jobs, split_overrides  # noqa: E402
from protocol_table import markdown, table  # noqa: E402
from rank_agreement import agreement, figure  # noqa: E402

ARBITER = ["agent.mixing_source=arbiter", "agent.arbiter.scale=gap", "agent.beta=6.0"]  # the scale-free beta 6
MODULES = ("sac-nn", "sac-rbf", "dpg-nn", "dpg-rbf", "reinforce-nn", "reinforce-rbf", "sac2-nn256")
CONFIGS: dict[str, tuple[str, list[str]]] = {
    "crail_arbiter_gap_b6": ("CRAIL, the arbiter's values, scale-free beta 6", ["experiment=crail", *ARBITER]),
    "crail_own": ("CRAIL, each module's own V_i (the paper's Eq. 2)", ["experiment=crail", "agent.mixing_source=own"]),
    "clis_arbiter_gap_b6": ("CLIS (eta = 0), the arbiter's values, scale-free beta 6", ["experiment=clis", *ARBITER]),
    "clis_own": ("CLIS (eta = 0), each module's own V_i", ["experiment=clis", "agent.mixing_source=own"]),
    **{f"single_{m}": (f"{m} trained alone", ["experiment=single", f"experiment.module={m}"]) for m in MODULES},
    # options measured beside the protocol (not in its default list)
    "crail_arbiter": ("CRAIL, the arbiter at the paper's beta 0.05", ["experiment=crail", "agent.mixing_source=arbiter"]),
    "crail_arbiter_gap_b2": ("CRAIL, the arbiter, scale-free beta 2",
                             ["experiment=crail", "agent.mixing_source=arbiter", "agent.arbiter.scale=gap", "agent.beta=2.0"]),
    "crail_arbiter_gap_b2_twin": ("as crail_arbiter_gap_b2, the twin minimum",
                                  ["experiment=crail", "agent.mixing_source=arbiter", "agent.arbiter.scale=gap",
                                   "agent.beta=2.0", "agent.arbiter.num_qvalue_nets=2"]),
    "crail_arbiter_gap_b6_samples4": ("as crail_arbiter_gap_b6, each module scored over 4 action draws",
                                      ["experiment=crail", *ARBITER, "agent.arbiter.samples=4"]),
    "crail_arbiter_gap_b2_mixboot": ("as crail_arbiter_gap_b2, bootstrapping through the mixture",
                                     ["experiment=crail", "agent.mixing_source=arbiter", "agent.arbiter.scale=gap",
                                      "agent.beta=2.0", "agent.arbiter.bootstrap=mixture"]),
}
PROTOCOL = ["crail_arbiter_gap_b6", "crail_own", "clis_arbiter_gap_b6", "clis_own", *(f"single_{m}" for m in MODULES)]
FINISHED = "baselines.json"  # written by the run's last step


def folder_name(config: str, task: str, seed: int) -> str:
    return f"{config}_{task}_s{seed}"


def run_command(args, config: str, seed: int) -> list[str]:
    """``recipes/train.py``'s command line for one configuration and seed, with the protocol."""
    return [sys.executable, str(ROOT / "recipes" / "train.py"), "-m", f"hydra.sweep.dir={args.runs}",
            f"hydra.sweep.subdir={folder_name(config, args.task, seed)}", *CONFIGS[config][1], f"seed={seed}",
            f"env.task={args.task}", f"env.backend={args.backend}", f"collector.total_frames={args.frames}",
            f"eval.every_frames={args.every}", f"eval.episodes={args.episodes}", "eval.stochastic_modules=true",
            "eval.same_initial_states=true", f"threads={args.threads}", "logger.progress=false", *args.overrides]


def export(run: Path, dest: Path) -> Path:
    """The run's summary in ``dest/<run name>``: what the tables and figures read, without losses or timings."""
    from crail_torchrl.recipe.run_dir import export_summary

    out = dest / run.name
    export_summary(run, out, drop=("fps", "seconds"))
    shutil.rmtree(out / "logs" / "scalars" / "loss", ignore_errors=True)
    return out


def finished_and_exported(args, config: str, seed: int) -> bool:
    """Whether the run has finished, here or as a summary under ``--export`` (a run of another machine, whose
    folder is not here); copies a finished run's summary there if it is not yet."""
    def copy(run: Path, dest: Path) -> None:
        print(f"{run.name}: summary copied to {export(run, dest)}", flush=True)

    run = Path(args.runs) / folder_name(config, args.task, seed)
    return finished_here_or_exported(run, Path(args.export) if args.export else None, copy, FINISHED)


def sweep(args) -> list[str]:
    """Every configuration of every seed, ``--jobs`` at a time, each run's summary exported as it finishes;
    then the report. Returns the failed runs."""
    logs = Path(args.runs) / "logs"
    jobs = []
    for seed in args.seeds:
        for config in args.configs:
            name, finished = folder_name(config, args.task, seed), functools.partial(finished_and_exported, args, config, seed)
            jobs.append(Job(name, run_command(args, config, seed), logs / f"{name}.log", finished, on_success=finished))
    failed = run_jobs(jobs, args.jobs)
    report([Path(args.export or args.runs)], args)
    if failed:
        print(f"failed: {', '.join(failed)}", flush=True)
    return failed


# ----------------------------------------------------------------------------- report
def task_runs(folders: list[Path], task: str) -> list[Path]:
    """The run folders of ``task`` among ``folders`` (a run folder, or a folder of them)."""
    runs = []
    for folder in folders:
        for run in ([folder] if (folder / "run.json").is_file() else sorted(folder.iterdir()) if folder.is_dir() else []):
            if (run / "run.json").is_file() and re.fullmatch(rf".+_{re.escape(task)}_s\d+", run.name):
                runs.append(run)
    return runs


def targets(runs: list[Path], rows: list[dict], args) -> list[str]:
    """The protocol's targets, each computed from the runs' CSVs, as lines of text."""
    def group(config: str) -> str:
        return f"{config}_{args.task}"

    def seeds(row: dict) -> str:
        aucs = list(row["aucs"].values())
        return f"{mean(aucs):.0f} over {len(aucs)} seed(s), {min(aucs):.0f} to {max(aucs):.0f}"

    pi_bar = {r["group"]: r for r in rows if r["policy"] == "mixture_stochastic"}
    primary = pi_bar.get(group(args.primary))
    lines = [f"Targets for {args.primary} on {args.task} (AUC from {args.every} to {args.frames} frames):"]
    if primary is None:
        return [*lines, f"  no finished run of {args.primary} yet"]
    value = mean(primary["aucs"].values())

    def against(label: str, other: dict | None) -> str:
        if other is None:
            return f"  pi_bar AUC {seeds(primary)} against {label}: not run yet"
        verdict = "met" if value >= mean(other["aucs"].values()) else "not met"
        if min(len(primary["aucs"]), len(other["aucs"])) < len(args.seeds):
            verdict += f" on the seeds run so far (the protocol has {len(args.seeds)})"
        return f"  pi_bar AUC {seeds(primary)} >= {label} {seeds(other)}: {verdict}"

    # a module alone, scored stochastically: its own stochastic policy (eval.stochastic_modules)
    alone = [r for r in rows if r["group"].startswith("single_") and r["policy"].endswith(" (stochastic)")]
    best = max(alone, key=lambda r: mean(r["aucs"].values()), default=None)
    lines.append(against(f"best module alone, stochastic ({best['group'].removesuffix('_' + args.task)})"
                         if best else "the best module alone", best))
    for config in ("clis_arbiter_gap_b6", "clis_own", "crail_own"):
        lines.append(against(config, pi_bar.get(group(config))))
    within, counted = 0, 0
    for run in runs:
        if not run.name.startswith(group(args.primary) + "_s"):
            continue
        ev = {r["policy"]: r for r in table([run], args.frames, args.frames, None)}
        modules = json.loads((run / "run.json").read_text())["modules"]
        if "mixture" not in ev or not all(m in ev for m in modules):
            continue
        greedy = next(iter(ev["mixture"]["finals"].values()))
        top, best_module = max((next(iter(ev[m]["finals"].values())), m) for m in modules)
        counted += 1
        within += greedy >= top - 100
        lines.append(f"  {run.name}: greedy mixture {greedy:.0f} at {args.frames}, its best module {best_module} {top:.0f}")
    lines.append(f"  greedy mixture within 100 of its run's best module at {args.frames}: {within} of {counted} run(s)")
    for config in (args.primary, "crail_own"):
        rhos = []
        for run in runs:
            if run.name.startswith(group(config) + "_s"):
                rho = [r["rho"] for r in agreement(run, args.rank_from, args.every) if not math.isnan(r["rho"])]
                if rho:
                    rhos.append(mean(rho))
        if rhos:
            lines.append(f"  rank agreement from {args.rank_from} frames, {config}: mean {mean(rhos):+.2f} "
                         f"({', '.join(f'{r:+.2f}' for r in rhos)})")
    return lines


def report(folders: list[Path], args) -> None:
    runs = task_runs(folders, args.task)
    if not runs:
        raise SystemExit(f"no run folders of {args.task} under {[str(f) for f in folders]}")
    rows = table(runs, args.every, args.frames, None)
    print("\n".join(markdown(rows, args.every, args.frames)))
    print("\n".join(targets(runs, rows, args)))
    if args.figure is not None:  # each mixture run's weights beside its modules' returns
        for run in runs:
            if len(json.loads((run / "run.json").read_text())["modules"]) > 1:
                print(f"figure: {figure(run, args.figure, 'greedy')}")


def main(argv: list[str] | None = None) -> None:
    argv, overrides = split_overrides(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("command", choices=["list", "sweep", "report"])
    parser.add_argument("folders", nargs="*", type=Path, help="report: run folders or folders of them (default: --runs)")
    parser.add_argument("--task", default="HalfCheetah-v5")
    parser.add_argument("--backend", choices=["gymnasium", "dm_control"], default="gymnasium")
    parser.add_argument("--configs", nargs="+", default=PROTOCOL, help="sweep: configurations (list names them)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--jobs", type=int, default=1, help="sweep: runs at once (one core each)")
    parser.add_argument("--frames", type=int, default=20_000)
    parser.add_argument("--every", type=int, default=5_000, help="frames between evaluations")
    parser.add_argument("--episodes", type=int, default=10, help="episodes per evaluation")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--runs", default="runs/protocol", help="where the runs live")
    parser.add_argument("--export", default=None, help="sweep: copy each finished run's summary here")
    parser.add_argument("--primary", default="crail_arbiter_gap_b6", help="report: the configuration the targets are about")
    parser.add_argument("--figure", type=Path, default=None,
                        help="report: a folder for each mixture run's weights beside its modules' returns")
    parser.add_argument("--rank-from", type=int, default=None, help="report: first evaluation of the rank agreement "
                        "(default: half of --frames)")
    args = parser.parse_args(argv)
    args.overrides = overrides
    args.rank_from = args.frames // 2 if args.rank_from is None else args.rank_from
    unknown = [c for c in [*args.configs, args.primary] if c not in CONFIGS]
    if unknown:
        parser.error(f"unknown configurations {unknown}; valid: {list(CONFIGS)}")
    if args.jobs < 1:
        parser.error(f"--jobs must be at least 1, got {args.jobs}")
    if args.command == "list":
        for name, (what, config) in CONFIGS.items():
            print(f"{name}{' (protocol)' if name in PROTOCOL else ''}: {what}\n    {' '.join(config)}")
    elif args.command == "sweep":
        if args.folders:
            parser.error(f"run folders are read by report only, got {[str(f) for f in args.folders]}")
        sys.exit(1 if sweep(args) else 0)
    else:
        report(args.folders or [Path(args.runs)], args)


if __name__ == "__main__":
    main()
