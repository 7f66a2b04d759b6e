"""ISReinforceLoss's weightings: per-decision importance sampling checked by hand, bootstrapping,
masking, and the real six-module CRAIL mixture."""
import copy
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType

from crail_torchrl.envs import make_env
from crail_torchrl.learner import CRAIL, make_replay_buffers, sample_sequences
from crail_torchrl.modules import StateValueCritic, StochasticActor
from crail_torchrl.objectives import ISReinforceLoss
from crail_torchrl.objectives.is_reinforce import WEIGHTINGS

# under pytest-xdist (make test) this file's tests share one worker, which builds the module's fixture once
pytestmark = pytest.mark.xdist_group("is_reinforce")

# ---------------------------------------------------------------- a tiny batch with one-hot states
# B = 2 sequences of T = 3 steps; state j = 3k + t is the one-hot e_j of R^8, and e_{6+k} is the
# next state after the last step of sequence k. pi(u|e_j) = tanh(N(loc_j, s^2)) and V(e_j) = c_j,
# so the gradient with respect to loc_j or c_j isolates the term of step (k, t).
B, T, S = 2, 3, 8
GAMMA = 0.9
LOC = [0.3, -0.2, 0.5, 0.1, 0.4, -0.6, 0.0, 0.0]
LOG_STD = -0.2
C = [0.4, -0.3, 0.7, 0.2, -0.5, 0.1, 1.5, -2.0]
U = [[0.2, -0.5, 0.4], [-0.1, 0.6, 0.3]]
LOG_MU = [[-0.5, 0.9, -0.7], [0.3, -0.2, 1.1]]
R = [[1.0, -1.0, 2.0], [0.5, 0.5, -0.5]]


def _actor():
    net = nn.Linear(S, 1, bias=False)
    with torch.no_grad():
        net.weight.copy_(torch.tensor([LOC]))
    return StochasticActor(net, Bounded(-1.0, 1.0, (1,)), init_log_std=LOG_STD)


def _critic():
    net = nn.Linear(S, 1, bias=False)
    with torch.no_grad():
        net.weight.copy_(torch.tensor([C]))
    return StateValueCritic(net)


def _batch(done=None, terminated=None, reward=R, log_mu=LOG_MU, action=U):
    eye = torch.eye(S)
    nxt = [[3 * k + t + 1 if t < T - 1 else 6 + k for t in range(T)] for k in range(B)]
    td = TensorDict(
        {
            "observation": eye[torch.arange(B * T)].reshape(B, T, S),
            "action": torch.tensor(action).reshape(B, T, 1),
            "action_log_prob": torch.tensor(log_mu),
            ("next", "observation"): eye[torch.tensor(nxt)],
            ("next", "reward"): torch.tensor(reward).reshape(B, T, 1),
            ("next", "done"): torch.zeros(B, T, 1, dtype=torch.bool) if done is None else torch.tensor(done).reshape(B, T, 1),
        },
        [B, T],
    )
    if terminated is not None:
        td["next", "terminated"] = torch.tensor(terminated).reshape(B, T, 1)
    return td


def _log_pi(j, u):
    s = math.exp(LOG_STD)
    z = math.atanh(u)
    return -0.5 * ((z - LOC[j]) / s) ** 2 - math.log(s) - 0.5 * math.log(2 * math.pi) - math.log(1 - u * u)


def _dlog_pi_dloc(j, u):
    return (math.atanh(u) - LOC[j]) / math.exp(LOG_STD) ** 2


def _hand_weights(log_ratio, self_normalized):
    """w(rho) of a list of K log-ratios."""
    rho = [math.exp(x) for x in log_ratio]
    return [len(rho) * r / sum(rho) for r in rho] if self_normalized else rho


def _per_step_grads(loss, data):
    """The loss's outputs, d loss_actor / d loc_j and d loss_value / d c_j, as [B, T] arrays (and the tail c's)."""
    out = loss(data)
    actor_w = loss.actor_network_params.flatten_keys()["module.0.module.net.weight"]
    value_w = loss.value_network_params.flatten_keys()["module.weight"]
    g_actor, = torch.autograd.grad(out["loss_actor"], actor_w)
    g_value, = torch.autograd.grad(out["loss_value"], value_w)
    g_actor, g_value = g_actor.reshape(-1).numpy(), g_value.reshape(-1).numpy()
    return out, g_actor[:6].reshape(B, T), g_value[:6].reshape(B, T), g_value[6:]


@pytest.mark.parametrize("baseline", ["mean", "value", "none"])
@pytest.mark.parametrize("weighting", ["per_decision_self_normalized", "per_decision_multiple"])
def test_per_decision_loss_and_value_targets_by_hand(weighting, baseline):
    loss = ISReinforceLoss(_actor(), _critic(), gamma=GAMMA, weighting=weighting, baseline=baseline)
    assert loss.bootstrap  # on by default for the per-decision weightings
    out, g_actor, g_value, g_tail = _per_step_grads(loss, _batch())

    sn = weighting.endswith("self_normalized")
    log_pi = [[_log_pi(3 * k + t, U[k][t]) for t in range(T)] for k in range(B)]
    log_rho = [[log_pi[k][t] - LOG_MU[k][t] for t in range(T)] for k in range(B)]

    def span(t, t2):  # w(rho_{t:t2}) for both sequences
        return _hand_weights([sum(log_rho[k][t:t2 + 1]) for k in range(B)], sn)

    w0 = [span(0, t) for t in range(T)]  # w0[t][k] = w(rho_{0:t}^k)
    if baseline == "mean":
        b = [sum(w0[t][k] * R[k][t] for k in range(B)) / sum(w0[t]) for t in range(T)]
    else:
        b = [0.0] * T
    adv = np.zeros((B, T))
    for k in range(B):
        for t in range(T):
            adv[k, t] = sum(GAMMA**t2 * w0[t2][k] * (R[k][t2] - b[t2]) for t2 in range(t, T))
            if baseline == "value":
                adv[k, t] -= GAMMA**t * w0[t][k] * C[3 * k + t]
    expected_actor = -sum(log_pi[k][t] * adv[k, t] for k in range(B) for t in range(T)) / B
    assert out["loss_actor"].item() == pytest.approx(expected_actor, rel=1e-4, abs=1e-6)
    expected_g = [[-adv[k, t] * _dlog_pi_dloc(3 * k + t, U[k][t]) / B for t in range(T)] for k in range(B)]
    np.testing.assert_allclose(g_actor, expected_g, rtol=1e-4, atol=1e-6)

    # Eq. 7 per decision, with the tail gamma^{T-t} w(rho_{t:T-1}) V(x_T^k), V(x_T^k) = C[6 + k]
    Y = np.zeros((B, T))
    for k in range(B):
        for t in range(T):
            Y[k, t] = sum(GAMMA ** (t2 - t) * span(t, t2)[k] * R[k][t2] for t2 in range(t, T))
            Y[k, t] += GAMMA ** (T - t) * span(t, T - 1)[k] * C[6 + k]
    V = np.array(C[:6]).reshape(B, T)
    assert out["loss_value"].item() == pytest.approx(0.5 * ((V - Y) ** 2).mean(), rel=1e-4)
    np.testing.assert_allclose(g_value, (V - Y) / (B * T), rtol=1e-4, atol=1e-6)
    np.testing.assert_array_equal(g_tail, 0.0)  # the bootstrap value is detached

    # diagnostics
    def ess(w):
        return sum(w) ** 2 / sum(x * x for x in w) / len(w)

    assert out["rho_ess"].item() == pytest.approx(ess(w0[T - 1]), rel=1e-4)
    assert out["rho_ess_per_decision"].item() == pytest.approx(sum(ess(w) for w in w0) / T, rel=1e-4)
    assert out["rho_zero_frac"].item() == 0.0
    assert out["log_rho_mean"].item() == pytest.approx(sum(map(sum, log_rho)) / B, rel=1e-4)


def test_self_normalized_per_decision_weights_are_finite_with_mean_one_at_every_step():
    loss = ISReinforceLoss(_actor(), _critic())
    g = torch.Generator().manual_seed(0)
    log_ratio = -400.0 + torch.randn(5, 50, generator=g)  # rho_{0:t} ~ e^{-400 (t + 1)}
    w = loss.importance_weights(log_ratio)
    assert w.shape == (5, 50) and torch.isfinite(w).all()
    torch.testing.assert_close(w.mean(0), torch.ones(50))
    # the product itself is exactly 0 in float32: the paper's weights carry nothing
    plain = ISReinforceLoss(_actor(), _critic(), weighting="multiple")
    assert plain.importance_weights(log_ratio).eq(0).all()
    # the same through the loss: pi_bar(u|x) e^400 times pi_i(u|x) at every step
    data = _batch()
    data["action_log_prob"] = data["action_log_prob"] + 400.0
    out = loss(data)
    assert all(torch.isfinite(v).all() for v in out.values())
    assert out["rho_zero_frac"].item() == 0.0
    assert plain(data)["rho_zero_frac"].item() == 1.0


@pytest.mark.parametrize("weighting", WEIGHTINGS)
def test_steps_after_done_are_masked(weighting):
    loss = ISReinforceLoss(_actor(), _critic(), gamma=GAMMA, weighting=weighting)
    done = [[False, True, False], [False, False, False]]
    a = loss(_batch(done=done, terminated=done))
    changed = _batch(done=done, terminated=done, reward=[[1.0, -1.0, -50.0], R[1]], log_mu=[[-0.5, 0.9, 30.0], LOG_MU[1]],
                     action=[[0.2, -0.5, -0.9], U[1]])
    b = loss(changed)
    assert {"rho_ess", "rho_ess_per_decision", "rho_zero_frac"} <= set(a.keys()) <= set(loss.out_keys)
    for k in a.keys():
        torch.testing.assert_close(a[k], b[k], msg=k)
    if loss.per_decision:  # per step, only the sequences not yet ended are weighted
        w = loss.importance_weights(torch.tensor([[0.3, -2.0, 7.0], [-0.1, 0.2, 0.4]]), _valid(done))
        assert w[0, 2] == 0
        if weighting.endswith("self_normalized"):
            torch.testing.assert_close(w.sum(0), torch.tensor([2.0, 2.0, 1.0]))


def _valid(done):
    d = torch.tensor(done)
    valid = torch.ones_like(d)
    valid[:, 1:] = (~d[:, :-1]).cumprod(-1).bool()
    return valid


def _targets(loss, data):
    """Y_t (Eq. 7) where the step is valid, read from d loss_value / d c_j = (c_j - Y_j) / n."""
    out = loss(data)
    n = _valid(data["next", "done"].reshape(B, T).tolist()).sum()
    value_w = loss.value_network_params.flatten_keys()["module.weight"]
    g, = torch.autograd.grad(out["loss_value"], value_w)
    return torch.tensor(C[:6]).reshape(B, T) - g.reshape(-1)[:6].reshape(B, T) * n


@pytest.mark.parametrize("weighting", ["per_decision_self_normalized", "multiple"])
def test_bootstrap_adds_the_discounted_tail_value_except_after_termination(weighting):
    on = ISReinforceLoss(_actor(), _critic(), gamma=GAMMA, weighting=weighting, bootstrap=True)
    off = ISReinforceLoss(_actor(), _critic(), gamma=GAMMA, weighting=weighting, bootstrap=False)
    log_pi = [[_log_pi(3 * k + t, U[k][t]) for t in range(T)] for k in range(B)]
    log_rho = [[log_pi[k][t] - LOG_MU[k][t] for t in range(T)] for k in range(B)]
    sn = weighting.endswith("self_normalized")

    # window cut at T: + gamma^{T-t} w(rho_{t:T-1}) V(x_T)
    data = _batch(terminated=[[False] * T] * B)
    extra = (_targets(on, data) - _targets(off, data)).numpy()
    expected = np.zeros((B, T))
    for t in range(T):
        w = _hand_weights([sum(log_rho[k][t:]) for k in range(B)], sn)
        for k in range(B):
            expected[k, t] = GAMMA ** (T - t) * w[k] * C[6 + k]
    np.testing.assert_allclose(extra, expected, rtol=1e-4, atol=1e-6)

    # sequence 0 truncated after step 1 (bootstrapped at x_2 = e_2), sequence 1 terminated at T: no tail
    done = [[False, True, False], [False, False, True]]
    data = _batch(done=done, terminated=[[False, False, False], [False, False, True]])
    extra = (_targets(on, data) - _targets(off, data)).numpy()
    expected = np.zeros((B, T))
    for t in range(2):
        if sn:  # the weight of sequence 0's last reward r_1, normalised with sequence 1 at (t, 1)
            w = _hand_weights([sum(log_rho[0][t:2]), sum(log_rho[1][t:2])], True)[0]
        else:  # w(rho_{t:1}), the ratio of the rest of sequence 0 (masked after its end)
            w = math.exp(sum(log_rho[0][t:2]))
        expected[0, t] = GAMMA ** (2 - t) * w * C[2]
    np.testing.assert_allclose(extra[0, :2], expected[0, :2], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(extra[1], 0.0, atol=1e-6)

    # without ("next", "terminated"), every done counts as a termination
    data = _batch(done=done)
    np.testing.assert_allclose((_targets(on, data) - _targets(off, data))[:, :2].numpy(), 0.0, atol=1e-6)


def test_bootstrap_needs_the_next_observation():
    data = _batch().exclude(("next", "observation"))
    with pytest.raises(KeyError, match=r"bootstrap=False"):
        ISReinforceLoss(_actor(), _critic())(data)
    ISReinforceLoss(_actor(), _critic(), bootstrap=False)(data)
    ISReinforceLoss(_actor(), _critic(), weighting="multiple")(data)  # the paper's Eq. 7: no tail


def test_the_paper_weighting_does_not_bootstrap_unless_asked():
    assert not ISReinforceLoss(_actor(), _critic(), weighting="multiple").bootstrap
    assert ISReinforceLoss(_actor(), _critic(), weighting="multiple", bootstrap=True).bootstrap
    assert not ISReinforceLoss(_actor(), _critic(), bootstrap=False).bootstrap


def test_the_input_batch_is_not_written_to():
    data = _batch()
    before = data.clone()
    ISReinforceLoss(_actor(), _critic())(data)
    assert set(data.keys(True, True)) == set(before.keys(True, True))
    for k in before.keys(True, True):
        torch.testing.assert_close(data[k], before[k])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"weighting": "per_decision"}, r"'per_decision'.*valid weightings: \['multiple', 'truncated', 'self_normalized', "
                                        r"'per_decision_multiple', 'per_decision_truncated', 'per_decision_self_normalized'\]"),
        ({"baseline": "learned"}, r"'learned'.*valid baselines: \['mean', 'value', 'none'\]"),
        ({"bootstrap": "yes"}, r"'yes'.*valid values: \[None, True, False\]"),
    ],
)
def test_bad_options_name_the_value_and_the_choices(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ISReinforceLoss(_actor(), _critic(), **kwargs)


# ---------------------------------------------------------------- the real six-module mixture
SEQ_LEN, K = 100, 2


@pytest.fixture(scope="module")
def real_batches():
    """Six-module CRAIL and CLIS learners on HalfCheetah-v5 after 300 frames and 2 updates, and a sequence batch."""
    out = {}
    for label, bc_coef in (("crail", 0.1), ("clis", 0.0)):
        torch.manual_seed(0)
        env = make_env("halfcheetah", "gymnasium", seed=0)
        crail = CRAIL.build(obs_dim=17, action_spec=env.full_action_spec["action"], bc_coef=bc_coef, beta=0.05,
                            seq_len=SEQ_LEN)
        transitions, sequences = make_replay_buffers(1000, 64, K, SEQ_LEN)
        collector = Collector(env, crail.mixture, frames_per_batch=150, total_frames=300,
                              exploration_type=ExplorationType.RANDOM)
        for data in collector:
            transitions.extend(data.reshape(-1))
        collector.shutdown()
        for _ in range(2):
            crail.update(transitions.sample(), sample_sequences(sequences))
        batch = crail.add_bc_targets(sample_sequences(sequences).reshape(K, SEQ_LEN), "sequences")
        out[label] = (crail, batch)
    return out


def _actor_grad_norm(loss, actor, batch):
    out = loss(batch)
    grads = torch.autograd.grad(out["loss_actor"], [p for p in actor.parameters() if p.requires_grad], allow_unused=True)
    return out, torch.sqrt(sum(g.pow(2).sum() for g in grads if g is not None))


@pytest.mark.parametrize("label", ["crail", "clis"])
def test_real_mixture_reinforce_modules_get_a_policy_gradient(real_batches, label):
    crail, batch = real_batches[label]
    for name in ("reinforce_nn", "reinforce_rbf"):
        module = crail.modules[name]
        assert module.loss.weighting == "per_decision_self_normalized"  # the default, through CRAIL.build
        out, norm = _actor_grad_norm(module.loss, module.actor, batch)
        assert torch.isfinite(norm) and norm > 0, name
        assert out["rho_zero_frac"] < 0.5, name
        assert all(torch.isfinite(v).all() for v in out.values()), name
        # the paper's product over T steps (log rho(h) of about -75 to -145 here): below e^-80 every weight is
        # at most 2e-35, the policy gradient vanishes; below e^-104 it is exactly 0 in float32
        paper = ISReinforceLoss(module.actor, module.value_network, weighting="multiple")
        out, norm = _actor_grad_norm(paper, module.actor, batch)
        if out["log_rho_max"] < -80:
            assert norm < 1e-20, name
        if out["log_rho_max"] < -104:
            assert out["rho_zero_frac"] == 1.0 and norm == 0, name


def test_real_mixture_value_gradient_of_each_value_loss(real_batches):
    # in the per-step mixture rho(h) of a window underflows: min(1, rho(h)) is ~0 for every window, so
    # "weighted" leaves REINFORCE's V where it is; "self_normalized" and Eq. 7 ("target") still fit it
    crail, batch = real_batches["crail"]
    for name in ("reinforce_nn", "reinforce_rbf"):
        module = crail.modules[name]
        norms = {}
        for value_loss in ("target", "weighted", "self_normalized"):
            loss = copy.deepcopy(module.loss)  # the learner's loss, BC term and all, with another value loss
            loss.value_loss = value_loss
            value_params = [p for p in loss.value_network_params.values(True, True) if p.requires_grad]
            out = loss(batch)
            grads = torch.autograd.grad(out["loss_value"], value_params, allow_unused=True)
            norms[value_loss] = float(torch.sqrt(sum(g.pow(2).sum() for g in grads if g is not None)))
        assert out["log_rho_max"] < -50, name  # every min(1, rho(h)) is below e^-50 = 2e-22
        assert norms["weighted"] < 1e-15 * norms["self_normalized"], (name, norms)
        assert norms["self_normalized"] > 1e-3 and norms["target"] > 1e-3, (name, norms)


@pytest.mark.parametrize("weighting", ["per_decision_self_normalized", "multiple"])
def test_weighted_value_loss_by_hand(weighting):
    # value_loss="weighted": 1/2 mean_{k,t} min(1, rho(h_k)) (V(x_t) - G_t)^2, G_t with the tail
    # gamma^{T-t} V(x_T); d/dc_j = min(1, rho(h_k)) (c_j - G_j) / n
    loss = ISReinforceLoss(_actor(), _critic(), gamma=GAMMA, weighting=weighting, value_loss="weighted", bootstrap=True)
    out, _, g_value, _ = _per_step_grads(loss, _batch(terminated=[[False] * T] * B))
    log_pi = [[_log_pi(3 * k + t, U[k][t]) for t in range(T)] for k in range(B)]
    expected = np.zeros((B, T))
    for k in range(B):
        for t in range(T):
            c = min(1.0, math.exp(sum(log_pi[k][u] - LOG_MU[k][u] for u in range(T))))
            g = sum(GAMMA ** (u - t) * R[k][u] for u in range(t, T)) + GAMMA ** (T - t) * C[6 + k]
            expected[k, t] = c * (C[3 * k + t] - g) / (B * T)
    np.testing.assert_allclose(g_value, expected, rtol=1e-4, atol=1e-7)
    # a batch whose ratios all underflow leaves V where it is (Eq. 7's target would pull it to 0)
    far = _batch(log_mu=[[200.0] * T] * B, terminated=[[False] * T] * B)
    _, _, g_far, _ = _per_step_grads(loss, far)
    assert np.abs(g_far).max() == 0.0
    _, _, g_eq7, _ = _per_step_grads(ISReinforceLoss(_actor(), _critic(), gamma=GAMMA, weighting="multiple"), far)
    np.testing.assert_allclose(g_eq7, np.array(C[:6]).reshape(B, T) / (B * T), rtol=1e-5)


def test_self_normalized_value_loss_by_hand():
    # value_loss="self_normalized": 1/2 mean_{k,t} c_k (V(x_t) - G_t)^2 with c_k = B rho(h_k) / sum_j rho(h_j),
    # G_t with the tail gamma^{T-t} V(x_T); d/dc_j = c_k (c_j - G_j) / n
    loss = ISReinforceLoss(_actor(), _critic(), gamma=GAMMA, value_loss="self_normalized", bootstrap=True)
    for log_mu in (LOG_MU, [[200.0] * T] * B):  # the second: every rho(h) ~ e^-600, exactly 0 in float32
        out, _, g_value, _ = _per_step_grads(loss, _batch(log_mu=log_mu, terminated=[[False] * T] * B))
        log_pi = [[_log_pi(3 * k + t, U[k][t]) for t in range(T)] for k in range(B)]
        log_rho = [sum(log_pi[k][u] - log_mu[k][u] for u in range(T)) for k in range(B)]
        top = max(log_rho)
        c = [B * math.exp(lr - top) / sum(math.exp(x - top) for x in log_rho) for lr in log_rho]
        expected = np.zeros((B, T))
        for k in range(B):
            for t in range(T):
                g = sum(GAMMA ** (u - t) * R[k][u] for u in range(t, T)) + GAMMA ** (T - t) * C[6 + k]
                expected[k, t] = c[k] * (C[3 * k + t] - g) / (B * T)
        np.testing.assert_allclose(g_value, expected, rtol=1e-4, atol=1e-7)
        assert np.abs(g_value).max() > 1e-3  # it moves V where "weighted" (min(1, rho) = 0) leaves it


def test_unknown_value_loss_names_the_choices():
    with pytest.raises(ValueError, match=r"Unknown value_loss 'mc'; valid value losses: \['target', 'weighted', 'self_normalized'\]"):
        ISReinforceLoss(_actor(), _critic(), value_loss="mc")
