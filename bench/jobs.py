"""Processes of a sweep, a few at a time: each job is one command with its own log, one core each.

A job whose ``finished`` test holds when its turn comes is skipped, so a sweep run again after an
interruption starts only what is left (the recipe's runs resume from their checkpoints on their own);
``on_success`` runs when a job's process exits with status 0.
"""
from __future__ import annotations

import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path


def split_overrides(argv: list[str]) -> tuple[list[str], list[str]]:
    """``(arguments, overrides)``: a script's command line split at ``--``, the hydra overrides after it."""
    if "--" not in argv:
        return list(argv), []
    return argv[:argv.index("--")], argv[argv.index("--") + 1:]


@dataclass
class Job:
    name: str
    command: list[str]
    log: Path
    finished: Callable[[], bool]
    on_success: Callable[[], object] | None = None


def finished_here_or_exported(run: Path, export: Path | None, copy: Callable[[Path, Path], object],
                              marker: str = "baselines.json") -> bool:
    """Whether ``run`` has finished (its ``marker``, written by a run's last step), in its folder or in its
    summary ``export/<run name>`` (a run of another machine, whose folder is not here). A run finished here
    whose summary is not there yet is copied there with ``copy(run, export)``."""
    exported = export is not None and (export / run.name / marker).is_file()
    if not (run / marker).is_file():
        return exported
    if export is not None and not exported:
        copy(run, export)
    return True


def run_jobs(jobs: list[Job], at_once: int, poll_s: float = 0.2) -> list[str]:
    """Runs ``jobs`` in order, ``at_once`` processes at a time, each one's output appended to its log.
    Prints one line per job as it starts, is skipped and ends. Returns the failed ones, with their logs."""
    if at_once < 1:
        raise ValueError(f"at_once must be at least 1, got {at_once}")
    queue, running, failed = list(jobs), {}, []
    while queue or running:
        while queue and len(running) < at_once:
            job = queue.pop(0)
            if job.finished():
                print(f"{job.name}: finished before, skipped", flush=True)
                continue
            job.log.parent.mkdir(parents=True, exist_ok=True)
            print(f"{job.name}: started, output in {job.log}", flush=True)
            with job.log.open("a") as out:
                running[job.name] = (job, subprocess.Popen(job.command, stdout=out, stderr=subprocess.STDOUT))
        for name, (job, proc) in list(running.items()):
            if proc.poll() is not None:
                del running[name]
                print(f"{name}: {'done' if proc.returncode == 0 else f'failed (rc {proc.returncode})'}", flush=True)
                if proc.returncode != 0:
                    failed.append(f"{name} (see {job.log})")
                elif job.on_success is not None:
                    job.on_success()
        time.sleep(poll_s)
    return failed
