"""ArbiterLoss: one critic scores every module for Eq. 2 (docs/learner.md, "The arbiter").

The TD targets are checked against the formulas of the module docstring, computed here by hand from
a linear Q with known weights and constant-action controllers; the ranking test runs the shipped CPG
against the zero action on HalfCheetah-v5 with torchrl's Collector and replay buffer.
"""
import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.objectives import SoftUpdate

from crail_torchrl.envs import make_env
from crail_torchrl.learner import CRAIL
from crail_torchrl.modules import FixedPolicy, MixtureActor, StateValueCritic, make_critic
from crail_torchrl.modules.critics import ActionValueCritic
from crail_torchrl.modules.cpg_params import halfcheetah_cpg
from crail_torchrl.networks import ApproximatorSpec
from crail_torchrl.objectives import ArbiterLoss

OBS, ACT, GAMMA = 3, 2, 0.9
SPEC = Bounded(-1.0, 1.0, (ACT,))
A = (torch.tensor([0.5, -0.5]), torch.tensor([-0.25, 0.75]))  # the two controllers' constant actions


class LinearQ(nn.Module):
    """Q(x, u) = W [x, u] + b, ``outputs`` values."""

    def __init__(self, outputs=1):
        super().__init__()
        self.linear = nn.Linear(OBS + ACT, outputs)
        with torch.no_grad():
            self.linear.weight.copy_(torch.arange(1.0, 1.0 + outputs * (OBS + ACT)).reshape(outputs, -1) / 10 - 0.4)
            self.linear.bias.copy_(torch.arange(outputs, dtype=torch.float32) * 0.5 - 0.2)

    def forward(self, observation, action):
        return self.linear(torch.cat([observation, action], -1))


def constant(a, scale=0.3):
    return FixedPolicy(lambda x: a.expand(*x.shape[:-1], ACT), SPEC, exploration_scale=scale, eps=1e-6)


def arbiter(bootstrap, outputs=None, **kwargs):
    net = LinearQ(outputs or (2 if bootstrap == "module" else 1))
    loss = ArbiterLoss(ActionValueCritic(net), [constant(a) for a in A], bootstrap=bootstrap, **kwargs)
    loss.make_value_estimator(gamma=GAMMA)
    return loss, net.linear.weight.detach().clone(), net.linear.bias.detach().clone()


def batch(n=5, terminated=()):
    g = torch.Generator().manual_seed(1)
    term = torch.zeros(n, 1, dtype=torch.bool)
    term[list(terminated)] = True
    return TensorDict({
        "observation": torch.randn(n, OBS, generator=g), "action": torch.rand(n, ACT, generator=g) * 2 - 1,
        "next": {"observation": torch.randn(n, OBS, generator=g), "reward": torch.randn(n, 1, generator=g),
                 "done": term.clone(), "terminated": term},
    }, [n])


def linear(w, b, x, u):
    """[n, outputs]: the hand-written Q."""
    return x @ w[:, :OBS].T + u @ w[:, OBS:].T + b


def by_hand_scores(w, b, x, outputs):
    """V_i(x) = Q(x, a_i), module i by output i when there is one output per module."""
    cols = [linear(w, b, x, a.expand(len(x), ACT))[:, i if outputs > 1 else 0] for i, a in enumerate(A)]
    return torch.stack(cols, -1)


@pytest.mark.parametrize("bootstrap", ["mixture", "max", "module"])
def test_td_target_and_loss_by_hand(bootstrap):
    loss, w, b = arbiter(bootstrap, beta=0.7)
    td = batch(terminated=[2])
    x, u, x1 = td["observation"], td["action"], td["next", "observation"]
    r, live = td["next", "reward"], 1.0 - td["next", "terminated"].float()
    v1 = by_hand_scores(w, b, x1, w.shape[0])  # the target critic equals the online one before any update
    if bootstrap == "mixture":
        alpha = torch.exp(0.7 * v1) / torch.exp(0.7 * v1).sum(-1, keepdim=True)
        y = r + GAMMA * live * (alpha * v1).sum(-1, keepdim=True)
    elif bootstrap == "max":
        y = r + GAMMA * live * torch.maximum(v1[:, :1], v1[:, 1:])
    else:
        y = r + GAMMA * live * v1  # [n, 2]: head i follows module i
    torch.testing.assert_close(loss.target_value(td), y, atol=1e-5, rtol=1e-5)
    assert torch.equal(loss.target_value(td)[2], r[2].expand(y.shape[-1]))  # no bootstrap where terminated
    out = loss(td)
    q = linear(w, b, x, u)
    torch.testing.assert_close(out["loss_arbiter"], ((q - y) ** 2).mean(), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(loss.module_values(td), by_hand_scores(w, b, x, w.shape[0]), atol=1e-5, rtol=1e-5)
    assert set(td.keys(True)) == set(batch(terminated=[2]).keys(True))  # nothing written into the batch


def test_target_critic_is_the_bootstrap_and_soft_update_moves_it():
    loss, w, b = arbiter("max")
    td = batch()
    before = loss.target_value(td)
    with torch.no_grad():  # the online critic moves; the target stays until SoftUpdate
        for p in loss.qvalue_network_params.values(True, True):
            p.add_(1.0)
    torch.testing.assert_close(loss.target_value(td), before)
    assert not any(p.requires_grad for p in loss.target_qvalue_network_params.values(True, True))  # a constant
    SoftUpdate(loss, tau=1.0).step()
    shifted = td["next", "reward"] + GAMMA * (by_hand_scores(w + 1, b + 1, td["next", "observation"], 1).max(-1, keepdim=True).values)
    torch.testing.assert_close(loss.target_value(td), shifted, atol=1e-5, rtol=1e-5)


def windows(components, done=(), terminated=(), n=4):
    """[B, n] windows of consecutive steps: ``components[b][k]`` acted at step k of window b; (b, k) pairs of
    ``done`` / ``terminated`` end the episode after that step."""
    g = torch.Generator().manual_seed(2)
    shape = (len(components), n)
    term, end = torch.zeros(*shape, 1, dtype=torch.bool), torch.zeros(*shape, 1, dtype=torch.bool)
    for b, k in terminated:
        term[b, k] = end[b, k] = True
    for b, k in done:
        end[b, k] = True
    return TensorDict({
        "observation": torch.randn(*shape, OBS, generator=g), "action": torch.rand(*shape, ACT, generator=g) * 2 - 1,
        "mixture_component": torch.tensor(components),
        "next": {"observation": torch.randn(*shape, OBS, generator=g), "reward": torch.randn(*shape, 1, generator=g),
                 "done": end, "terminated": term},
    }, list(shape))


def n_step_by_hand(td, w, b, bootstrap, beta=1.0):
    """The n-step targets, a loop over windows and heads: sum_{k<m} gamma^k r_k + gamma^m live V'(x_m)."""
    B, n = td.shape
    r, x1 = td["next", "reward"][..., 0], td["next", "observation"]
    done, term, comp = td["next", "done"][..., 0], td["next", "terminated"][..., 0], td["mixture_component"]
    heads = 2 if bootstrap == "module" else 1
    y = torch.zeros(B, heads)
    for row in range(B):
        for i in range(heads):
            m = 1
            while m < n and not done[row, m - 1] and (bootstrap != "module" or comp[row, m] == i):
                m += 1
            ret = sum(GAMMA ** k * r[row, k] for k in range(m))
            v = by_hand_scores(w, b, x1[row, m - 1:m], w.shape[0])[0]  # [2]: every module at x_m
            if bootstrap == "module":
                after = v[i]
            else:
                alpha = torch.softmax(beta * v, -1)
                after = (alpha * v).sum()
            y[row, i] = ret + GAMMA ** m * (0.0 if term[row, m - 1] else 1.0) * after
    return y


@pytest.mark.parametrize("bootstrap", ["module", "mixture"])
def test_n_step_target_follows_the_module_that_acted_by_hand(bootstrap):
    # window 0: module 0 acts throughout; 1: module 1 from step 2; 2: the episode is cut (done, not terminated)
    # after step 1; 3: it terminates after step 2; 4: module 1 then module 0 alternating
    comps = [[0, 0, 0, 0], [0, 0, 1, 1], [1, 1, 1, 1], [0, 0, 0, 1], [1, 0, 1, 0]]
    loss, w, b = arbiter(bootstrap, beta=0.7, n_steps=4)
    td = windows(comps, done=[(2, 1)], terminated=[(3, 2)])
    y = loss.target_value(td)
    torch.testing.assert_close(y, n_step_by_hand(td, w, b, bootstrap, beta=0.7), atol=1e-5, rtol=1e-5)
    if bootstrap == "module":  # head 0 of window 0 is the 4-step return, head 1 the TD(0) target
        r = td["next", "reward"][0, :, 0]
        v4 = by_hand_scores(w, b, td["next", "observation"][0, 3:], 2)[0, 0]
        torch.testing.assert_close(y[0, 0], sum(GAMMA ** k * r[k] for k in range(4)) + GAMMA ** 4 * v4)
    out = loss(td)  # Q fitted at each window's first step
    q = linear(w, b, td["observation"][:, 0], td["action"][:, 0])
    torch.testing.assert_close(out["loss_arbiter"], ((q - y) ** 2).mean(), atol=1e-5, rtol=1e-5)
    assert set(td.keys(True)) == set(windows(comps).keys(True))  # nothing written into the batch


def test_n_step_head_is_td0_when_its_module_did_not_act_next():
    """Head 0 of a window where module 1 acts at step 1 gets the TD(0) target of step 0; head 1 the 2-step one."""
    loss, w, b = arbiter("module", n_steps=3)
    td = windows([[0, 1, 0]], n=3)
    td0, _, _ = arbiter("module")
    y, first = loss.target_value(td), td0.target_value(td[:, 0])
    torch.testing.assert_close(y[:, 0], first[:, 0])
    r, x1 = td["next", "reward"][0, :, 0], td["next", "observation"][0]
    two = r[0] + GAMMA * r[1] + GAMMA ** 2 * by_hand_scores(w, b, x1[1:2], 2)[0, 1]
    torch.testing.assert_close(y[0, 1], two, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("n_steps", [1, 3])
def test_acted_only_fits_each_head_where_its_module_acted_by_hand(n_steps):
    loss, w, b = arbiter("module", n_steps=n_steps, acted_only=True)
    comps = [[0, 0, 1], [1, 1, 1], [1, 0, 0], [0, 1, 1]]
    td = windows(comps, n=3) if n_steps > 1 else windows(comps, n=3)[:, 0]
    y = loss.target_value(td)
    first = td[:, 0] if n_steps > 1 else td
    q = linear(w, b, first["observation"], first["action"])  # [4, 2]
    acted = torch.tensor([c[0] for c in comps])
    by_hand = sum(((q[i, a] - y[i, a]) ** 2) for i, a in enumerate(acted.tolist())) / 4
    torch.testing.assert_close(loss(td)["loss_arbiter"], by_hand, atol=1e-5, rtol=1e-5)
    # a head whose module acted nowhere in the batch gets no gradient
    none = windows([[1, 1, 1]] * 2, n=3)
    none = none if n_steps > 1 else none[:, 0]
    loss.zero_grad()
    loss(none)["loss_arbiter"].backward()
    grad = next(p.grad for name, p in loss.named_parameters() if name.endswith("weight"))
    assert grad[0].abs().sum() == 0 and grad[1].abs().sum() > 0


def test_twin_nets_take_the_minimum():
    loss, w, b = arbiter("module", num_qvalue_nets=2)
    with torch.no_grad():  # net 0 as LinearQ, net 1 shifted by +1 on output 0 and -1 on output 1
        for params in (loss.qvalue_network_params, loss.target_qvalue_network_params):
            for key, value in params.items(True, True):
                key = key if isinstance(key, tuple) else (key,)
                new = torch.stack([w, w]) if key[-1] == "weight" else torch.stack([b, b + torch.tensor([1.0, -1.0])])
                value.data.copy_(new)
    td = batch()
    x = td["observation"]
    v0, v1 = by_hand_scores(w, b, x, 2), by_hand_scores(w, b + torch.tensor([1.0, -1.0]), x, 2)
    torch.testing.assert_close(loss.module_values(td), torch.minimum(v0, v1), atol=1e-5, rtol=1e-5)
    # the target's minimum too, and each net's own error in the loss
    x1, r = td["next", "observation"], td["next", "reward"]
    y = r + GAMMA * torch.minimum(by_hand_scores(w, b, x1, 2), by_hand_scores(w, b + torch.tensor([1.0, -1.0]), x1, 2))
    torch.testing.assert_close(loss.target_value(td), y, atol=1e-5, rtol=1e-5)
    q0, q1 = linear(w, b, x, td["action"]), linear(w, b + torch.tensor([1.0, -1.0]), x, td["action"])
    torch.testing.assert_close(loss(td)["loss_arbiter"], (((q0 - y) ** 2).mean() + ((q1 - y) ** 2).mean()) / 2,
                               atol=1e-5, rtol=1e-5)


def test_samples_average_q_over_fixed_draws():
    loss, w, b = arbiter("mixture", samples=3)
    td = batch()
    x = td["observation"]
    eps = loss.noise  # [3, ACT], fixed at construction
    assert eps.shape == (3, ACT)
    expected = []
    for a in A:
        loc = torch.atanh(a)
        draws = [linear(w, b, x, torch.tanh(loc + 0.3 * e).expand(len(x), ACT))[:, 0] for e in eps]
        expected.append(torch.stack(draws).mean(0))
    torch.testing.assert_close(loss.module_values(td), torch.stack(expected, -1), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(loss.module_values(td), loss.module_values(td))  # a function of the state


def test_gap_scale_divides_by_the_running_mean_gap():
    loss, w, b = arbiter("module", scale="gap", gap_decay=0.5)
    td = batch()
    assert torch.equal(loss.normalize(torch.tensor([[1.0, 3.0]])), torch.tensor([[-1.0, 1.0]]))  # not yet seen: the gaps
    v = by_hand_scores(w, b, td["observation"], 2)
    first = (v - v.mean(-1, keepdim=True)).abs().mean()
    loss(td)
    torch.testing.assert_close(loss.gap, first)
    torch.testing.assert_close(loss.mixing_values(td), (v - v.mean(-1, keepdim=True)) / first)
    loss(td)  # the same scores again: 0.5 * first + 0.5 * first
    torch.testing.assert_close(loss.gap, first)
    with torch.no_grad():
        loss.gap.fill_(2 * first)
    loss(td)
    torch.testing.assert_close(loss.gap, 1.5 * first)


def test_bad_inputs_are_named():
    q = ActionValueCritic(LinearQ(1))
    actors = [constant(a) for a in A]
    with pytest.raises(ValueError, match=r"bootstrap 'bogus'.*\['mixture', 'max', 'module'\]"):
        ArbiterLoss(q, actors, bootstrap="bogus")
    with pytest.raises(ValueError, match=r"scale 'loud'.*\['none', 'gap'\]"):
        ArbiterLoss(q, actors, bootstrap="max", scale="loud")
    with pytest.raises(ValueError, match=r"bootstrap='module' needs a Q network with 2 output.*got 1"):
        ArbiterLoss(q, actors, bootstrap="module")
    with pytest.raises(ValueError, match="samples must be an integer >= 0, got -1"):
        ArbiterLoss(q, actors, bootstrap="max", samples=-1)
    with pytest.raises(ValueError, match=r"gap_decay must be in \[0, 1\), got 1.0"):
        ArbiterLoss(q, actors, bootstrap="max", gap_decay=1.0)
    with pytest.raises(ValueError, match="n_steps must be an integer >= 1, got 0"):
        ArbiterLoss(q, actors, bootstrap="max", n_steps=0)
    with pytest.raises(ValueError, match="n_steps > 1 .* bootstrap='max'"):
        ArbiterLoss(q, actors, bootstrap="max", n_steps=3)
    with pytest.raises(ValueError, match="acted_only .* needs bootstrap='module'.*got bootstrap='max'"):
        ArbiterLoss(q, actors, bootstrap="max", acted_only=True)
    windowed, _, _ = arbiter("module", n_steps=3)
    with pytest.raises(ValueError, match=r"windows of shape \[B, 3\].*got a batch of shape \[5\]"):
        windowed(batch())
    with pytest.raises(TypeError, match="module 'linear'.*dist_params"):
        ArbiterLoss(q, [actors[0], nn.Linear(2, 2)], bootstrap="max", names=["cpg", "linear"])
    loss = ArbiterLoss(q, actors, bootstrap="max")
    with pytest.raises(RuntimeError, match="make_value_estimator"):
        loss(batch())
    with pytest.raises(ValueError, match="gamma must be in"):
        loss.make_value_estimator(gamma=1.5)
    with pytest.raises(ValueError, match=r"Unknown mixing_source 'theirs'; valid: \['own', 'arbiter'\]"):
        CRAIL.build(["sac-nn"], OBS, SPEC, mixing_source="theirs")
    with pytest.raises(ValueError, match=r"Unknown arbiter options \['tau'\]"):
        CRAIL.build(["sac-nn"], OBS, SPEC, mixing_source="arbiter", arbiter_kwargs={"tau": 0.1})


def test_crail_scores_learning_and_fixed_modules_with_one_critic():
    """A fixed controller is scored like a learning module, by the arbiter's own head; its own V is ignored."""
    zero = FixedPolicy(lambda x: torch.zeros(*x.shape[:-1], ACT), SPEC)
    crail = CRAIL.build(["sac-nn", "dpg-rbf"], OBS, SPEC, fixed={"zero": zero}, mixing_source="arbiter",
                        arbiter_kwargs={"preset": "BASE"})
    arbiter = crail.arbiter.loss
    assert len(arbiter.actors) == 3 and arbiter.names[-1] == "zero", arbiter.names
    states = TensorDict({"observation": torch.randn(6, OBS)}, [6])
    values = arbiter.module_values(states)
    assert values.shape == (6, 3)
    # the zero controller's score is the arbiter's Q at u = 0, output 2
    q = arbiter.qvalue_network_params
    with q.to_module(arbiter.qvalue_network):
        direct = arbiter.qvalue_network.module(states["observation"], torch.zeros(6, ACT))[:, 2]
    torch.testing.assert_close(values[:, 2], direct)
    weights = crail.mixture.log_weights(states).exp()
    torch.testing.assert_close(weights, torch.softmax(crail.mixture.beta * values, -1))
    # Eq. 2's values come from the arbiter; the modules' own V_i (diagnostics) are another quantity
    assert not torch.allclose(crail.mixture.mixing_values(states), crail.mixture.state_values(states))


def test_cpg_outranks_zero_action_on_halfcheetah_despite_its_own_value():
    """The shipped CPG against the zero action on HalfCheetah-v5: their own V_i put the zero action 1000 above
    (it would take all the weight under the paper's Eq. 2); the arbiter, trained 2,000 updates on 2,000 frames
    the mixture collected, gives the CPG, whose true return is far higher, more than 0.9 of the weight
    (measured: 0.966; bootstrap="mixture" reaches 0.82 on the same data, its gaps being one step's advantages)."""
    torch.manual_seed(0)
    cpg = halfcheetah_cpg()
    zero = FixedPolicy(lambda x: torch.zeros(*x.shape[:-1], 6), Bounded(-1.0, 1.0, (6,)))

    def own_value(c):
        net = nn.Linear(17, 1)
        nn.init.zeros_(net.weight)
        nn.init.constant_(net.bias, c)
        return StateValueCritic(net)

    beta = 2.0
    q = make_critic(ApproximatorSpec("mlp", (64, 64)), "Q", 17, 6, outputs=2)
    arbiter = ArbiterLoss(q, [cpg, zero], bootstrap="module", scale="gap", names=["cpg", "zero"])
    arbiter.make_value_estimator(gamma=0.99)
    own = MixtureActor([cpg, zero], [own_value(0.0), own_value(1000.0)], beta=beta, mode="episodic")
    mixture = MixtureActor([cpg, zero], [own_value(0.0), own_value(1000.0)], beta=beta, mode="episodic",
                           names=["cpg", "zero"], scorer=arbiter)
    env = make_env("halfcheetah", "gymnasium", seed=0, max_episode_steps=100, transform=mixture.make_tensordict_primer())
    optim, target = torch.optim.Adam(arbiter.parameters(), lr=1e-3), SoftUpdate(arbiter, tau=0.005)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(10_000), batch_size=256)
    # true returns, each controller alone for one 100-step episode
    returns = {name: env.rollout(100, policy)["next", "reward"].sum().item() for name, policy in (("cpg", cpg), ("zero", zero))}
    assert returns["cpg"] > returns["zero"] + 100, returns
    for data in Collector(env, mixture, frames_per_batch=250, total_frames=2000):
        buffer.extend(data.reshape(-1))
        for _ in range(250):
            loss = arbiter(buffer.sample())["loss_arbiter"]
            optim.zero_grad()
            loss.backward()
            optim.step()
            target.step()
    states = buffer[:]
    own_weights = own.log_weights(states).exp().mean(0)
    assert own_weights[1] > 0.99  # Eq. 2 with the own values: the zero action
    weights = mixture.log_weights(states).exp().mean(0)
    assert weights[0] > 0.9, weights
    assert math.isclose(weights.sum().item(), 1.0, rel_tol=1e-5)
