"""Several envs per collector (``collector.num_envs``): the mixture's state stays per env."""
import functools
import importlib.util
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from torchrl.envs import SerialEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from crail_torchrl.envs import make_env
from crail_torchrl.learner import CRAIL
from crail_torchrl.modules import halfcheetah_cpg

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
spec = importlib.util.spec_from_file_location("crail_train_parallel", RECIPES / "train.py")
train = importlib.util.module_from_spec(spec)
spec.loader.exec_module(train)


def _primed(seed, steps, primer):
    env = make_env("halfcheetah", "gymnasium", seed=seed, max_episode_steps=steps)
    env.append_transform(primer.clone())
    return env


def test_two_envs_in_episodic_mode_keep_their_own_component_and_cpg_state_per_episode():
    torch.manual_seed(0)
    probe = make_env("halfcheetah", "gymnasium", seed=0)
    crail = CRAIL.build(["sac-nn", "dpg-nn"], probe.observation_spec["observation"].shape[-1],
                        probe.full_action_spec["action"], fixed={"cpg": halfcheetah_cpg("gymnasium")},
                        mode="episodic", seq_len=6, beta=0.0)
    primer = crail.mixture.make_tensordict_primer()
    # episodes of 6 and 4 steps: the envs start their episodes at different steps
    env = SerialEnv(2, [functools.partial(_primed, 0, 6, primer), functools.partial(_primed, 1, 4, primer)])
    with set_exploration_type(ExplorationType.RANDOM):
        td = env.rollout(36, crail.mixture, break_when_any_done=False)
    component, is_init, cpg = td["mixture_component"], td["is_init"].squeeze(-1), td["cpg_state"]
    assert is_init[0].nonzero().squeeze(-1).tolist() == list(range(0, 36, 6))
    assert is_init[1].nonzero().squeeze(-1).tolist() == list(range(0, 36, 4))
    for i in range(2):
        starts = is_init[i].nonzero().squeeze(-1).tolist() + [36]
        for a, b in zip(starts[:-1], starts[1:]):
            assert (component[i, a:b] == component[i, a]).all(), f"env {i} switched component inside an episode"
            assert torch.equal(cpg[i, a], cpg[0, 0]), f"env {i}: the CPG's state is not reset at its episode's start"
            assert not torch.equal(cpg[i, a + 1], cpg[i, a]), f"env {i}: the CPG's state does not advance"
    # each env draws its own components: over 9 and 6 episodes of 3 components they differ somewhere
    assert not torch.equal(component[0, :24], component[1, :24])


TINY = [
    "collector.total_frames=40", "collector.frames_per_batch=20", "collector.updates_per_frame=0.1",
    "buffer.batch_size=16", "eval.every_frames=20", "eval.episodes=1", "eval.max_episode_steps=10",
    "checkpoint.every_frames=20", "buffer.capacity=1000", "logger.progress=false",
]


def config(run_dir, *overrides):
    with initialize_config_dir(config_dir=str(RECIPES / "config"), version_base="1.3"):
        return compose("config", overrides=[f"run_dir={run_dir}", *TINY, *overrides])


def test_the_recipe_collects_from_two_envs_into_one_buffer(tmp_path):
    cfg = config(tmp_path, "experiment=single", "experiment.module=sac-nn", "collector.num_envs=2",
                 "collector.parallel=false")
    result = train.run(cfg)
    assert result["frames"] == 40
    assert train.checkpoint_info(tmp_path / "checkpoint")["stored"] == 40  # both envs' frames in the one buffer
    env, *_ = train.build(cfg)
    assert env.batch_size == torch.Size([2])


@pytest.mark.parametrize("overrides,message", [
    (["collector.num_envs=0"], "collector.num_envs must be a positive integer, got 0"),
    (["collector.num_envs=3"], "frames_per_batch=20 must be a multiple of collector.num_envs=3"),
    (["collector.num_envs=2", "experiment=cpg"], "train on sequences of T consecutive steps"),
    (["collector.num_envs=2", "collector.parallel=maybe", "experiment=single"], "collector.parallel must be true or false"),
])
def test_bad_parallel_collection_settings_are_named(tmp_path, overrides, message):
    with pytest.raises(ValueError, match=message):
        train.preflight(config(tmp_path, *overrides))
