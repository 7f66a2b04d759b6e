"""What a run folder holds and what its logs are called: defined once, for the writer and the readers.

The training loop writes these names (:class:`RunLogger`), and the figures
(:mod:`crail_torchrl.recipe.plots`), the summary and the resume read them back::

    <run_dir>/run.json                               label, experiment, task, task_id, backend, seed, modules
    <run_dir>/config.yaml                            the configuration the run started with
    <run_dir>/baselines.json                         the baselines' returns, and "episodes": how many they scored
    <run_dir>/logs/scalars/<key>.csv                 every scalar, torchrl's CSV format (step,value)
    <run_dir>/logs/module_set.csv                    each change of the set of modules: frame,change,module,reason
    <run_dir>/checkpoint/                            state.pt, buffer.pt, manifest.json
    <run_dir>/figures/, <run_dir>/videos/

Scalar keys (``<key>`` above): :func:`eval_key` (``eval/<policy>/return``, ``eval/<module>/value``, ...),
:func:`weights_key` (``weights/<module>``), :func:`mixing_value_key`, :func:`loss_key`, the ``train/*``
constants. The logger is imported when a :class:`RunLogger` is made, so that readers need no torchrl.
"""
from __future__ import annotations

import csv
import os
from pathlib import Path
from typing import Any

__all__ = [
    "BASELINES", "BASELINES_JSON", "BASELINE_EPISODES", "CALIBRATION_FRAMES", "CHECKPOINT", "CONFIG_YAML",
    "EPISODE_RETURN", "EVAL", "FIGURES", "FPS", "LOGS", "MASS_SCALE", "MIXTURE", "MIXTURE_STOCHASTIC", "MODULE_SET", "RUN_JSON",
    "RunLogger", "SCALARS", "SECONDS", "VIDEOS", "WEIGHTS", "calibration_key", "eval_key", "learner_version_key", "loss_key",
    "log_module_change", "mixing_value_key", "module_changes", "scalar_csv", "scalars_dir", "truncate_module_changes",
    "weights_key",
]

RUN_JSON = "run.json"
CONFIG_YAML = "config.yaml"
CHECKPOINT = "checkpoint"
FIGURES = "figures"
VIDEOS = "videos"
LOGS = "logs"  # the logger's experiment folder under run_dir
SCALARS = "scalars"  # torchrl's CSVLogger folder under it
MODULE_SET = "module_set.csv"  # under LOGS: frame, change ("retire" | "add"), module, reason
BASELINES_JSON = "baselines.json"
BASELINES = ("zero action", "uniform random")  # baselines.json: the return of each baseline policy,
BASELINE_EPISODES = "episodes"  # and the number of episodes they were scored on

EVAL = "eval"  # eval/<policy>/<quantity>
WEIGHTS = "weights"  # weights/<module>
MIXTURE = "mixture"  # the eval folder of the mixture policy (greedy)
MIXTURE_STOCHASTIC = "mixture_stochastic"  # the eval folder of the mixture acting stochastically (pi_bar)
EPISODE_RETURN = "train/episode_return"
FPS = "train/fps"
SECONDS = "train/seconds"
MASS_SCALE = "train/mass_scale"
CALIBRATION_FRAMES = "train/calibration_frames"


def scalars_dir(run_dir: str | Path) -> Path:
    """``run_dir/logs/scalars``: the CSV copy of every scalar, whatever the logger."""
    return Path(run_dir) / LOGS / SCALARS


def scalar_csv(run_dir: str | Path, key: str) -> Path:
    """The CSV file of scalar ``key`` (``eval/mixture/return`` -> ``logs/scalars/eval/mixture/return.csv``)."""
    return scalars_dir(run_dir) / f"{key}.csv"


def eval_key(policy: str, quantity: str = "return") -> str:
    """``eval/<policy>/<quantity>``: ``return``, ``return_stochastic``, ``value``, ``discounted_return``, ``video``."""
    return f"{EVAL}/{policy}/{quantity}"


def weights_key(module: str) -> str:
    """The mean mixing weight alpha_i of a collector batch."""
    return f"{WEIGHTS}/{module}"


def mixing_value_key(module: str) -> str:
    """The mean V_i(x) - b_i of Eq. 2 behind the weights of a collector batch."""
    return f"mixing_value/{module}"


def loss_key(module: str, term: str) -> str:
    return f"loss/{module}/{term}"


def calibration_key(module: str, term: str) -> str:
    return f"calibration/{module}/{term}"


def learner_version_key(module: str) -> str:
    return f"learner/{module}/version"


class RunLogger:
    """The logger of ``logger.backend`` (torchrl's CSV, TensorBoard or W&B logger under ``run_dir``), and
    a CSV copy of every scalar in ``run_dir/logs/scalars/`` whatever the backend: the figures, the
    summary and the resume's one-row-per-step guarantee read those files."""

    def __init__(self, backend: str, run_dir: Path) -> None:
        from torchrl.record.loggers import CSVLogger, get_logger

        self.logger: Any
        if backend == "wandb":  # the run's folder names the W&B run; its files go to run_dir/wandb/
            self.logger = get_logger("wandb", logger_name=str(run_dir), experiment_name=run_dir.name,
                                     wandb_kwargs={"project": "crail_torchrl"})
        else:
            self.logger = get_logger(backend, logger_name=str(run_dir), experiment_name=LOGS)
        self.csv = self.logger if backend == "csv" else CSVLogger(exp_name=LOGS, log_dir=str(run_dir))

    def log_scalar(self, name: str, value: float, step: int) -> None:
        self.logger.log_scalar(name, value, step=step)
        if self.csv is not self.logger:
            self.csv.log_scalar(name, value, step=step)

    def log_video(self, tag: str, path: Path, step: int, frames: Any, fps: float) -> None:
        """The video file ``path`` to the logger (crail_torchrl.record.log_video)."""
        from crail_torchrl.record import log_video

        log_video(self.logger, tag, path, step, frames, fps)

    def close(self) -> None:
        if self.csv is not self.logger:
            for f in self.csv.experiment.files.values():
                f.close()
            self.csv.experiment.files.clear()
        finish = getattr(getattr(self.logger, "experiment", None), "finish", None)  # W&B: write the run's files
        if callable(finish):
            finish()
        close = getattr(getattr(self.logger, "experiment", None), "close", None)  # TensorBoard: flush the events
        if callable(close):
            close()


# ----------------------------------------------------------------------------- changes of the set of modules
def log_module_change(run_dir: str | Path, frame: int, change: str, module: str, reason: str) -> None:
    """Appends one change of the set of modules to ``logs/module_set.csv``."""
    path = Path(run_dir) / LOGS / MODULE_SET
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a", newline="") as f:
        csv.writer(f).writerow([frame, change, module, reason])


def module_changes(run_dir: str | Path) -> list[tuple[int, str, str, str]]:
    """Every change logged in ``logs/module_set.csv``, in order: ``(frame, change, module, reason)``."""
    path = Path(run_dir) / LOGS / MODULE_SET
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return [(int(r[0]), r[1], r[2], r[3]) for r in csv.reader(f) if len(r) == 4 and r[0].isdigit()]


def truncate_module_changes(run_dir: str | Path, frames: int) -> None:
    """Keeps the changes up to ``frames`` (the checkpoint's): a resumed run makes the later ones again."""
    path = Path(run_dir) / LOGS / MODULE_SET
    if not path.is_file():
        return
    kept = [r for r in module_changes(run_dir) if r[0] <= frames]
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as f:
        csv.writer(f).writerows(kept)
    os.replace(tmp, path)
