"""The recipe behind ``recipes/train.py``, as a library: one concern per module.

============================  =====================================================================
module                        what it holds
============================  =====================================================================
:mod:`.config`                the typed schema of every config key (:data:`~.config.SCHEMA`), and
                              :func:`~.config.validate`: the checks across keys
:mod:`.run_dir`               the run folder: :func:`~.run_dir.preflight`, the resume's rules,
                              checkpoints, CSV truncation, :func:`~.run_dir.load_run`
:mod:`.factories`             the ``make_*`` factories and :func:`~.factories.build`
:mod:`.evaluation`            evaluations, baselines, videos
:mod:`.logs`                  the log layout: every file and scalar name, and the :class:`~.logs.RunLogger`
:mod:`.sweeps`                hydra's side: the :class:`~.sweeps.Preflight` callback, sweep folders
:mod:`.loop`                  :func:`~.loop.run` and the training loop (:class:`~.loop.Training`)
:mod:`.plots`                 the figures and the summary of run folders (``recipes/plot.py``)
============================  =====================================================================

It needs the ``recipes`` extra (hydra, tqdm, matplotlib: ``pip install -e ".[recipes]"``); the rest of
``crail_torchrl`` does not import it. The configuration itself stays in ``recipes/config/`` of the source
tree (:data:`~.config.CONFIG_DIR`).
"""
import os

# a sweep on hydra's Ray launcher (docs/scale.md) sends no usage statistics
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
# a local Ray instance (learner.backend=ray, hydra/launcher=ray_local) listens on 127.0.0.1 only. Ray reads this
# when it is imported, and torchrl imports it: set before torchrl is; to join a cluster, start with it at 1 (docs/scale.md)
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")

try:
    import hydra  # noqa: F401
    import omegaconf  # noqa: F401
except ImportError as err:  # pragma: no cover - the recipes extra is missing
    raise ImportError(f"crail_torchrl.recipe needs the recipes extra: pip install -e '.[recipes]' ({err})") from err

from crail_torchrl.recipe.config import CONFIG_DIR, EXPERIMENTS, SCHEMA, check_schema, validate  # noqa: E402
from crail_torchrl.recipe.evaluation import (  # noqa: E402
    EpisodeBatch, eval_rollouts, eval_seeds, evaluate, evaluate_all, evaluate_baselines, final_weights, make_episode_batch,
    value_calibration,
)
from crail_torchrl.recipe.factories import build, env_makers, make_collector, make_eval_env  # noqa: E402
from crail_torchrl.recipe.loop import Training, run  # noqa: E402
from crail_torchrl.recipe.run_dir import (  # noqa: E402
    RESUMABLE_KEYS, LoadedRun, load_checkpoint, load_run, preflight, resumable, truncate_csv_logs,
)
from crail_torchrl.recipe.sweeps import Preflight  # noqa: E402

__all__ = [
    "CONFIG_DIR", "EXPERIMENTS", "EpisodeBatch", "LoadedRun", "Preflight", "RESUMABLE_KEYS", "SCHEMA", "Training", "build",
    "check_schema", "env_makers", "eval_rollouts", "eval_seeds", "evaluate", "evaluate_all", "evaluate_baselines",
    "final_weights", "load_checkpoint", "load_run", "make_collector", "make_episode_batch", "make_eval_env", "preflight", "resumable",
    "run", "truncate_csv_logs", "validate", "value_calibration",
]
