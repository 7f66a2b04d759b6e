"""CRAIL / CLIS recipe: every experiment of the paper's section 4 from one script.

    python recipes/train.py                                   # the README's main job
    python recipes/train.py experiment=clis env.task=walker2d env.backend=dm_control
    python recipes/train.py experiment=single experiment.module=sac-rbf
    python recipes/train.py experiment=mass_change mass_change.frame=5000000
    python recipes/train.py experiment=cpg

Every hyperparameter is named once, with its meaning, in recipes/config/.
A torchrl ``Collector`` runs the mixture behaviour policy (Alg. 1 or 2), one
``LazyTensorStorage`` holds the data D, viewed as random transitions (SAC,
DPG) and as sequences of length T (REINFORCE, fixed controllers' V), and
every module is updated from it. Rerunning the same command resumes from
the run folder's checkpoint, with every CSV log row written exactly once
(docs/reliability.md). The pieces are in ``crail_torchrl.recipe``
(docs/recipes.md, "Where the recipe lives").
"""
from __future__ import annotations

# first: it sets Ray's environment before torchrl imports Ray
from crail_torchrl.recipe.loop import Training, preflight  # isort: skip
from crail_torchrl.recipe.sweeps import set_job_run_dir  # isort: skip

import hydra
from omegaconf import DictConfig

from crail_torchrl.learner.run_lock import hold_run_folder


@hydra.main(config_path="config", config_name="config", version_base="1.3")  # hydra.callbacks: Preflight
def main(cfg: DictConfig) -> dict:
    # ------------------------------------------------------------------ set-up
    set_job_run_dir(cfg)  # -m: each run of a sweep in its own folder, resumed on rerun
    allowed = preflight(cfg)  # the values, the experiment's keys and the resume, before anything is written
    with hold_run_folder(cfg.run_dir):  # one process at a time trains in a run folder
        # -------------------------------------------------------------- envs, learner, buffer, logger
        training = Training(cfg, allowed)  # resumed from run_dir/checkpoint/ when there is one
        # -------------------------------------------------------------- collect, update, log, evaluate, checkpoint
        training.train()
        # -------------------------------------------------------------- final evaluation, table, baselines, figures
        return training.finish()


if __name__ == "__main__":
    main()
