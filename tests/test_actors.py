import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from crail_torchrl.envs import make_env
from crail_torchrl.modules import (
    make_actor,
    make_critic,
    squashed_normal_log_prob,
)

OBS, ACT = 17, 6
SPEC = Bounded(-1.0, 1.0, (ACT,))
PRESETS = ["NN", "RBF", "BASE", "WIDE", "DEEP"]


def _all_actors():
    actors = {}
    for preset in PRESETS:
        actors[f"{preset}-stochastic"] = make_actor(preset, "stochastic", OBS, SPEC)
        actors[f"{preset}-deterministic"] = make_actor(preset, "deterministic", OBS, SPEC)
    return actors


def test_squashed_normal_matches_hand_formula():
    loc, scale, u = torch.tensor([0.3]), torch.tensor([0.5]), torch.tensor([0.6])
    z = math.atanh(0.6)
    expected = -0.5 * ((z - 0.3) / 0.5) ** 2 - math.log(0.5) - 0.5 * math.log(2 * math.pi) - math.log(1 - 0.36)
    assert squashed_normal_log_prob(loc, scale, u).item() == pytest.approx(expected, rel=1e-5)


def test_squashed_normal_integrates_to_one():
    # 1-d density on a fine grid over (-1, 1)
    u = torch.linspace(-1 + 1e-5, 1 - 1e-5, 200001, dtype=torch.float64)
    p = squashed_normal_log_prob(torch.tensor([0.4], dtype=torch.float64), 0.7, u[:, None]).exp()
    assert torch.trapezoid(p, u).item() == pytest.approx(1.0, abs=1e-3)


def test_stochastic_actor_density_matches_torchrl_tanh_normal():
    actor = make_actor("NN", "stochastic", OBS, SPEC)
    td = TensorDict({"observation": torch.randn(32, OBS)}, [32])
    with set_exploration_type(ExplorationType.RANDOM):
        td = actor(td)
    torch.testing.assert_close(actor.log_density(td), td["action_log_prob"], rtol=1e-4, atol=1e-3)
    # the log-std is global: one parameter vector, the same scale at every state
    assert torch.allclose(td["scale"], td["scale"][:1].expand_as(td["scale"]))
    assert actor.module[0].module.log_std.shape == (ACT,)


def test_deterministic_actor_modes():
    actor = make_actor("NN", "deterministic", OBS, SPEC, exploration_scale=0.2)
    td = TensorDict({"observation": torch.randn(8, OBS)}, [8])
    det = actor(td.clone())
    torch.testing.assert_close(det["action"], torch.tanh(det["loc"]))
    with set_exploration_type(ExplorationType.RANDOM):
        rnd = actor(td.clone())
    assert not torch.allclose(rnd["action"], det["action"])
    torch.testing.assert_close(actor.log_density(rnd), rnd["action_log_prob"])
    # the exploration density peaks at the deterministic action
    assert (actor.log_density(det) > actor.log_density(rnd)).all()


def test_every_actor_finite_at_every_other_actors_actions():
    actors = _all_actors()
    td = TensorDict({"observation": 3 * torch.randn(64, OBS)}, [64])
    actions = []
    with set_exploration_type(ExplorationType.RANDOM):
        for actor in actors.values():
            actions.append(actor(td.clone())["action"])
    # actions at and next to the bounds
    edge = torch.ones(64, ACT)
    edge[::2] *= -1
    actions += [edge, edge * (1 - 1e-7), edge * 0.999999, torch.zeros(64, ACT)]
    for name, actor in actors.items():
        for u in actions:
            lp = actor.log_density(td, u)
            assert lp.shape == (64,)
            assert torch.isfinite(lp).all(), name
            # and its gradient is finite too
            (g,) = torch.autograd.grad(lp.sum(), [p for p in actor.parameters() if p.requires_grad][0], allow_unused=True)
            assert g is None or torch.isfinite(g).all(), name


@pytest.mark.parametrize("preset", ["NN", "RBF"])
def test_critics(preset):
    v = make_critic(preset, "V", OBS)
    q = make_critic(preset, "Q", OBS, ACT)
    td = TensorDict({"observation": torch.randn(5, OBS), "action": SPEC.rand((5,))}, [5])
    assert v(td)["state_value"].shape == (5, 1)
    assert q(td)["state_action_value"].shape == (5, 1)
    with pytest.raises(ValueError, match="action_dim"):
        make_critic(preset, "Q", OBS)


def test_actor_errors():
    with pytest.raises(ValueError, match="valid kinds"):
        make_actor("NN", "gaussian", OBS, SPEC)
    with pytest.raises(ValueError, match=r"bounded in \[-1, 1\]"):
        make_actor("NN", "stochastic", OBS, Bounded(-2.0, 2.0, (ACT,)))
    with pytest.raises(ValueError, match="exploration_scale"):
        make_actor("NN", "deterministic", OBS, SPEC, exploration_scale=0.0)


@pytest.mark.parametrize("backend", ["gymnasium", "dm_control"])
def test_actors_drive_real_envs(backend):
    env = make_env("hopper", backend, seed=0)
    obs_dim = env.observation_spec["observation"].shape[-1]
    spec = env.full_action_spec["action"]
    for kind in ["stochastic", "deterministic"]:
        actor = make_actor("RBF", kind, obs_dim, spec)
        with set_exploration_type(ExplorationType.RANDOM):
            td = env.rollout(5, actor, break_when_any_done=False)
        assert torch.isfinite(td["action_log_prob"]).all()
        assert spec.is_in(td["action"])


def test_log_probs_survive_the_collector():
    from torchrl.collectors import Collector

    env = make_env("hopper", seed=0)
    obs_dim, spec = env.observation_spec["observation"].shape[-1], env.full_action_spec["action"]
    for kind in ["stochastic", "deterministic"]:
        actor = make_actor("RBF", kind, obs_dim, spec)
        collector = Collector(env, actor, frames_per_batch=10, total_frames=10)
        data = next(iter(collector))
        collector.shutdown()
        torch.testing.assert_close(data["action_log_prob"], actor.log_density(data, data["action"]), rtol=1e-4, atol=1e-3)
