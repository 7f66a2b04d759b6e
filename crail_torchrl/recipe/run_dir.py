"""The run folder: the checks before anything is written, the resume, checkpoints, CSV truncation, ``load_run``.

A run folder (:mod:`crail_torchrl.recipe.logs` lists what it holds) is resumed only by the configuration
that made it (``config.yaml``, ``run.json``); only the :data:`RESUMABLE_KEYS` may differ. Its checkpoint is
written atomically (``crail_torchrl.learner.checkpoint``), and the CSV rows logged after the checkpoint's
frame by an interrupted run are dropped before the run goes on, so every step is logged once.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, NamedTuple

import torch
from omegaconf import DictConfig, OmegaConf

from crail_torchrl.learner import CRAIL
from crail_torchrl.learner.async_learners import AsyncLearners
from crail_torchrl.learner.checkpoint import CheckpointError, buffer_state, load_buffer_state, load_checkpoint_files
from crail_torchrl.learner.checkpoint import save_checkpoint as save_checkpoint_folder
from crail_torchrl.learner.run_lock import check_run_folder_free
from crail_torchrl.recipe.config import CONFIG_DIR, check_experiment_overrides, validate
from crail_torchrl.recipe.factories import build, set_torch_options
from crail_torchrl.recipe.logs import BASELINES_JSON, CHECKPOINT, CONFIG_YAML, LOGS, MODULE_SET, RUN_JSON, SCALARS

__all__ = [
    "ABSENT", "LoadedRun", "RESUMABLE_KEYS", "check_resume", "check_run_matches", "config_changes", "export_summary",
    "load_checkpoint",
    "load_run", "preflight", "restore_checkpoint", "resumable", "save_checkpoint", "truncate_csv_logs", "write_run_files",
]

# keys that may differ when a run is resumed (a prefix ending in "." covers its group); any other
# difference is refused. hydra.* (launcher, sweeper, output folders) is not part of the run's config.
RESUMABLE_KEYS = ("collector.total_frames", "collector.max_seconds", "eval.", "logger.", "checkpoint.", "threads", "compile",
                  "device", "run_dir", "learner.backend", "learner.groups", "learner.ray_init.", "learner.placement",
                  "learner.max_lag")
ABSENT = "<absent>"


# ----------------------------------------------------------------------------- before anything is written
def preflight(cfg: DictConfig) -> dict:
    """Every check that needs no env and writes nothing: the values, the experiment's own keys, whether
    another process trains in the run folder, and whether this configuration may resume it. Returns the
    allowed changes."""
    validate(cfg)
    check_experiment_overrides(cfg)
    check_run_folder_free(cfg.run_dir)
    return check_resume(cfg)


def resumable(key: str) -> bool:
    """Whether config key ``key`` (dotted) may differ when a run is resumed (``RESUMABLE_KEYS``)."""
    return any(key == k or (k.endswith(".") and key.startswith(k)) for k in RESUMABLE_KEYS)


def _flat(tree: Any, prefix: str = "") -> dict:
    if isinstance(tree, dict):
        out = {}
        for k, v in tree.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out or {prefix[:-1]: {}}
    return {prefix[:-1]: tree}


def config_changes(saved: dict, cfg: DictConfig) -> tuple[dict, dict]:
    """``(refused, allowed)``: dotted key -> (saved value, asked value) for every key that differs.

    Allowed: the ``RESUMABLE_KEYS``, and keys that only one side has (``<absent>`` on the
    other): a newer or older version of the recipe's config added or removed them."""
    old, new = _flat(saved), _flat(OmegaConf.to_container(cfg, resolve=True))
    diff = {k: (old.get(k, ABSENT), new.get(k, ABSENT)) for k in sorted(set(old) | set(new))
            if old.get(k, ABSENT) != new.get(k, ABSENT)}
    ok = {k for k, (a, b) in diff.items() if resumable(k) or ABSENT in (a, b)}
    return {k: v for k, v in diff.items() if k not in ok}, {k: v for k, v in diff.items() if k in ok}


def check_resume(cfg: DictConfig) -> dict:
    """Refuses to resume a run folder with other hyperparameters; returns the allowed changes.

    The folder's ``config.yaml`` is the configuration the run started with. Only the
    ``RESUMABLE_KEYS`` may differ, and keys that another version of the config added or
    removed (docs/recipes.md); any other difference is a ``ValueError`` that lists every
    differing key as ``saved -> asked``.
    """
    path = Path(cfg.run_dir) / CONFIG_YAML
    if not path.exists():
        return {}
    saved = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    assert isinstance(saved, dict)
    refused, allowed = config_changes(saved, cfg)
    if refused:
        lines = "\n".join(f"  {k}: {a!r} -> {b!r}" for k, (a, b) in refused.items())
        raise ValueError(
            f"{cfg.run_dir} holds a run made with other hyperparameters (saved -> asked):\n{lines}\n"
            f"Resuming may change only {list(RESUMABLE_KEYS)}. Choose another run_dir= for a new run, or rerun "
            f"with the saved values ({path})."
        )
    return allowed


def check_run_matches(run_dir: Path, meta: dict) -> None:
    """A run folder may only be resumed by the configuration that made it (``run.json``)."""
    path = run_dir / RUN_JSON
    if not path.exists():
        return
    old = json.loads(path.read_text())
    diff = {k: (old.get(k), meta[k]) for k in ("experiment", "task_id", "backend", "seed", "modules") if old.get(k) != meta[k]}
    if diff:
        raise ValueError(f"{run_dir} holds another run ({diff}, as (saved, asked)); choose another run_dir=.")


def write_run_files(run_dir: Path, cfg: DictConfig, meta: dict) -> None:
    """``run.json`` (``meta``), and ``config.yaml``: the configuration the run started with, kept on resume."""
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / RUN_JSON).write_text(json.dumps(meta, indent=1))
    if not (run_dir / CONFIG_YAML).exists():
        (run_dir / CONFIG_YAML).write_text(OmegaConf.to_yaml(cfg, resolve=True))


# ----------------------------------------------------------------------------- checkpoints
def save_checkpoint(run_dir: Path, crail: CRAIL, transitions: Any, counters: dict, latest_eval: dict | None = None,
                    learners: AsyncLearners | None = None) -> dict:
    """Writes ``checkpoint/`` atomically (crail_torchrl.learner.checkpoint); returns the bytes of each file.
    With asynchronous ``learners``, the modules' states are their workers' live ones."""
    learner = crail.state_dict() if learners is None else learners.state_dict()
    state = {"learner": learner, "counters": counters, "rng": torch.get_rng_state(),
             "latest_eval": dict(latest_eval or {})}
    return save_checkpoint_folder(run_dir / CHECKPOINT, {"state.pt": state, "buffer.pt": buffer_state(transitions)},
                                  info={"frames": counters["frames"], "stored": len(transitions)})


def load_checkpoint(run_dir: Path, crail: CRAIL, transitions: Any) -> dict:
    """Restores the learner, the buffer and the counters; a bad checkpoint is an error that deletes nothing."""
    return restore_checkpoint(run_dir, crail, transitions)[0]


def restore_checkpoint(run_dir: Path, crail: CRAIL, transitions: Any) -> tuple[dict, dict]:
    """:func:`load_checkpoint`, and the latest evaluation it holds: ``(counters, latest_eval)``."""
    path = run_dir / CHECKPOINT
    files = load_checkpoint_files(path, ("state.pt", "buffer.pt"))  # CheckpointError: the file and the cause
    state = files["state.pt"]
    try:
        crail.load_state_dict(state["learner"])
        load_buffer_state(transitions, files["buffer.pt"])
        torch.set_rng_state(state["rng"])
        counters = dict(state["counters"])
    except (KeyError, ValueError, RuntimeError, TypeError) as err:  # readable, but not what this learner holds
        raise CheckpointError(path / "state.pt", f"its content does not fit this learner ({type(err).__name__}: {err})") from err
    return counters, dict(state.get("latest_eval", {}))


# ----------------------------------------------------------------------------- CSV logs
def _csv_step(row: str) -> int | None:
    """The step of a ``step,value`` row of torchrl's CSV logger, or ``None`` for anything else."""
    parts = row.split(",")
    if len(parts) != 2 or not parts[0].isdigit():
        return None
    try:
        float(parts[1])
    except ValueError:
        return None
    return int(parts[0])


def truncate_csv_logs(scalars: Path, frames: int) -> int:
    """Keeps the rows of every CSV log up to ``frames`` (the checkpoint's), complete rows only; returns
    how many rows were dropped. The resumed run rewrites the later ones, so each step is logged once.
    A file is rewritten atomically (``os.replace``); a file left with no row is removed."""
    dropped = 0
    if not scalars.exists():
        return 0
    for leftover in scalars.rglob("*.csv.tmp"):  # a kill during an earlier truncation
        leftover.unlink()
    for path in sorted(scalars.rglob("*.csv")):
        lines = path.read_text().split("\n")
        rows, cut = lines[:-1], lines[-1]  # ``cut``: a row a kill interrupted (no newline yet)
        keep = [r for r in rows if (step := _csv_step(r)) is not None and step <= frames]
        if len(keep) == len(rows) and not cut:
            continue
        dropped += len(rows) - len(keep) + bool(cut)
        if not keep:
            path.unlink()
            continue
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("".join(r + "\n" for r in keep))
        os.replace(tmp, path)
    return dropped


# ----------------------------------------------------------------------------- a finished run
class LoadedRun(NamedTuple):
    """A run folder restored by :func:`load_run`."""
    cfg: DictConfig
    crail: CRAIL
    eval_env: Any  # a new copy of the run's evaluation env, seeded as the run's
    transitions: Any  # its replay buffer
    frames: int  # the frames the checkpoint had collected


def load_run(run_dir: str | Path) -> LoadedRun:
    """A finished or interrupted run folder: its ``config.yaml`` (keys added to recipes/config/ since then
    take their defaults), and its learner and buffer restored from ``checkpoint/``."""
    from hydra import compose, initialize_config_dir

    run_dir = Path(run_dir)
    saved = run_dir / CONFIG_YAML
    if not saved.is_file():
        raise FileNotFoundError(f"{run_dir} holds no config.yaml: not a run folder of recipes/train.py.")
    old = OmegaConf.load(saved)
    assert isinstance(old, DictConfig)
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("config", overrides=[f"experiment={_experiment_option(old, saved)}"])
    cfg = OmegaConf.merge(cfg, old)  # type: ignore[assignment]  # the saved values; keys added since keep their defaults
    cfg.run_dir = str(run_dir)
    set_torch_options(cfg)  # as the run had: `threads=1` beside other runs
    torch.manual_seed(cfg.seed)
    env, eval_env, crail, transitions, _ = build(cfg)
    env.close()
    counters = load_checkpoint(run_dir, crail, transitions)
    return LoadedRun(cfg, crail, eval_env, transitions, int(counters["frames"]))


def _experiment_option(saved: DictConfig, path: Path) -> str:
    """The ``experiment=`` option of a saved config: its name, or ``single`` for ``single_<module>``."""
    name, options = saved.experiment.name, sorted(p.stem for p in (CONFIG_DIR / "experiment").glob("*.yaml"))
    if name in options:
        return name
    if name == f"single_{saved.experiment.get('module')}":
        return "single"
    raise ValueError(f"{path}: experiment {name!r} is none of recipes/config/experiment/ ({options}) "
                     "nor single_<module>.")


# ----------------------------------------------------------------------------- what is kept of a run
def export_summary(run_dir: str | Path, dest: str | Path, drop: tuple[str, ...] = ("fps",)) -> list[Path]:
    """Copies what a finished run is read back from into ``dest``: ``run.json``, ``config.yaml``,
    ``baselines.json``, the changes of its set of modules (``logs/module_set.csv``) and every scalar CSV under
    ``logs/scalars/`` (less those whose file name holds one of ``drop``), never its checkpoint or videos. The
    figures, ``bench/protocol_table.py`` and the resume's own checks read the copy as they read the run.
    Returns the files written."""
    run_dir, dest = Path(run_dir), Path(dest)
    if not (run_dir / RUN_JSON).is_file():
        raise ValueError(f"{run_dir} is not a run folder: it has no {RUN_JSON}.")
    names = (RUN_JSON, CONFIG_YAML, BASELINES_JSON, f"{LOGS}/{MODULE_SET}")
    files = [run_dir / name for name in names if (run_dir / name).is_file()]
    scalars = run_dir / LOGS / SCALARS
    files += sorted(f for f in scalars.rglob("*.csv") if not any(word in f.name for word in drop))
    written = []
    for src in files:
        out = dest / src.relative_to(run_dir)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(src.read_bytes())
        written.append(out)
    return written
