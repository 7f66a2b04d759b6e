import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Bounded, Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules.utils import get_primers_from_module

from crail_torchrl.envs import make_env
from crail_torchrl.modules import make_actor
from crail_torchrl.modules.cpg import HopfCPG
from crail_torchrl.modules.cpg_params import HALFCHEETAH_CPG_PARAMS, env_control_dt, halfcheetah_cpg
from crail_torchrl.modules.fixed import FixedPolicy

ACT = 6
SPEC = Bounded(-1.0, 1.0, (ACT,))
AMP = [0.9, 0.5, 1.4, 0.3, 0.7, 1.0]
PHASE = [0.0, 0.5, -1.0, 2.0, 3.0, -2.5]
OFFSET = [0.1, -0.2, 0.0, 0.3, -0.1, 0.0]


def _cpg(**kw):
    kw = {"frequency": 1.7, "dt": 0.05, "gamma": 2.0, "mu": 1.0, **kw}
    return HopfCPG(AMP, PHASE, OFFSET, **kw)


def _td(state, is_init=False):
    state = torch.as_tensor(state, dtype=torch.float32)
    batch = state.shape[:-1]
    return TensorDict({"cpg_state": state, "is_init": torch.full((*batch, 1), is_init)}, batch)


def test_one_step_update_hand_computed():
    cpg = _cpg()
    x, y = 0.3, -0.4  # r = 0.5, theta = atan2(-0.4, 0.3)
    td = cpg(_td([x, y]))
    r, theta = 0.5, math.atan2(y, x)
    omega, gamma, mu, dt = 2 * math.pi * 1.7, 2.0, 1.0, 0.05
    # the action at the input state
    expected = [max(-1.0, min(1.0, a * r * math.cos(theta + p) + o)) for a, p, o in zip(AMP, PHASE, OFFSET)]
    torch.testing.assert_close(td["action"], torch.tensor(expected))
    # exact flow of dr = gamma (mu - r^2) r dt, dtheta = omega dt
    r2 = mu * r**2 / (r**2 + (mu - r**2) * math.exp(-2 * gamma * mu * dt))
    nxt = [math.sqrt(r2) * math.cos(theta + omega * dt), math.sqrt(r2) * math.sin(theta + omega * dt)]
    torch.testing.assert_close(td["next", "cpg_state"], torch.tensor(nxt))
    # ... which is the Hopf ODE in Cartesian form, integrated finely
    s = torch.tensor([x, y], dtype=torch.float64)
    n = 20000
    for _ in range(n):
        q = gamma * (mu - s.pow(2).sum())
        s = s + (dt / n) * torch.stack([q * s[0] - omega * s[1], q * s[1] + omega * s[0]])
    torch.testing.assert_close(td["next", "cpg_state"], s.float(), atol=1e-4, rtol=0)
    # the origin is a fixed point and the limit cycle is invariant
    assert torch.equal(cpg.step_state(torch.zeros(2)), torch.zeros(2))
    assert cpg.step_state(torch.tensor([0.6, 0.8])).norm().item() == pytest.approx(1.0, abs=1e-6)


def test_is_init_replaces_the_state():
    cpg = _cpg(init_radius=0.2)
    garbage = torch.tensor([[5.0, -3.0], [5.0, -3.0]])
    td = TensorDict({"cpg_state": garbage, "is_init": torch.tensor([[True], [False]])}, [2])
    td = cpg(td)
    init = torch.tensor([0.2, 0.0])
    torch.testing.assert_close(td["action"][0], cpg.output(init))
    torch.testing.assert_close(td["next", "cpg_state"][0], cpg.step_state(init))
    torch.testing.assert_close(td["action"][1], cpg.output(garbage[1]))
    assert torch.equal(td["cpg_state"], garbage)  # the input entry itself is left as stored


@pytest.mark.parametrize("primer_default", ["module", "garbage"])
def test_state_resets_across_env_rollout(primer_default):
    cpg = _cpg()
    env = make_env("halfcheetah", "gymnasium", seed=0, max_episode_steps=5)
    if primer_default == "module":
        env.append_transform(cpg.make_tensordict_primer())
    else:  # the reset must come from is_init, whatever the primer writes
        env.append_transform(TensorDictPrimer({"cpg_state": Unbounded((2,))}, default_value=7.0, expand_specs=True))
    td = env.rollout(13, cpg, break_when_any_done=False)
    is_init = td["is_init"].squeeze(-1)
    assert is_init.nonzero().squeeze(-1).tolist() == [0, 5, 10]
    # within an episode the state is carried from "next" to the root
    carried = ~is_init[1:]
    torch.testing.assert_close(td["cpg_state"][1:][carried], td["next", "cpg_state"][:-1][carried])
    # at every episode start the oscillator restarts from its initial state
    init = cpg.init_state
    for t in (0, 5, 10):
        torch.testing.assert_close(td["action"][t], cpg.output(init))
        torch.testing.assert_close(td["next", "cpg_state"][t], cpg.step_state(init))
        if primer_default == "module":
            torch.testing.assert_close(td["cpg_state"][t], init)
    # three identical episodes (the CPG is open loop)
    torch.testing.assert_close(td["action"][0:5], td["action"][5:10])


def _other_actions(n, obs_dim=17):
    td = TensorDict({"observation": 3 * torch.randn(n, obs_dim)}, [n])
    acts = []
    with set_exploration_type(ExplorationType.RANDOM):
        for kind in ("stochastic", "deterministic"):
            acts.append(make_actor("NN", kind, obs_dim, SPEC)(td.clone())["action"])
    edge = torch.ones(n, ACT)
    edge[::2] *= -1
    return acts + [edge, -edge, edge * (1 - 1e-7), torch.zeros(n, ACT), SPEC.rand((n,))]


def test_fixed_policy_density_finite_and_matches_log_prob():
    policy = FixedPolicy(_cpg(), SPEC, exploration_scale=0.25)
    n = 64
    td = _td(torch.randn(n, 2) * 1.5)
    td["is_init"][::7] = True
    for u in _other_actions(n):
        lp = policy.log_density(td, u)
        assert lp.shape == (n,)
        assert torch.isfinite(lp).all()
    loc, scale = policy.dist_params(td)
    assert torch.isfinite(loc).all() and loc.abs().max() <= math.atanh(1 - 1e-3) + 1e-4
    assert scale == 0.25
    with set_exploration_type(ExplorationType.RANDOM):
        rnd = policy(td.clone())
    torch.testing.assert_close(policy.log_density(rnd, rnd["action"]), rnd["action_log_prob"])
    # deterministic acting: the controller's action (clamped inside (-1, 1)), the density's peak
    det = policy(td.clone())
    torch.testing.assert_close(det["action"], policy.controller.output(policy.controller.current_state(td)).clamp(-1 + 1e-3, 1 - 1e-3))
    assert (policy.log_density(det) > policy.log_density(rnd)).all()
    # in deterministic mode the written log-prob is the density at the written action too
    torch.testing.assert_close(det["action_log_prob"], policy.log_density(det))


def test_fixed_policy_density_is_a_function_of_the_tensordict():
    policy = FixedPolicy(_cpg(), SPEC)
    td = _td(torch.randn(16, 2))
    keys = set(td.keys(True, True))
    u = SPEC.rand((16,))
    lp1 = policy.log_density(td, u)
    assert set(td.keys(True, True)) == keys  # nothing written
    # acting elsewhere (which would move any internal state) does not change it
    for _ in range(3):
        policy(_td(torch.randn(16, 2)))
    torch.testing.assert_close(policy.log_density(td, u), lp1)
    # and a copy of the td in a fresh policy gives the same value
    torch.testing.assert_close(FixedPolicy(_cpg(), SPEC).log_density(td.clone(), u), lp1)


def test_fixed_policy_has_no_trainable_parameters():
    assert not [p for p in FixedPolicy(_cpg(), SPEC).parameters() if p.requires_grad]
    net = torch.nn.Sequential(torch.nn.Linear(17, ACT), torch.nn.Tanh())
    policy = FixedPolicy(net, SPEC)
    assert not [p for p in policy.parameters() if p.requires_grad]
    td = policy(TensorDict({"observation": torch.randn(4, 17)}, [4]))
    assert not td["action"].requires_grad
    assert policy.log_density(td, SPEC.rand((4,))).shape == (4,)


def test_fixed_policy_plain_callable_and_advance_state():
    gain = torch.linspace(-1, 1, ACT)
    policy = FixedPolicy(lambda obs: torch.tanh(obs[..., :ACT] * gain), SPEC)
    td = policy(TensorDict({"observation": torch.randn(5, 17)}, [5]))
    torch.testing.assert_close(td["action"], torch.tanh(td["observation"][..., :ACT] * gain).clamp(-1 + 1e-3, 1 - 1e-3))
    # a stateful controller advances its state without acting
    stateful = FixedPolicy(_cpg(), SPEC)
    td = _td(torch.randn(5, 2))
    stateful.advance_state(td)
    assert set(td.keys(True, True)) == {"cpg_state", "is_init", ("next", "cpg_state")}
    torch.testing.assert_close(td["next", "cpg_state"], stateful.controller.step_state(td["cpg_state"]))


def test_errors():
    with pytest.raises(ValueError, match="frequency"):
        HopfCPG(AMP, PHASE, frequency=0.0, dt=0.05)
    with pytest.raises(ValueError, match="phase must have 6"):
        HopfCPG(AMP, PHASE[:3], frequency=1.0, dt=0.05)
    with pytest.raises(ValueError, match="dt"):
        HopfCPG(AMP, PHASE, frequency=1.0, dt=-1)
    with pytest.raises(ValueError, match="exploration_scale"):
        FixedPolicy(_cpg(), SPEC, exploration_scale=0)
    with pytest.raises(ValueError, match="drives 6 joints"):
        FixedPolicy(_cpg(), Bounded(-1.0, 1.0, (3,)))
    with pytest.raises(ValueError, match="eps"):
        FixedPolicy(_cpg(), SPEC, eps=1.0)
    with pytest.raises(KeyError, match="make_tensordict_primer"):
        FixedPolicy(_cpg(), SPEC)(TensorDict({"is_init": torch.zeros(1, dtype=torch.bool)}, []))
    with pytest.raises(ValueError, match="valid backends"):
        halfcheetah_cpg("mujoco")


def test_inside_collector_with_resets():
    env = make_env("halfcheetah", "gymnasium", seed=1, max_episode_steps=7)
    policy = halfcheetah_cpg("gymnasium")
    primer = get_primers_from_module(policy)
    assert isinstance(primer, TensorDictPrimer)
    env.append_transform(primer)
    collector = Collector(env, policy, frames_per_batch=20, total_frames=40)
    batches = [b for b in collector]
    collector.shutdown()
    data = torch.cat(batches, 0)
    assert data.shape == (40,)
    is_init = data["is_init"].squeeze(-1)
    assert is_init[::7].all() and is_init.sum() == 6
    carried = ~is_init[1:]
    torch.testing.assert_close(data["cpg_state"][1:][carried], data["next", "cpg_state"][:-1][carried])
    # the collector explores (RANDOM), and the stored log-probs are re-computable from the stored data
    assert torch.isfinite(data["action_log_prob"]).all()
    assert (data["action"] - torch.tanh(policy.dist_params(data)[0])).abs().max() > 0.05  # sampled, not the mode
    torch.testing.assert_close(policy.log_density(data), data["action_log_prob"])
    torch.testing.assert_close(halfcheetah_cpg("gymnasium").log_density(data, data["action"]), data["action_log_prob"])


def _ret(env, policy, steps):
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        return env.rollout(steps, policy, break_when_any_done=False)["next", "reward"].sum().item()


@pytest.mark.parametrize("backend", ["gymnasium", "dm_control"])
def test_shipped_params_run_forward(backend):
    env = make_env("halfcheetah", backend, seed=0)
    assert HALFCHEETAH_CPG_PARAMS[backend]["dt"] == pytest.approx(env_control_dt(env))
    policy = halfcheetah_cpg(backend)
    env.append_transform(policy.controller.make_tensordict_primer())
    cpg_return = _ret(env, policy, 200)
    zero_return = _ret(env, lambda td: td.set("action", torch.zeros(ACT)), 200)
    if backend == "gymnasium":
        assert cpg_return > 100, cpg_return  # about 650 in 200 steps; zero actions give about 0
    assert cpg_return > zero_return + 5, (cpg_return, zero_return)


@pytest.mark.parametrize("mode", ["stepwise", "episodic"])
def test_greedy_mixture_that_selects_the_cpg_acts_as_the_cpg_alone_bit_for_bit(mode):
    from test_mixture import constant_value

    from crail_torchrl.modules import MixtureActor

    def rollout(policy, primer):
        env = make_env("halfcheetah", "gymnasium", seed=3)
        env.append_transform(primer)
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            return env.rollout(300, policy, break_when_any_done=False)

    cpg = halfcheetah_cpg("gymnasium")
    learner = make_actor("NN", "stochastic", 17, Bounded(-1.0, 1.0, (ACT,)))
    mixture = MixtureActor([learner, cpg], [constant_value(0.0, 17), constant_value(50.0, 17)], beta=1.0, mode=mode)
    mixed = rollout(mixture, mixture.make_tensordict_primer())
    alone = rollout(cpg, cpg.controller.make_tensordict_primer())
    assert (mixed["mixture_component"] == 1).all()
    # the round trip through the CPG's pre-tanh mean would move some actions by an ulp
    assert not torch.equal(torch.tanh(cpg.dist_params(alone)[0]), alone["action"])
    assert torch.equal(mixed["action"], alone["action"])
    assert torch.equal(mixed["next", "reward"], alone["next", "reward"])
