"""Evaluation episodes side by side (``eval.batched``): the same episodes as one after another on one env."""
from __future__ import annotations

import functools
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

import crail_torchrl.recipe as recipe
from crail_torchrl.envs import get_body_mass, make_env
from crail_torchrl.modules import FixedPolicy
from crail_torchrl.recipe import loop
from crail_torchrl.recipe.evaluation import EpisodeBatch, eval_rollouts, episode_seeds, make_episode_batch
from crail_torchrl.recipe.factories import make_eval_env

CONFIG_DIR = str(Path(__file__).resolve().parents[1] / "recipes" / "config")
SMALL = ["threads=1", "logger.progress=false", "buffer.batch_size=16", "agent.seq_len=10", "agent.num_sequences=2",
         "buffer.capacity=1000", "checkpoint.every_frames=100"]


def config(run_dir, *overrides):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose("config", overrides=[f"run_dir={run_dir}", *SMALL, *overrides])


def feedback(env, gain: float, joints: slice) -> FixedPolicy:
    """A deterministic state feedback, row by row (so batching cannot change its actions)."""
    spec = env.full_action_spec["action"]
    return FixedPolicy(lambda obs: torch.tanh(gain * obs[..., joints]), spec)


@pytest.mark.parametrize("task, backend", [("HalfCheetah-v5", "gymnasium"), ("cheetah-run", "dm_control")])
def test_episodes_side_by_side_are_the_episodes_one_after_another(task, backend):
    make = functools.partial(make_env, task, backend, seed=1000, max_episode_steps=30)
    env, seeds = make(), episode_seeds(0, 3)
    policy = feedback(env, 0.5, slice(0, 6))
    batch = EpisodeBatch(make, seeds)
    try:
        one_by_one = eval_rollouts(policy, env, 3, 30, seeds=seeds)
        side_by_side = eval_rollouts(policy, env, 3, 30, seeds=seeds, batch=batch)
        again = batch.rollouts(policy, 30)  # every call starts from the same states again
    finally:
        batch.close()
    assert len(side_by_side) == 3 and not torch.equal(one_by_one[0][0]["observation"], one_by_one[1][0]["observation"])
    for a, b, c in zip(one_by_one, side_by_side, again):
        assert a.shape == b.shape == c.shape == torch.Size([30])
        assert torch.equal(a["observation"], b["observation"]) and torch.equal(b["observation"], c["observation"])
        assert torch.equal(a["next", "reward"], b["next", "reward"])


def test_episodes_that_end_early_are_cut_where_they_end():
    make = functools.partial(make_env, "Hopper-v5", "gymnasium", seed=1000, max_episode_steps=1000)
    env, seeds = make(), episode_seeds(0, 4)
    policy = feedback(env, 3.0, slice(2, 5))  # falls within about 50 steps, at a different step from each state
    batch = EpisodeBatch(make, seeds)
    try:
        one_by_one = eval_rollouts(policy, env, 4, 200, seeds=seeds)
        side_by_side = batch.rollouts(policy, 200)
    finally:
        batch.close()
    lengths = [td.shape[0] for td in one_by_one]
    assert max(lengths) < 200 and len(set(lengths)) > 1
    assert [td.shape[0] for td in side_by_side] == lengths
    for a, b in zip(one_by_one, side_by_side):
        assert bool(b["next", "terminated"][-1]) and not b["next", "done"][:-1].any()
        assert torch.equal(a["next", "reward"], b["next", "reward"])


def test_episode_batch_only_with_common_initial_states(tmp_path):
    make = functools.partial(make_env, "HalfCheetah-v5", "gymnasium")
    on = ("eval.same_initial_states=true", "eval.episodes=2")
    assert make_episode_batch(config(tmp_path, *on, "eval.batched=false"), make) is None
    assert make_episode_batch(config(tmp_path, "eval.same_initial_states=false", "eval.episodes=2"), make) is None
    assert make_episode_batch(config(tmp_path, "eval.same_initial_states=true", "eval.episodes=1"), make) is None
    batch = make_episode_batch(config(tmp_path, *on, "seed=3"), make)
    assert batch is not None and batch.seeds == episode_seeds(3, 2)
    env = make()
    with pytest.raises(ValueError, match=r"runs the episodes of seeds \[40000, 40007\]; asked for \[1, 2\]"):
        eval_rollouts(feedback(env, 1.0, slice(0, 6)), env, 2, 5, seeds=[1, 2], batch=batch)
    batch.close()
    with pytest.raises(ValueError, match="at least one episode"):
        EpisodeBatch(make, [])


def test_a_run_scores_its_fixed_controller_alike_either_way(tmp_path):
    """A run of the CPG and a SAC module: the CPG's greedy return (its actions are row by row) is the same with
    the episodes side by side and one after another, and a body's mass change reaches every copy."""
    common = ("experiment=cpg_sac", "agent.hold_steps=5", "collector.total_frames=100", "collector.frames_per_batch=50",
              "collector.updates_per_frame=0.2", "eval.every_frames=100", "eval.episodes=2", "eval.max_episode_steps=60",
              "eval.same_initial_states=true")
    returns = {}
    for batched in ("true", "false"):
        run_dir = tmp_path / batched
        out = recipe.run(config(run_dir, *common, f"eval.batched={batched}"))
        returns[batched] = out["eval"]
    assert returns["true"]["cpg"] == returns["false"]["cpg"]
    assert set(returns["true"]) == set(returns["false"])
    cfg = config(tmp_path / "mass", *common, "mass_change.frame=0", "mass_change.scale=3.0")
    training = loop.Training(cfg, {})
    assert training.eval_batch is not None and len(training.eval_batch.envs) == 2
    before = [get_body_mass(env, "torso") for env in training.eval_batch.envs]
    training.apply_mass_change()
    assert [get_body_mass(env, "torso") for env in training.eval_batch.envs] == pytest.approx([3 * m for m in before])
    training.eval_batch.close()
    assert make_eval_env(cfg) is not None
