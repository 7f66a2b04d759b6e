"""The cpg_sac experiment: the shipped CPG beside the modern SAC module, held selection, on both backends."""
import json

import pytest
import torch
from hydra import compose, initialize_config_dir
from torchrl.collectors import Collector

import crail_torchrl.recipe as recipe
from crail_torchrl.envs import make_env
from crail_torchrl.learner import CRAIL
from crail_torchrl.modules.cpg_params import halfcheetah_cpg

TINY = [
    "collector.total_frames=40", "collector.frames_per_batch=20", "collector.updates_per_frame=0.1",
    "buffer.batch_size=16", "agent.seq_len=10", "agent.num_sequences=2", "eval.every_frames=20", "eval.episodes=1",
    "eval.max_episode_steps=10", "checkpoint.every_frames=20", "buffer.capacity=1000", "logger.progress=false",
]


@pytest.mark.parametrize("backend", ["gymnasium", "dm_control"])
def test_cpg_sac_runs_with_the_arbiter_and_held_selection(tmp_path, backend):
    with initialize_config_dir(config_dir=str(recipe.CONFIG_DIR), version_base="1.3"):
        cfg = compose("config", overrides=[
            f"run_dir={tmp_path}", *TINY, "experiment=cpg_sac", f"env.backend={backend}", "env.task=halfcheetah",
            "agent.mixing_source=arbiter", "agent.hold_steps=5"])
    result = recipe.run(cfg)
    assert json.loads((tmp_path / "run.json").read_text())["modules"] == ["sac2_nn256", "cpg"]
    assert result["frames"] == 40
    assert set(result["eval"]) == {"sac2_nn256", "cpg", "mixture", "mixture_stochastic"}  # the prior is scored alone


def test_held_selection_with_an_episodic_experiment_is_refused(tmp_path):
    with initialize_config_dir(config_dir=str(recipe.CONFIG_DIR), version_base="1.3"):
        cfg = compose("config", overrides=[f"run_dir={tmp_path / 'run'}", *TINY, "experiment=cpg", "agent.hold_steps=5"])
    with pytest.raises(ValueError, match="agent.hold_steps=5 applies to experiment.mode=stepwise; the cpg experiment is episodic"):
        recipe.run(cfg)
    assert not (tmp_path / "run").exists()


def squashed_normal_log_prob_by_hand(loc, scale, u):
    """log of the density of u = tanh(z), z ~ N(loc, scale^2 I): Normal log-density at atanh(u) less log|du/dz|."""
    z = torch.atanh(u.double().clamp(-1 + 1e-6, 1 - 1e-6))
    loc = loc.double()
    scale = torch.as_tensor(scale, dtype=torch.float64).expand_as(loc)
    normal = -0.5 * ((z - loc.double()) / scale.double()) ** 2 - scale.double().log() - 0.5 * torch.log(torch.tensor(2 * torch.pi))
    return (normal - torch.log1p(-u.double() ** 2)).sum(-1)


def test_stored_densities_of_the_priors_actions_are_the_mixtures_at_those_states():
    torch.manual_seed(0)
    env = make_env("HalfCheetah-v5", seed=0, max_episode_steps=30)
    crail = CRAIL.build(["sac2-nn256"], env.observation_spec["observation"].shape[-1], env.full_action_spec["action"],
                        fixed={"cpg": halfcheetah_cpg(exploration_scale=0.1)}, beta=0.5, mixing_source="arbiter",
                        hold_steps=5)
    mixture = crail.mixture
    env.append_transform(mixture.make_tensordict_primer())
    collector = Collector(env, mixture, frames_per_batch=30, total_frames=60)
    data = torch.cat([b.clone() for b in collector])
    collector.shutdown()
    prior = mixture.names.index("cpg")
    acted = data["mixture_component"] == prior
    assert 0 < acted.sum() < 60  # both modules acted
    steps = data[acted]
    # Eq. 2: alpha = softmax(beta * V(x)) with V the arbiter's scores; Eq. 1: pi_bar = sum_i alpha_i pi_i
    alpha = torch.softmax(0.5 * mixture.mixing_values(steps).double(), -1)
    densities = torch.stack([squashed_normal_log_prob_by_hand(*actor.dist_params(steps), steps["action"])
                             for actor in mixture.actors], -1).exp()
    by_hand = (alpha * densities).sum(-1).log()
    torch.testing.assert_close(steps["action_log_prob"].double(), by_hand, rtol=1e-4, atol=1e-4)
    # the prior's own density at its action is the one the stored choice acted with
    torch.testing.assert_close(steps["selected_log_prob"].double(), densities[:, prior].log(), rtol=1e-4, atol=1e-4)


def test_n_step_arbiter_trains_on_windows_of_the_real_buffer():
    """The arbiter's windows (make_window_buffer over the run's storage) are consecutive steps of one trajectory,
    and CRAIL.update trains the arbiter on them."""
    from crail_torchrl.learner import make_replay_buffers, make_window_buffer, sample_sequences

    torch.manual_seed(0)
    env = make_env("HalfCheetah-v5", seed=0, max_episode_steps=25)
    crail = CRAIL.build(["sac2-nn256"], env.observation_spec["observation"].shape[-1], env.full_action_spec["action"],
                        fixed={"cpg": halfcheetah_cpg(exploration_scale=0.1)}, mixing_source="arbiter", hold_steps=5,
                        arbiter_kwargs={"n_steps": 5, "preset": "BASE"})
    assert crail.needs("windows") and crail.arbiter_data == "windows" and crail.arbiter_window == 5
    env.append_transform(crail.mixture.make_tensordict_primer())
    collector = Collector(env, crail.mixture, frames_per_batch=30, total_frames=60)
    transitions, _ = make_replay_buffers(1000, 16, 2, 10)
    windows = make_window_buffer(transitions, 5, 8)
    assert sample_sequences(windows) is None  # nothing stored yet
    for batch in collector:
        transitions.extend(batch.reshape(-1))
    collector.shutdown()
    sample = sample_sequences(windows).reshape(8, 5)
    ids, done = sample["collector", "traj_ids"], sample["next", "done"].squeeze(-1)
    same_episode = torch.cat([torch.ones(8, 1, dtype=torch.bool), ~done[:, :-1].cumsum(1).bool()], 1)
    assert (ids == ids[:, :1])[same_episode].all()  # one trajectory up to its first done
    follows = same_episode[:, 1:]
    torch.testing.assert_close(sample["observation"][:, 1:][follows], sample["next", "observation"][:, :-1][follows])
    before = [p.detach().clone() for p in crail.arbiter.loss.qvalue_network_params.values(True, True)]
    out = crail.update(transitions.sample(), None, sample_sequences(windows))
    assert torch.isfinite(out["arbiter"]["loss_arbiter"])
    after = list(crail.arbiter.loss.qvalue_network_params.values(True, True))
    assert any(not torch.equal(a, b) for a, b in zip(after, before))
    with pytest.raises(ValueError, match=r"windows must be \[B, 5\] or a flat batch of B \* 5 steps.*\(7,\)"):
        crail.update(None, None, transitions.sample(7))


def test_cpg_sac_recipe_with_an_n_step_arbiter(tmp_path):
    with initialize_config_dir(config_dir=str(recipe.CONFIG_DIR), version_base="1.3"):
        cfg = compose("config", overrides=[
            f"run_dir={tmp_path}", *TINY, "collector.updates_per_frame=0.25", "experiment=cpg_sac",
            "agent.mixing_source=arbiter", "agent.hold_steps=5", "agent.arbiter.n_steps=5", "agent.arbiter.acted_only=true"])
    result = recipe.run(cfg)
    assert result["frames"] == 40
    logged = sorted(p.name for p in (tmp_path / "logs" / "scalars" / "loss").rglob("*.csv") if "arbiter" in str(p))
    assert logged, "the arbiter logged no loss"


def test_recent_windows_start_among_the_newest_stored_steps():
    """EpisodeWindowSampler(recent=R): every window's first step is one of the last R stored steps (the last T
    while R < T), counted by hand on a storage of 100 steps of one episode; a wrapped storage is refused."""
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from crail_torchrl.learner import EpisodeWindowSampler

    def buffer(recent, capacity=1000):
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(capacity), sampler=EpisodeWindowSampler(5, recent=recent),
                                    batch_size=5 * 400)
        rb.extend(TensorDict({"x": torch.arange(100), ("collector", "traj_ids"): torch.zeros(100, dtype=torch.long),
                              ("next", "done"): torch.zeros(100, 1, dtype=torch.bool)}, [100]))
        return rb

    torch.manual_seed(0)
    starts = buffer(20).sample().reshape(400, 5)["x"][:, 0]
    assert starts.min() == 80 and starts.max() == 95  # the last 20 steps, of which windows of 5 fit from 80 to 95
    assert set(buffer(3).sample().reshape(400, 5)["x"][:, 0].tolist()) == {95}  # fewer than T recent: the last window
    assert buffer(0).sample().reshape(400, 5)["x"][:, 0].min() < 20  # 0: the whole storage
    with pytest.raises(RuntimeError, match="recent=20: the storage is full .* wrapped"):
        buffer(20, capacity=100).sample()
    with pytest.raises(ValueError, match="recent must be >= 0.*-1"):
        EpisodeWindowSampler(5, recent=-1)


def test_recent_arbiter_windows_in_the_recipe(tmp_path):
    """agent.arbiter.recent_frames reaches the arbiter's window sampler, and the run trains and checkpoints."""
    with initialize_config_dir(config_dir=str(recipe.CONFIG_DIR), version_base="1.3"):
        cfg = compose("config", overrides=[
            f"run_dir={tmp_path}", *TINY, "collector.updates_per_frame=0.25", "experiment=cpg_sac",
            "agent.mixing_source=arbiter", "agent.arbiter.n_steps=5", "agent.arbiter.recent_frames=15"])
    training = recipe.Training(cfg, {})
    assert training.windows.sampler.recent == 15 and training.crail.arbiter_recent == 15
    training.train()
    assert training.finish()["frames"] == 40
    logged = [p for p in (tmp_path / "logs" / "scalars" / "loss").rglob("*.csv") if "arbiter" in str(p)]
    assert logged, "the arbiter logged no loss"


@pytest.mark.parametrize("kwargs,message", [
    ({"recent_frames": 100}, "recent_frames=100 .* n_steps=1 trains on single transitions"),
    ({"recent_frames": -1, "n_steps": 5}, "recent_frames must be an integer >= 0.*-1"),
    ({"gamma": 1.5}, r"arbiter gamma must be None \(the learner's gamma=0.99\) or a number in \(0, 1\], got 1.5"),
    ({"gamma": "long"}, r"arbiter gamma must be .* got 'long'"),
])
def test_recent_frames_without_windows_is_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        CRAIL.build(["sac2-nn256"], 17, make_env("HalfCheetah-v5").full_action_spec["action"], mixing_source="arbiter",
                    arbiter_kwargs=kwargs)


@pytest.mark.parametrize("overrides,message", [
    (["agent.arbiter.recent_frames=100"], r"agent.arbiter.recent_frames=100 .* agent.arbiter.n_steps=1"),
    (["agent.arbiter.recent_frames=100", "agent.arbiter.n_steps=5", "buffer.capacity=20"],
     r"buffer.capacity=20 < collector.total_frames=40"),
    (["agent.arbiter.n_steps=3", "agent.arbiter.bootstrap=max"], "agent.arbiter.n_steps=3 .* bootstrap=max"),
    (["agent.arbiter.acted_only=true", "agent.arbiter.bootstrap=mixture"],
     "agent.arbiter.acted_only=true .* needs agent.arbiter.bootstrap=module.*got mixture"),
    (["agent.mixing_source=own", "agent.fixed_values=skip"],
     "agent.fixed_values=skip leaves the fixed controllers' own V untrained, but agent.mixing_source=own"),
    (["agent.fixed_values=never"], r"Unknown agent.fixed_values 'never'; valid: \['train', 'skip'\]"),
    (["agent.arbiter.gamma=0"], r"agent.arbiter.gamma must be null \(agent.gamma\) or a number in \(0, 1\], got 0"),
])
def test_arbiter_options_that_need_another_bootstrap_are_refused_before_anything_is_written(tmp_path, overrides, message):
    with initialize_config_dir(config_dir=str(recipe.CONFIG_DIR), version_base="1.3"):
        cfg = compose("config", overrides=[f"run_dir={tmp_path / 'run'}", *TINY, "experiment=cpg_sac",
                                           "agent.mixing_source=arbiter", *overrides])
    with pytest.raises(ValueError, match=message):
        recipe.run(cfg)
    assert not (tmp_path / "run").exists()


def test_skipping_the_priors_own_value_under_the_arbiter(tmp_path, recwarn):
    """agent.fixed_values=skip: the CPG is scored by the arbiter and evaluated as before, its own V is never
    trained (no update, no loss logged, no value at x_0 logged) and no 'never updated' warning is raised for it."""
    with initialize_config_dir(config_dir=str(recipe.CONFIG_DIR), version_base="1.3"):
        cfg = compose("config", overrides=[f"run_dir={tmp_path}", *TINY, "experiment=cpg_sac", "env.task=halfcheetah",
                                           "agent.mixing_source=arbiter", "agent.fixed_values=skip"])
    result = recipe.run(cfg)
    assert result["frames"] == 40 and set(result["eval"]) == {"sac2_nn256", "cpg", "mixture", "mixture_stochastic"}
    scalars = tmp_path / "logs" / "scalars"
    assert (scalars / "loss" / "sac2_nn256").is_dir() and (scalars / "loss" / "arbiter").is_dir()
    assert not (scalars / "loss" / "cpg").exists()
    assert (scalars / "eval" / "cpg" / "discounted_return.csv").exists() and (scalars / "eval" / "cpg" / "arbiter_value.csv").exists()
    assert not (scalars / "eval" / "cpg" / "value.csv").exists() and (scalars / "eval" / "sac2_nn256" / "value.csv").exists()
    assert not [w for w in recwarn if "never updated" in str(w.message)]
    _, _, crail, transitions, _ = recipe.build(cfg)
    recipe.load_checkpoint(tmp_path, crail, transitions)
    assert crail.modules["cpg"].num_updates == 0 and crail.modules["sac2_nn256"].num_updates > 0
