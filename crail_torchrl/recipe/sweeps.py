"""Hydra's side of a run: the checks before hydra writes anything, and the folders of a sweep (``-m``).

``recipes/config/config.yaml`` registers :class:`Preflight` as a hydra callback: it checks the composed
config (:func:`~crail_torchrl.recipe.run_dir.preflight`) before hydra makes the run folder and writes
``hydra/`` and ``train.log`` there. A multirun puts every run in ``hydra.sweep.dir/hydra.sweep.subdir``
(:func:`job_run_dir`); :func:`check_sweep_folders` refuses a grid whose runs would share a folder.
"""
from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, cast

from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf, open_dict, read_write

from crail_torchrl.learner.run_lock import check_run_folder_free
from crail_torchrl.ray_local import keep_on_loopback
from crail_torchrl.recipe.config import check_experiment_overrides, validate
from crail_torchrl.recipe.run_dir import preflight

__all__ = ["Preflight", "check_sweep_folders", "job_run_dir", "keep_sweep_on_loopback", "without_hydra"]


class Preflight(Callback):
    """Runs :func:`~crail_torchrl.recipe.run_dir.preflight` when hydra has composed the config, before it
    creates the run folder and writes its own files (``hydra/``, ``train.log``): a bad override leaves the
    filesystem untouched.

    Hydra turns a callback's exceptions into warnings and goes on, so a failed check exits here
    (``SystemExit``, status 1) with the error's message.
    """

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        try:
            preflight(without_hydra(config))
        except ValueError as err:
            raise SystemExit(f"{type(err).__name__}: {err}") from None

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        """Before a sweep writes anything: the overrides every run shares, and one folder per run.
        Each run's own values and resume are checked again when it starts (``run``)."""
        try:
            job = without_hydra(config)
            validate(job)
            check_experiment_overrides(job)
            check_sweep_folders(config)
            keep_sweep_on_loopback(config)
        except (ValueError, RuntimeError) as err:
            raise SystemExit(f"{type(err).__name__}: {err}") from None


def without_hydra(config: DictConfig) -> DictConfig:
    """A copy of ``config`` without its ``hydra`` node: the run's own configuration."""
    job = copy.deepcopy(config)
    with read_write(job), open_dict(job):
        del job["hydra"]
    return job


def keep_sweep_on_loopback(config: DictConfig) -> None:
    """Before hydra's Ray launcher starts or joins Ray: a local instance on the loopback address
    (``hydra/launcher=ray_local``) needs ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, a cluster needs it unset or 1."""
    launcher = config.hydra.launcher
    if str(launcher.get("_target_", "")).endswith(".RayLauncher"):
        keep_on_loopback(OmegaConf.to_container(launcher.ray.init, resolve=True))  # type: ignore[arg-type]


def check_sweep_folders(config: DictConfig) -> None:
    """A multirun puts every run in ``hydra.sweep.dir/hydra.sweep.subdir``, its ``run_dir``: two runs of a
    grid that would share a folder, or a ``run_dir=`` override, are an error naming the runs."""
    from hydra import compose
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper  # the grid as hydra's own sweeper draws it
    from hydra.core.override_parser.overrides_parser import OverridesParser

    given = list(config.hydra.overrides.task)
    parsed = OverridesParser.create().parse_overrides(given)
    if any(o.key_or_group == "run_dir" for o in parsed):
        raise ValueError(
            "run_dir= is set per run in a multirun: each run goes to hydra.sweep.dir/hydra.sweep.subdir "
            f"({config.hydra.sweep.dir}/{cast(dict, OmegaConf.to_container(config.hydra.sweep, resolve=False))['subdir']}); "
            "choose the sweep's folder with hydra.sweep.dir= instead."
        )
    if not str(config.hydra.sweeper.get("_target_", "")).endswith("BasicSweeper"):
        return  # another sweeper draws its own runs
    swept = {o.key_or_group for o in parsed if o.is_sweep_override()}
    folders: dict[str, list[str]] = {}
    for batch in BasicSweeper.split_arguments(parsed, None):
        for job in batch:
            cfg = compose(config_name=config.hydra.job.config_name, overrides=list(job), return_hydra_config=True)
            folders.setdefault(str(cfg.hydra.sweep.subdir), []).append(
                " ".join(o for o in job if o.split("=")[0].lstrip("+~") in swept))
    for folder in folders:  # a sweep rerun while one of its runs still trains
        check_run_folder_free(Path(config.hydra.sweep.dir) / folder)
    shared = {folder: jobs for folder, jobs in folders.items() if len(jobs) > 1}
    if shared:
        folder, jobs = next(iter(shared.items()))
        raise ValueError(
            f"runs {jobs} of this sweep would share the folder {folder!r} (hydra.sweep.subdir names experiment, "
            "task, backend and seed). Add the swept key to the folder name, e.g. "
            "hydra.sweep.subdir='${experiment.name}_beta${agent.beta}_s${seed}'."
        )


def job_run_dir() -> str:
    """In a multirun, the folder hydra gives this run (``hydra.sweep.dir/hydra.sweep.subdir``), relative to
    the working directory when it is below it."""
    out = Path(HydraConfig.get().runtime.output_dir)
    try:
        return str(out.relative_to(Path.cwd()))
    except ValueError:
        return str(out)


def set_job_run_dir(cfg: DictConfig) -> None:
    """Each run of a sweep in its own folder (resumed on rerun); a single run keeps ``run_dir``."""
    from hydra.types import RunMode

    if HydraConfig.get().mode == RunMode.MULTIRUN:
        with open_dict(cfg):
            cfg.run_dir = job_run_dir()
