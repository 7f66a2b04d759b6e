"""Several envs per collector (``collector.num_envs``): the mixture's state stays per env."""
import functools
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from torchrl.envs import SerialEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from crail_torchrl.envs import make_env
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from crail_torchrl.learner import CRAIL, EpisodeWindowSampler, make_replay_buffers, sample_sequences
from crail_torchrl.modules import halfcheetah_cpg
import crail_torchrl.recipe as recipe
from crail_torchrl.learner.checkpoint import checkpoint_info

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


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
    result = recipe.run(cfg)
    assert result["frames"] == 40
    assert checkpoint_info(tmp_path / "checkpoint")["stored"] == 40  # both envs' frames in the one buffer
    env, *_ = recipe.build(cfg)
    assert env.batch_size == torch.Size([2])


@pytest.mark.parametrize("overrides,message", [
    (["collector.num_envs=0"], "collector.num_envs must be a positive integer, got 0"),
    (["collector.num_envs=3"], "frames_per_batch=20 must be a multiple of collector.num_envs=3"),
    (["collector.num_envs=2", "experiment=cpg", "agent.sequence_sampler=slice"],
     "which agent.sequence_sampler='slice' reads as one trajectory"),
    (["collector.num_envs=2", "experiment=cpg", "buffer.capacity=1010"],
     "buffer.capacity=1010 must be a multiple of collector.frames_per_batch=20"),
    (["collector.num_envs=2", "experiment=cpg", "collector.init_random_frames=30"],
     "collector.init_random_frames=30 must be a multiple of collector.frames_per_batch=20"),
    (["collector.num_envs=2", "collector.parallel=maybe", "experiment=single"], "collector.parallel must be true or false"),
])
def test_bad_parallel_collection_settings_are_named(tmp_path, overrides, message):
    with pytest.raises(ValueError, match=message):
        recipe.preflight(config(tmp_path, *overrides))


def _interleaved(num_envs, steps_per_env, batches, episode=1000):
    """What a collector over ``num_envs`` envs writes: batches [num_envs, steps_per_env], flattened env after
    env. ``x`` = 100 * env + the env's own step; every env's episodes last ``episode`` steps."""
    rows = []
    for k in range(batches):
        env = torch.arange(num_envs)[:, None].expand(num_envs, steps_per_env)
        t = k * steps_per_env + torch.arange(steps_per_env)[None].expand(num_envs, steps_per_env)
        rows.append(TensorDict({"x": (100 * env + t).float(), ("collector", "traj_ids"): env + num_envs * (t // episode),
                                ("next", "done"): (t % episode == episode - 1)[..., None]},
                               [num_envs, steps_per_env]).reshape(-1))
    return torch.cat(rows)


def _consecutive_until_done(batch, T):
    """Each window's env and steps: one env, consecutive steps up to its first done (the loss masks the rest)."""
    x, done = batch["x"].reshape(-1, T), batch["next", "done"].reshape(-1, T)
    env, step = x // 100, x % 100
    for k in range(x.shape[0]):
        end = int(done[k].float().argmax()) + 1 if done[k].any() else T
        assert (env[k, :end] == env[k, 0]).all(), f"window {k} mixes two envs: {x[k]}"
        assert (step[k, :end].diff() == 1).all(), f"window {k} skips or repeats a step of its env: {x[k]}"
    return env, step


def test_the_window_sampler_follows_one_env_through_interleaved_batches():
    sampler = EpisodeWindowSampler(5, num_envs=2, steps_per_env=3)
    # by hand: batch 0 holds env 0's steps 0-2 at 0-2 and env 1's at 3-5; batch 1 env 0's steps 3-5 at 6-8,
    # env 1's at 9-11; so env 1's step 4 is at 10 and env 0's step 7 at 12 + 1 = 13
    assert sampler.window_index(torch.tensor(1), torch.tensor(4)).item() == 10
    assert sampler.window_index(torch.tensor(0), torch.tensor(7)).item() == 13
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(48), sampler=sampler, batch_size=5 * 40)
    rb.extend(_interleaved(2, 3, 4))  # 12 steps per env, no episode end
    env, step = _consecutive_until_done(rb.sample(), 5)
    assert set(env[:, 0].tolist()) == {0.0, 1.0} and step.max() == 11 and step.min() == 0


def test_the_window_sampler_wraps_a_full_storage_env_by_env():
    sampler = EpisodeWindowSampler(4, num_envs=2, steps_per_env=3)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(12), sampler=sampler, batch_size=4 * 50)
    # 3 batches into room for 2: batch 2 (steps 6-8) overwrote batch 0 (steps 0-2); episodes of 6 steps, so a
    # window may start at steps 3-5 and run into step 6 only after step 5's done, and windows that run from
    # step 8 (newest) into step 3 (oldest) across the write cursor are refused
    rb.extend(_interleaved(2, 3, 3, episode=6))
    env, step = _consecutive_until_done(rb.sample(), 4)
    assert set(step[:, 0].tolist()) <= {3.0, 4.0, 5.0}  # starts at 6, 7, 8 reach step 3 before any done


def test_whole_batches_are_needed_with_several_envs():
    with pytest.raises(ValueError, match="capacity=100 must be a multiple of num_envs \\* steps_per_env"):
        make_replay_buffers(100, 8, 2, 5, sequence_sampler="window", num_envs=3, steps_per_env=11)
    with pytest.raises(ValueError, match="use sequence_sampler='window'"):
        make_replay_buffers(120, 8, 2, 5, sequence_sampler="slice", num_envs=2, steps_per_env=10)
    with pytest.raises(ValueError, match="needs steps_per_env"):
        EpisodeWindowSampler(5, num_envs=2)


def test_reinforce_and_the_cpg_train_on_sequences_from_two_envs(tmp_path):
    cfg = config(tmp_path, "experiment=cpg", "collector.num_envs=2", "collector.parallel=false", "agent.seq_len=8",
                 "agent.num_sequences=2", "collector.updates_per_frame=0.2", "eval.episodes=0")
    result = recipe.run(cfg)
    assert result["frames"] == 40
    env, _, crail, transitions, sequences = recipe.build(cfg)
    recipe.load_checkpoint(tmp_path, crail, transitions)
    assert all(m.num_updates > 0 for m in crail.modules.values()), {n: m.num_updates for n, m in crail.modules.items()}
    batch = sample_sequences(sequences).reshape(2, 8)
    steps, done = batch["step_count"].squeeze(-1), batch["next", "done"].squeeze(-1)
    for k in range(2):  # one env's consecutive steps, up to its episode's end (T = 8 steps per episode)
        end = int(done[k].float().argmax()) + 1 if done[k].any() else 8
        assert (steps[k, :end].diff() == 1).all(), steps[k]


def test_two_collector_workers_feed_the_one_buffer_and_act_with_the_latest_parameters(tmp_path):
    cfg = config(tmp_path, "experiment=cpg", "collector.workers=2", "agent.seq_len=8", "agent.num_sequences=2",
                 "collector.updates_per_frame=0.2", "eval.episodes=0")
    result = recipe.run(cfg)
    assert result["frames"] == 40
    env, _, crail, transitions, sequences = recipe.build(cfg)
    recipe.load_checkpoint(tmp_path, crail, transitions)
    assert len(transitions) == 40 and all(m.num_updates > 0 for m in crail.modules.values())
    data = transitions.storage[:40]
    assert data["collector", "traj_ids"].reshape(2, 2, 10)[:, 0].unique().numel() >= 2  # each worker its own trajectories
    batch = sample_sequences(sequences).reshape(2, 8)
    steps, done = batch["step_count"].squeeze(-1), batch["next", "done"].squeeze(-1)
    for k in range(2):
        end = int(done[k].float().argmax()) + 1 if done[k].any() else 8
        assert (steps[k, :end].diff() == 1).all(), steps[k]
    # the workers act with the parameters the main process holds after update_policy_weights_()
    collector = recipe.make_collector(cfg, env, crail.acting_policy(), 40,
                                     recipe.env_makers(cfg, 2, 8, crail.mixture.make_tensordict_primer()))
    try:
        with torch.no_grad():  # V_cpg far above every other value: Eq. 2 puts all the weight on the CPG
            for name, p in crail.modules["cpg"].loss.named_parameters():
                if name.startswith("value_network") and name.endswith("bias") and p.numel() == 1:
                    p.fill_(1e3)
        collector.update_policy_weights_()
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    cpg = list(crail.modules).index("cpg")
    assert batch.shape == torch.Size([2, 10])
    assert (batch["mixture_weights"][..., cpg] > 0.99).all(), batch["mixture_weights"][..., cpg]
