"""MixtureActor (Eq. 1 and Eq. 2, Alg. 1 and Alg. 2)."""

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from crail_torchrl.envs import make_env
from crail_torchrl.modules import MixtureActor, StateValueCritic, make_actor, make_critic, squashed_normal_log_prob

OBS, ACT = 4, 2
SPEC = Bounded(-1.0, 1.0, (ACT,))


def constant_value(c, obs_dim=OBS):
    net = nn.Linear(obs_dim, 1)
    with torch.no_grad():
        net.weight.zero_()
        net.bias.fill_(c)
    return StateValueCritic(net)


def three_components(values=(0.0, 1.0, 2.0)):
    actors = [
        make_actor("NN", "stochastic", OBS, SPEC),
        make_actor("RBF", "deterministic", OBS, SPEC, exploration_scale=0.2),
        make_actor("BASE", "stochastic", OBS, SPEC, init_log_std=-1.0),
    ]
    return actors, [constant_value(v) for v in values]


def states(n):
    return TensorDict({"observation": torch.randn(n, OBS)}, [n])


def test_log_density_equals_brute_force_sum():
    actors, values = three_components()
    beta = 0.7
    mixture = MixtureActor(actors, values, beta=beta)
    with set_exploration_type(ExplorationType.RANDOM):
        td = mixture(states(64))
    alpha = torch.softmax(beta * torch.tensor([0.0, 1.0, 2.0]), 0)
    density = sum(
        alpha[i] * squashed_normal_log_prob(*a.dist_params(td), td["action"]).double().exp() for i, a in enumerate(actors)
    )
    torch.testing.assert_close(td["action_log_prob"].double(), density.log(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(td["mixture_weights"], alpha.expand(64, 3))
    torch.testing.assert_close(td["mixture_values"], torch.tensor([0.0, 1.0, 2.0]).expand(64, 3))  # the V_i behind them
    torch.testing.assert_close(mixture.log_prob(td, td["action"]), td["action_log_prob"])
    selected = torch.stack([a.log_density(td, td["action"]) for a in actors])[td["mixture_component"], torch.arange(64)]
    torch.testing.assert_close(td["selected_log_prob"], selected)


def test_component_frequencies_match_alpha():
    actors, values = three_components((0.0, 0.5, 1.5))
    mixture = MixtureActor(actors, values, beta=1.0)
    n = 20000
    with set_exploration_type(ExplorationType.RANDOM):
        td = mixture(states(n))
    alpha = torch.softmax(torch.tensor([0.0, 0.5, 1.5]), 0)
    freq = torch.bincount(td["mixture_component"], minlength=3).float() / n
    # each frequency within 4 binomial standard errors of alpha_i
    se = (alpha * (1 - alpha) / n).sqrt()
    assert ((freq - alpha).abs() < 4 * se).all(), (freq, alpha)


def test_beta_zero_is_uniform_and_negative_beta_is_an_error():
    actors, values = three_components((0.0, 10.0, -5.0))
    td = MixtureActor(actors, values, beta=0.0)(states(8))
    torch.testing.assert_close(td["mixture_weights"], torch.full((8, 3), 1 / 3))
    with pytest.raises(ValueError, match=r"beta must be a finite number >= 0, got -1.0"):
        MixtureActor(actors, values, beta=-1.0)
    mixture = MixtureActor(actors, values, beta=1.0)
    with pytest.raises(ValueError, match="beta"):
        mixture.beta = -0.5
    assert mixture.beta == 1.0


def test_deterministic_acting_takes_the_most_probable_component():
    actors, values = three_components((0.0, 3.0, 1.0))
    mixture = MixtureActor(actors, values, beta=1.0)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = mixture(states(16))
    assert (td["mixture_component"] == 1).all()
    loc, _ = actors[1].dist_params(td)
    torch.testing.assert_close(td["action"], torch.tanh(loc))


def test_action_specs_that_disagree_are_an_error():
    other = make_actor("NN", "stochastic", OBS, Bounded(-1.0, 1.0, (ACT + 1,)))
    with pytest.raises(ValueError, match="action specs disagree.*'b' has BoundedContinuous\\(shape=\\(3,\\)"):
        MixtureActor([make_actor("NN", "stochastic", OBS, SPEC), other], [constant_value(0), constant_value(0)], names=["a", "b"])
    with pytest.raises(ValueError, match="at least one component"):
        MixtureActor([], [])
    with pytest.raises(ValueError, match="valid modes"):
        MixtureActor(*three_components(), mode="per-episode")


def _collect(env, policy, frames_per_batch, total_frames):
    collector = Collector(env, policy, frames_per_batch=frames_per_batch, total_frames=total_frames)
    batches = [b.clone() for b in collector]
    collector.shutdown()
    return torch.cat(batches)


@pytest.mark.parametrize("backend", ["gymnasium", "dm_control"])
def test_mixture_runs_in_collector(backend):
    env = make_env("hopper", backend, seed=0)
    obs_dim = env.observation_spec["observation"].shape[-1]
    spec = env.full_action_spec["action"]
    actors = [make_actor("RBF", "stochastic", obs_dim, spec), make_actor("RBF", "deterministic", obs_dim, spec)]
    mixture = MixtureActor(actors, [make_critic("RBF", "V", obs_dim), make_critic("NN", "V", obs_dim)], beta=1.0)
    data = _collect(env, mixture, 20, 40)
    assert data.shape == (40,)
    assert spec.is_in(data["action"])
    assert torch.isfinite(data["action_log_prob"]).all()
    assert set(data["mixture_component"].tolist()) <= {0, 1}


def test_episodic_mode_keeps_one_component_per_episode_across_batches():
    torch.manual_seed(3)
    base = make_env("halfcheetah", seed=0, max_episode_steps=7)
    obs_dim = base.observation_spec["observation"].shape[-1]
    spec = base.full_action_spec["action"]
    actors = [make_actor("RBF", "stochastic", obs_dim, spec) for _ in range(3)]
    mixture = MixtureActor(actors, [make_critic("RBF", "V", obs_dim) for _ in range(3)], beta=0.0, mode="episodic")
    env = base.append_transform(mixture.make_tensordict_primer())
    # 5 frames per batch, 7 steps per episode: episodes straddle batch boundaries
    data = _collect(env, mixture, 5, 70)
    traj = data["collector", "traj_ids"]
    per_episode = {}
    for t, c in zip(traj.tolist(), data["mixture_component"].tolist()):
        per_episode.setdefault(t, set()).add(c)
    assert len(per_episode) == 10
    assert all(len(c) == 1 for c in per_episode.values()), per_episode
    # it reselects at each reset: with uniform weights over 3, 10 episodes are not all alike
    assert len({next(iter(c)) for c in per_episode.values()}) > 1


def test_episodic_mode_errors():
    env = make_env("hopper", seed=0, max_episode_steps=4)
    obs_dim = env.observation_spec["observation"].shape[-1]
    spec = env.full_action_spec["action"]
    comps = [make_actor("RBF", "stochastic", obs_dim, spec) for _ in range(3)]
    mixture = MixtureActor(comps, [make_critic("RBF", "V", obs_dim) for _ in range(3)], beta=0.0, mode="episodic")
    # rollouts keep the policy's outputs from step to step: one component per episode
    td = env.rollout(12, mixture, break_when_any_done=False)
    comp = td["mixture_component"].reshape(3, 4)
    assert (comp == comp[:, :1]).all()
    # a step that starts no episode and carries no choice: a clear error
    mid = TensorDict({"observation": torch.randn(2, obs_dim), "is_init": torch.zeros(2, 1, dtype=torch.bool)}, [2])
    with pytest.raises(KeyError, match="make_tensordict_primer"):
        mixture(mid)
    with pytest.raises(KeyError, match="InitTracker"):
        mixture(TensorDict({"observation": torch.randn(2, obs_dim)}, [2]))
    # stepwise mixtures of stateless components need no primer
    assert mixture.as_stepwise().make_tensordict_primer() is None


def test_held_selection_reselects_every_k_steps_of_each_episode_across_batches():
    torch.manual_seed(0)
    base = make_env("halfcheetah", seed=0, max_episode_steps=11)
    obs_dim = base.observation_spec["observation"].shape[-1]
    spec = base.full_action_spec["action"]
    actors = [make_actor("RBF", "stochastic", obs_dim, spec) for _ in range(3)]
    mixture = MixtureActor(actors, [make_critic("RBF", "V", obs_dim) for _ in range(3)], beta=0.0, hold_steps=4)
    env = base.append_transform(mixture.make_tensordict_primer())
    data = _collect(env, mixture, 5, 110)  # 5 frames a batch, 11 steps an episode: holds straddle batches
    step = data["step_count"].reshape(-1)
    component = data["mixture_component"].reshape(10, 11)
    # steps 0-3, 4-7 and 8-10 of every episode are one component each
    for start, stop in ((0, 4), (4, 8), (8, 11)):
        assert (component[:, start:stop] == component[:, start:start + 1]).all(), component
    torch.testing.assert_close(data["mixture_held_steps"].reshape(-1), step % 4 + 1)
    # it does reselect: with uniform weights over 3, the 30 holds are not all one component
    assert len(set(component[:, [0, 4, 8]].reshape(-1).tolist())) == 3
    # the stored density is still pi_bar's at the state (Eq. 1), not the held component's
    torch.testing.assert_close(mixture.log_prob(data, data["action"]), data["action_log_prob"])


def test_held_selection_rule_by_hand_greedy_and_stochastic():
    actors, values = three_components((0.0, 1.0, 5.0))  # component 2 is the most probable
    mixture = MixtureActor(actors, values, beta=1.0, hold_steps=3)

    def step(previous, held, is_init):
        td = states(3).update({"mixture_component": torch.tensor(previous), "mixture_held_steps": torch.tensor(held),
                               "is_init": torch.tensor(is_init).unsqueeze(-1)})
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            out = mixture(td)
        return out["mixture_component"].tolist(), out["mixture_held_steps"].tolist()

    # held 1 and 2 steps: kept; held 3 steps: the greedy choice (2); an episode start: chosen afresh
    assert step([0, 0, 1], [1, 2, 3], [False, False, False]) == ([0, 0, 2], [2, 3, 1])
    assert step([0, 1, -1], [2, 1, 0], [True, False, False]) == ([2, 1, 2], [1, 2, 1])
    # the BC target's view reselects at every step and carries nothing
    view = mixture.as_stepwise()
    assert view.hold_steps == 1 and mixture.hold_steps == 3
    assert "mixture_held_steps" not in view.in_keys + view.out_keys and "mixture_component" not in view.in_keys
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert (view(states(4))["mixture_component"] == 2).all()
    assert "mixture_held_steps" not in view(states(4)).keys()


@pytest.mark.parametrize("hold,mode,message", [
    (0, "stepwise", r"hold_steps must be an integer >= 1 \(1: reselect at every step\), got 0"),
    (2.5, "stepwise", r"hold_steps must be an integer >= 1 .* got 2.5"),
    (True, "stepwise", r"hold_steps must be an integer >= 1 .* got True"),
    (5, "episodic", r"hold_steps=5 applies to mode='stepwise'; mode='episodic' holds its choice for the whole episode"),
])
def test_bad_hold_steps_are_named(hold, mode, message):
    with pytest.raises(ValueError, match=message):
        MixtureActor(*three_components(), hold_steps=hold, mode=mode)


def test_held_selection_needs_its_carried_keys():
    mixture = MixtureActor(*three_components(), hold_steps=2)
    with pytest.raises(KeyError, match="hold_steps=2 needs 'is_init'.*InitTracker"):
        mixture(states(2))
    mid = states(2).update({"is_init": torch.zeros(2, 1, dtype=torch.bool)})
    with pytest.raises(KeyError, match="hold_steps=2 carries the chosen component under 'mixture_component'"):
        mixture(mid)


def test_as_stepwise_shares_components_and_beta():
    actors, values = three_components()
    mixture = MixtureActor(actors, values, beta=0.3, mode="episodic")
    view = mixture.as_stepwise()
    assert view.mode == "stepwise" and mixture.mode == "episodic"
    assert view.actors is mixture.actors
    mixture.beta = 2.0
    assert view.beta == 2.0
    td = view(states(4))  # no is_init needed: it reselects at every step
    assert td["action"].shape == (4, ACT)


def test_offsets_shift_eq_2_and_the_values_the_mixture_writes():
    mixture = MixtureActor(*three_components(), beta=1.0, names=["a", "b", "c"])
    td = states(5)
    assert mixture.value_offsets.tolist() == [0.0, 0.0, 0.0]  # the paper's Eq. 2
    mixture.set_value_offsets({"c": 3.0})
    by_hand = torch.tensor([0.0, 1.0, -1.0]).exp()
    by_hand = by_hand / by_hand.sum()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = mixture(td.clone())
    torch.testing.assert_close(out["mixture_weights"], by_hand.expand(5, 3))
    torch.testing.assert_close(out["mixture_values"], torch.tensor([0.0, 1.0, -1.0]).expand(5, 3))
    assert (out["mixture_component"] == 1).all()  # b is now the top module
    torch.testing.assert_close(mixture.log_weights(td).exp(), by_hand.expand(5, 3))
    torch.testing.assert_close(mixture.state_values(td), torch.tensor([0.0, 1.0, 2.0]).expand(5, 3))  # V_i itself
    episodic = MixtureActor(*three_components(), mode="episodic")
    episodic.set_value_offsets([0.0, 0.0, 3.0])
    torch.testing.assert_close(episodic.as_stepwise().log_weights(td).exp(), by_hand.expand(5, 3))  # the BC target's
    mixture.set_value_offsets([1.0, 2.0, 3.0])
    assert mixture.value_offsets.tolist() == [1.0, 2.0, 3.0]


@pytest.mark.parametrize(
    "offsets,message",
    [
        ({"d": 1.0}, r"value offsets for unknown components \['d'\]; the components are \['a', 'b', 'c'\]"),
        ([1.0, 2.0], r"got 2 value offsets for 3 components \['a', 'b', 'c'\]"),
        ({"b": float("nan")}, r"value offsets must be finite numbers, got \{'b': nan\}"),
    ],
)
def test_bad_offsets_are_named_and_change_nothing(offsets, message):
    mixture = MixtureActor(*three_components(), names=["a", "b", "c"])
    mixture.set_value_offsets([0.5, 0.5, 0.5])
    with pytest.raises(ValueError, match=message):
        mixture.set_value_offsets(offsets)
    assert mixture.value_offsets.tolist() == [0.5, 0.5, 0.5]
