"""The typed config schema: every key checked at start-up, used or not, before anything is written."""
import os
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

import crail_torchrl.recipe as recipe
from crail_torchrl.recipe.config import SCHEMA
from test_recipes import EXPERIMENTS, config

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_every_key_of_every_experiment_is_in_the_schema_and_passes_it(tmp_path, experiment):
    cfg = config(tmp_path, f"experiment={experiment}")
    recipe.check_schema(cfg)
    tree = OmegaConf.to_container(cfg, resolve=True)
    keys = {k for k in SCHEMA if OmegaConf.select(cfg, k, default=KeyError) is not KeyError}
    assert "agent.mixing_value" in keys and "experiment.weighting" in keys and tree


@pytest.mark.parametrize("overrides,message", [
    (["experiment=single", "experiment.module=dpg-nn", "agent.mixing_value=bogus"],
     "Unknown agent.mixing_value 'bogus'; valid mixing values: ['soft', 'no_entropy']."),
    (["experiment=single", "experiment.module=sac-nn", "agent.weighting=bogus"],
     "Unknown agent.weighting 'bogus'; valid weightings: ['multiple', 'truncated', 'self_normalized', "
     "'per_decision_multiple', 'per_decision_truncated', 'per_decision_self_normalized']."),
    (["agent.beta=-1"], "agent.beta must be a finite number >= 0, got -1."),
    (["agent.gamma=1.5"], "agent.gamma must be in [0, 1], got 1.5."),
    (["agent.lr.sac=-0.1"], "agent.lr must map algorithms (sac, sac_rbf, ...) to step sizes > 0"),
    (["agent.truncation=0"], "agent.truncation must be a finite number > 0, got 0."),
    (["experiment.mode=sometimes"], "Unknown experiment.mode 'sometimes'; valid modes: ['stepwise', 'episodic']."),
    (["mass_change.scale=-3"], "mass_change.scale must be a finite number > 0, got -3."),
    (["+agent.betta=0.1"], "Unknown config keys ['agent.betta']"),
])
def test_a_bad_value_names_the_key_the_value_and_the_choices(tmp_path, overrides, message):
    with pytest.raises(ValueError) as info:
        recipe.preflight(config(tmp_path / "run", *overrides))
    assert message in str(info.value)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("overrides,message", [
    (["experiment=single", "experiment.module=dpg-nn", "agent.mixing_value=bogus"],
     "Unknown agent.mixing_value 'bogus'; valid mixing values: ['soft', 'no_entropy']."),
    (["experiment=single", "experiment.module=sac-nn", "agent.weighting=bogus"], "Unknown agent.weighting 'bogus'; valid weightings: ["),
    (["agent.beta=-1"], "agent.beta must be a finite number >= 0, got -1."),
], ids=["mixing_value-unused", "weighting-unused", "beta"])
def test_the_command_line_refuses_before_writing_to_the_run_folder(tmp_path, overrides, message):
    run_dir = tmp_path / "run"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    out = subprocess.run([sys.executable, str(ROOT / "recipes" / "train.py"), f"run_dir={run_dir}", *overrides],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 1, out.stdout[-2000:] + out.stderr[-2000:]
    assert message in out.stderr
    assert list(tmp_path.iterdir()) == []  # no run_dir (no hydra/, no train.log), no outputs/
