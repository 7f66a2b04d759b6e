"""The three CRAIL losses, checked against torchrl and against hand computations."""
import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Bounded
from torchrl.objectives import DDPGLoss, SACLoss

from crail_torchrl.modules import StochasticActor, make_actor, make_critic
from crail_torchrl.modules.densities import squashed_normal_log_prob, squashed_normal_sample
from crail_torchrl.objectives import DDPGBCLoss, ISReinforceLoss, SACBCLoss, add_bc_targets

OBS, ACT, N = 5, 3, 32
SPEC = Bounded(-1.0, 1.0, (ACT,))


def transitions(n=N, obs=OBS, spec=SPEC, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(n, obs, generator=g),
            "action": torch.rand(n, spec.shape[-1], generator=g) * 2 - 1,
            ("next", "observation"): torch.randn(n, obs, generator=g),
            ("next", "reward"): torch.randn(n, 1, generator=g),
            ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
        },
        [n],
    )


def _loss_terms_and_grads(loss, data, seed=1):
    torch.manual_seed(seed)
    out = loss(data.clone())
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    params = [p for p in loss.parameters() if p.requires_grad]
    grads = torch.autograd.grad(total, params, allow_unused=True)
    terms = {k: v.detach() for k, v in out.items() if k.startswith("loss_") and k != "loss_bc"}
    return terms, grads, out


def _assert_same(t_ours, g_ours, t_ref, g_ref):
    """Equal to float32 rounding: our losses compute the same math in their own order."""
    assert t_ours.keys() == t_ref.keys()
    for k in t_ref:
        torch.testing.assert_close(t_ours[k], t_ref[k], rtol=1e-5, atol=1e-6)
    assert len(g_ours) == len(g_ref)
    for a, b in zip(g_ours, g_ref):
        if a is None or b is None:
            assert a is None and b is None
        else:
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6 * max(1.0, b.abs().max().item()))


@pytest.mark.parametrize("version", ["v1", "v2"])
@pytest.mark.parametrize("preset", ["NN", "RBF"])
@pytest.mark.parametrize("num_q", [1, 2])
def test_sac_bc0_equals_torchrl_sac(version, preset, num_q):
    actor = make_actor(preset, "stochastic", OBS, SPEC)
    q = make_critic(preset, "Q", OBS, ACT)
    v = make_critic(preset, "V", OBS) if version == "v1" else None
    data = transitions()
    torch.manual_seed(5)
    ours = SACBCLoss(actor, q, v, bc_coef=0.0, num_qvalue_nets=num_q)
    torch.manual_seed(5)
    ref = SACLoss(actor, q, v, num_qvalue_nets=num_q)
    t_ours, g_ours, out = _loss_terms_and_grads(ours, data)
    t_ref, g_ref, _ = _loss_terms_and_grads(ref, data)
    _assert_same(t_ours, g_ours, t_ref, g_ref)
    assert out["loss_bc"].item() == 0.0


@pytest.mark.filterwarnings("ignore")
def test_sac_with_two_q_networks_compiles_whole():
    """``torch.compile`` of the whole loss (as torchrl's compiled recipes do) traces the
    vmap over the stacked Q networks, and gives the eager loss and gradients."""
    import torch._inductor.config as inductor_config

    torch.manual_seed(0)
    obs, spec = 17, Bounded(-1.0, 1.0, (6,))  # HalfCheetah's sizes
    loss = SACBCLoss(make_actor("RBF", "stochastic", obs, spec), make_critic("RBF", "Q", obs, 6), num_qvalue_nets=2)
    compiled = torch.compile(loss)
    data = transitions(obs=obs, spec=spec)
    t_eager, g_eager, _ = _loss_terms_and_grads(loss, data)
    with inductor_config.patch(fallback_random=True):  # the same random numbers as eager
        torch.manual_seed(1)
        out = compiled(data.clone())
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    g_comp = torch.autograd.grad(total, [p for p in loss.parameters() if p.requires_grad], allow_unused=True)
    t_comp = {k: v.detach() for k, v in out.items() if k.startswith("loss_") and k != "loss_bc"}
    _assert_same(t_comp, g_comp, t_eager, g_eager)


def test_sac_bc0_equals_torchrl_sac_v2_state_dependent_std():
    from crail_torchrl.modules import StateDependentActor
    from crail_torchrl.networks import make_approximator

    actor = StateDependentActor(make_approximator("NN", "pi", OBS, 2 * ACT), SPEC)
    q = make_critic("NN", "Q", OBS, ACT)
    data = transitions()
    torch.manual_seed(5)
    ours = SACBCLoss(actor, q, bc_coef=0.0, loss_function="l2")
    torch.manual_seed(5)
    ref = SACLoss(actor, q, loss_function="l2")
    t_ours, g_ours, _ = _loss_terms_and_grads(ours, data)
    t_ref, g_ref, _ = _loss_terms_and_grads(ref, data)
    _assert_same(t_ours, g_ours, t_ref, g_ref)


def test_losses_never_write_into_their_batch():
    data = transitions()
    data["bc_action"] = torch.rand(N, ACT) * 1.8 - 0.9
    for loss in (
        SACBCLoss(make_actor("NN", "stochastic", OBS, SPEC), make_critic("NN", "Q", OBS, ACT),
                  make_critic("NN", "V", OBS), bc_coef=0.5),
        SACBCLoss(make_actor("NN", "stochastic", OBS, SPEC), make_critic("NN", "Q", OBS, ACT), bc_coef=0.5),
        DDPGBCLoss(make_actor("NN", "deterministic", OBS, SPEC), make_critic("NN", "Q", OBS, ACT), bc_coef=0.5),
    ):
        before = {k: v.clone() for k, v in data.items(True, True)}
        loss(data)
        assert set(data.keys(True, True)) == set(before), type(loss).__name__
        for k, v in before.items():
            assert torch.equal(data[k], v)


def test_ddpg_bc0_equals_torchrl_ddpg():
    actor = make_actor("NN", "deterministic", OBS, SPEC)
    q = make_critic("NN", "Q", OBS, ACT)
    data = transitions()
    ours, ref = DDPGBCLoss(actor, q, bc_coef=0.0), DDPGLoss(actor, q)
    t_ours, g_ours, _ = _loss_terms_and_grads(ours, data)
    t_ref, g_ref, _ = _loss_terms_and_grads(ref, data)
    _assert_same(t_ours, g_ours, t_ref, g_ref)


def _constant_gaussian_actor(loc, log_std):
    """A StochasticActor whose pre-tanh mean is ``loc`` at every state."""
    net = nn.Linear(OBS, ACT)
    with torch.no_grad():
        net.weight.zero_()
        net.bias.copy_(torch.as_tensor(loc))
    actor = StochasticActor(net, SPEC)
    with torch.no_grad():
        actor.module[0].module.log_std.copy_(torch.as_tensor(log_std))
    return actor


def _gaussian_kl(mu1, s1, mu2, s2):
    return (torch.log(s2 / s1) + (s1**2 + (mu1 - mu2) ** 2) / (2 * s2**2) - 0.5).sum()


def test_sampled_kl_matches_closed_form():
    # KL is invariant under the bijection tanh, so KL(tanh N1 || tanh N2) = KL(N1 || N2).
    mu1, ls1 = torch.tensor([0.3, -0.5, 0.0]), torch.tensor([-0.5, 0.0, -1.0])
    mu2, ls2 = torch.tensor([-0.2, 0.1, 0.4]), torch.tensor([0.1, -0.3, -0.7])
    behaviour = _constant_gaussian_actor(mu1, ls1)
    actor = _constant_gaussian_actor(mu2, ls2)
    loss = SACBCLoss(actor, make_critic("RBF", "Q", OBS, ACT), bc_coef=2.0)
    data = transitions(n=20000)
    out = loss(add_bc_targets(data, behaviour, keys=loss.tensor_keys))
    exact = _gaussian_kl(mu1, ls1.exp(), mu2, ls2.exp())
    # per-sample spread of log p1 - log p2, for a standard error of the estimate
    u = torch.tanh(mu1 + ls1.exp() * torch.randn(20000, ACT))
    from crail_torchrl.modules import squashed_normal_log_prob as lp

    diff = lp(mu1, ls1.exp(), u) - lp(mu2, ls2.exp(), u)
    se = diff.std() / math.sqrt(20000)
    assert abs(out["bc_kl"] - exact) < 4 * se, (out["bc_kl"], exact, se)
    assert abs(out["bc_kl"] - exact) / exact < 0.03
    torch.testing.assert_close(out["loss_bc"], 2.0 * out["bc_kl"])
    # the gradient w.r.t. pi_i's mean: d KL / d mu2 = (mu2 - mu1) / s2^2 (times bc_coef)
    loss.zero_grad()
    out["loss_bc"].backward()
    bias_grad = loss.actor_network_params["module", "0", "module", "net", "bias"].grad
    expected = 2.0 * (mu2 - mu1) / ls2.exp() ** 2
    torch.testing.assert_close(bias_grad, expected, atol=0.05 * expected.abs().max().item(), rtol=0.05)


def test_bc_targets_from_the_batch_and_set_keys():
    # an NN actor: its mean is not 0, so +-0.5 have different densities
    loss = DDPGBCLoss(make_actor("NN", "deterministic", OBS, SPEC), make_critic("RBF", "Q", OBS, ACT), bc_coef=1.0)
    data = transitions()
    data["bc_action"] = torch.full((N, ACT), 0.5)
    a = loss(data.clone())["loss_bc"]
    # renaming the key: the old key is ignored, the new one is read
    loss.set_keys(bc_action="demo_action", bc_log_prob="demo_log_prob")
    with pytest.raises(KeyError, match="demo_action"):
        loss(data.clone())
    data["demo_action"] = torch.full((N, ACT), -0.5)
    data["demo_log_prob"] = torch.zeros(N)
    out = loss(data.clone())
    assert not torch.allclose(out["loss_bc"], a)
    torch.testing.assert_close(out["bc_kl"], out["bc_cross_entropy"])  # log pi_bar = 0 here
    data["demo_action"] = torch.full((N, ACT), 0.5)
    torch.testing.assert_close(loss(data.clone())["bc_cross_entropy"], a)


def test_bc_mask_averages_the_kl_over_the_marked_states_only():
    """Eq. 16 on a subset: with ``bc_mask``, loss_bc = eta * mean over the marked states of
    log pi_bar(u|x) - log pi(u|x), log pi of the tanh-Gaussian written out by hand."""
    actor = make_actor("NN", "stochastic", OBS, SPEC)
    loss = SACBCLoss(actor, make_critic("NN", "Q", OBS, ACT), make_critic("NN", "V", OBS), num_qvalue_nets=1, bc_coef=0.5)
    data = transitions()
    g = torch.Generator().manual_seed(3)
    data["bc_action"] = torch.rand(N, ACT, generator=g) * 1.8 - 0.9
    data["bc_action_log_prob"] = torch.randn(N, generator=g)
    mask = torch.zeros(N, dtype=torch.bool)
    mask[[1, 4, 5, 20]] = True
    data["bc_mask"] = mask
    out = loss(data.clone())
    with torch.no_grad():
        loc, scale = actor.dist_params(data)
        u = data["bc_action"]
        z = torch.atanh(u)
        log_pi = (torch.distributions.Normal(loc, scale).log_prob(z) - torch.log1p(-u.pow(2))).sum(-1)
        kl = (data["bc_action_log_prob"] - log_pi)[mask].mean()
    torch.testing.assert_close(out["bc_kl"], kl, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(out["loss_bc"], 0.5 * kl, rtol=1e-4, atol=1e-5)
    # the states left out do not matter: other targets there give the same term
    data["bc_action"][~mask] = 0.0
    torch.testing.assert_close(loss(data.clone())["loss_bc"], out["loss_bc"])


def test_bc_gradient_reaches_only_the_actor():
    behaviour = make_actor("NN", "stochastic", OBS, SPEC)
    actor = make_actor("NN", "stochastic", OBS, SPEC)
    loss = SACBCLoss(actor, make_critic("NN", "Q", OBS, ACT), make_critic("NN", "V", OBS), bc_coef=1.0)
    out = loss(add_bc_targets(transitions(), behaviour, keys=loss.tensor_keys))
    assert not any(p.grad is not None for p in behaviour.parameters())  # the targets are constants
    out["loss_bc"].backward()
    for name, p in loss.named_parameters():
        has_grad = p.grad is not None and p.grad.abs().sum() > 0
        assert has_grad == name.startswith("actor_network_params"), name
    assert all(p.grad is None for p in behaviour.parameters())


def test_ddpg_state_value_is_q_of_pi():
    actor = make_actor("NN", "deterministic", OBS, SPEC)
    q = make_critic("NN", "Q", OBS, ACT)
    loss = DDPGBCLoss(actor, q)
    data = transitions()
    expected = q(actor(data.select("observation").clone()))["state_action_value"]
    torch.testing.assert_close(loss.state_value(data), expected)
    td = loss.state_value_network()(data.select("observation").clone())
    torch.testing.assert_close(td["state_value"], expected)


def test_sac_state_value_reads_the_trained_parameters():
    actor = make_actor("RBF", "stochastic", OBS, SPEC)
    v = make_critic("RBF", "V", OBS)
    loss = SACBCLoss(actor, make_critic("RBF", "Q", OBS, ACT), v)
    with torch.no_grad():
        for p in loss.value_network_params.values(True, True):
            p.fill_(0.7)
    torch.testing.assert_close(loss.state_value(transitions()), torch.full((N, 1), 0.7))
    # v2: E_{u~pi}[min_j Q_j(x, u) - alpha log pi(u|x)], here with two constant Q networks (1.0 and 2.0)
    loss2 = SACBCLoss(actor, make_critic("NN", "Q", OBS, ACT), num_qvalue_nets=2)
    with torch.no_grad():
        for p in loss2.qvalue_network_params.values(True, True):
            p.zero_()
            if p.shape == (2, 1):  # the output layer's bias of each Q network
                p.copy_(torch.tensor([[1.0], [2.0]]))
    data = transitions(n=4)
    torch.manual_seed(0)
    value = loss2.state_value(data, num_samples=4000)
    loc, scale = actor.dist_params(data)  # an independent Monte Carlo estimate of E[log pi(u|x)] at each state
    u = squashed_normal_sample(loc.expand(20000, *loc.shape), scale)
    log_pi = squashed_normal_log_prob(loc, scale, u)  # [20000, 4]
    expected = 1.0 - loss2.alpha * log_pi.mean(0)
    se = loss2.alpha * log_pi.std(0) * (1 / 4000 + 1 / 20000) ** 0.5
    assert ((value.squeeze(-1) - expected).abs() < 5 * se + 1e-4).all(), (value.squeeze(-1), expected, se)
    assert (value.squeeze(-1) - expected).abs().max() < 0.5 * (2.0 - 1.0)  # the min of the two, not the mean or max


@pytest.mark.parametrize("cls", ["sac", "ddpg", "reinforce"])
def test_negative_bc_coef_is_an_error(cls):
    with pytest.raises(ValueError, match=r"bc_coef must be a finite number >= 0, got -0.1"):
        _make(cls, bc_coef=-0.1)
    loss = _make(cls, bc_coef=0.5)
    with pytest.raises(ValueError, match="bc_coef"):
        loss.bc_coef = float("nan")
    assert loss.bc_coef == 0.5


def _make(cls, **kw):
    if cls == "sac":
        return SACBCLoss(make_actor("RBF", "stochastic", OBS, SPEC), make_critic("RBF", "Q", OBS, ACT), **kw)
    if cls == "ddpg":
        return DDPGBCLoss(make_actor("RBF", "deterministic", OBS, SPEC), make_critic("RBF", "Q", OBS, ACT), **kw)
    return ISReinforceLoss(make_actor("RBF", "stochastic", OBS, SPEC), make_critic("RBF", "V", OBS), **kw)


# ---------------------------------------------------------------- REINFORCE


def _linear_1d_actor(w, b, log_std):
    spec = Bounded(-1.0, 1.0, (1,))
    net = nn.Linear(1, 1)
    with torch.no_grad():
        net.weight.fill_(w)
        net.bias.fill_(b)
    actor = StochasticActor(net, spec, init_log_std=log_std)
    return actor


def _const_value(c):
    net = nn.Linear(1, 1)
    with torch.no_grad():
        net.weight.zero_()
        net.bias.fill_(c)
    return make_critic_from(net)


def make_critic_from(net):
    from crail_torchrl.modules import StateValueCritic

    return StateValueCritic(net)


def _sequences(x, u, log_mu, r, done=None):
    B, T = len(x), len(x[0])
    return TensorDict(
        {
            "observation": torch.tensor(x).reshape(B, T, 1),
            "action": torch.tensor(u).reshape(B, T, 1),
            "action_log_prob": torch.tensor(log_mu).reshape(B, T),
            ("next", "reward"): torch.tensor(r).reshape(B, T, 1),
            ("next", "done"): (torch.zeros(B, T, 1, dtype=torch.bool) if done is None else torch.tensor(done).reshape(B, T, 1)),
        },
        [B, T],
    )


def _hand_log_pi(w, b, s, x, u):
    z = math.atanh(u)
    loc = w * x + b
    return -0.5 * ((z - loc) / s) ** 2 - math.log(s) - 0.5 * math.log(2 * math.pi) - math.log(1 - u * u)


def _hand_grad_log_pi(w, b, s, x, u):
    """d log pi / d (w, b, log_std) for the 1-d tanh-Gaussian."""
    z, loc = math.atanh(u), w * x + b
    d_loc = (z - loc) / s**2
    return torch.tensor([d_loc * x, d_loc, ((z - loc) / s) ** 2 - 1])


@pytest.mark.parametrize("baseline", ["none", "mean"])
def test_reinforce_gradient_matches_eq3_by_hand(baseline):
    w, b, log_std, gamma = 0.8, -0.1, -0.3, 0.9
    s = math.exp(log_std)
    x = [[0.5, -1.0], [1.5, 0.2]]
    u = [[0.3, -0.6], [0.7, 0.1]]
    log_mu = [[-0.2, -0.9], [0.4, -0.1]]
    r = [[1.0, 2.0], [-0.5, 0.5]]
    loss = ISReinforceLoss(_linear_1d_actor(w, b, log_std), _const_value(0.0), gamma=gamma, baseline=baseline,
                           weighting="multiple")
    out = loss(_sequences(x, u, log_mu, r))
    params = loss.actor_network_params.flatten_keys()
    names = ["module.0.module.net.weight", "module.0.module.net.bias", "module.0.module.log_std"]
    grads = torch.autograd.grad(out["loss_actor"], [params[n] for n in names])
    ours = torch.stack([g.reshape(()) for g in grads])

    # Eq. 3 and Eq. 4 by hand
    R = [r[k][0] + gamma * r[k][1] for k in range(2)]
    rho = [math.exp(sum(_hand_log_pi(w, b, s, x[k][t], u[k][t]) - log_mu[k][t] for t in range(2))) for k in range(2)]
    base = sum(rk * Rk for rk, Rk in zip(rho, R)) / sum(rho) if baseline == "mean" else 0.0
    ascent = sum((R[k] - base) * rho[k] * sum(_hand_grad_log_pi(w, b, s, x[k][t], u[k][t]) for t in range(2)) for k in range(2)) / 2
    torch.testing.assert_close(ours, -ascent.float(), rtol=1e-4, atol=1e-5)
    log_rho = torch.tensor([math.log(p) for p in rho])
    torch.testing.assert_close(out["log_rho_mean"], log_rho.mean(), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("weighting", ["multiple", "truncated", "self_normalized"])
def test_eq7_value_targets_by_hand(weighting):
    w, b, log_std, gamma, C, V = 0.5, 0.2, 0.0, 0.8, 1.5, 0.3
    s = math.exp(log_std)
    x = [[0.1, -0.4, 0.9], [0.3, 0.3, -0.2]]
    u = [[0.2, -0.5, 0.4], [-0.1, 0.6, 0.0]]
    log_mu = [[-0.5, 0.1, -0.7], [-0.3, -0.2, 0.2]]
    r = [[1.0, -1.0, 2.0], [0.5, 0.5, 0.5]]
    loss = ISReinforceLoss(_linear_1d_actor(w, b, log_std), _const_value(V), gamma=gamma, weighting=weighting, truncation=C)
    out = loss(_sequences(x, u, log_mu, r))
    T = 3
    rho_tail = [[math.exp(sum(_hand_log_pi(w, b, s, x[k][t2], u[k][t2]) - log_mu[k][t2] for t2 in range(t, T)))
                 for t in range(T)] for k in range(2)]
    G = [[sum(gamma ** (t2 - t) * r[k][t2] for t2 in range(t, T)) for t in range(T)] for k in range(2)]
    if weighting == "truncated":
        rho_tail = [[min(p, C) for p in row] for row in rho_tail]
    if weighting == "self_normalized":
        rho_tail = [[rho_tail[k][t] * 2 / (rho_tail[0][t] + rho_tail[1][t]) for t in range(T)] for k in range(2)]
    Y = [[rho_tail[k][t] * G[k][t] for t in range(T)] for k in range(2)]
    expected = 0.5 * sum((V - Y[k][t]) ** 2 for k in range(2) for t in range(T)) / 6
    assert out["loss_value"].item() == pytest.approx(expected, rel=1e-4)


def test_reinforce_masks_steps_after_done():
    loss = ISReinforceLoss(_linear_1d_actor(0.5, 0.0, 0.0), _const_value(0.0), gamma=0.9, weighting="multiple")
    x, u, lm = [[0.1, 0.2, 0.3]], [[0.1, 0.2, 0.3]], [[0.0, 0.0, 0.0]]
    a = loss(_sequences(x, u, lm, [[1.0, 2.0, 3.0]], done=[[False, True, False]]))
    b = loss(_sequences(x, u, lm, [[1.0, 2.0, -50.0]], done=[[False, True, False]]))
    for k in ("loss_actor", "loss_value", "return_mean"):
        torch.testing.assert_close(a[k], b[k])
    assert a["return_mean"].item() == pytest.approx(1.0 + 0.9 * 2.0)


@pytest.mark.parametrize("weighting", ["multiple", "truncated", "self_normalized"])
@pytest.mark.parametrize("extreme", [-1e4, 1e4])
def test_ratio_finite_for_extreme_log_densities(weighting, extreme):
    actor = make_actor("NN", "stochastic", OBS, SPEC)
    loss = ISReinforceLoss(actor, make_critic("NN", "V", OBS), weighting=weighting, bc_coef=0.1)
    B, T = 4, 300
    data = TensorDict(
        {
            "observation": torch.randn(B, T, OBS),
            "action": torch.ones(B, T, ACT),  # at the bound
            "action_log_prob": torch.full((B, T), extreme),
            ("next", "reward"): torch.randn(B, T, 1),
            ("next", "done"): torch.zeros(B, T, 1, dtype=torch.bool),
        },
        [B, T],
    )
    out = loss(add_bc_targets(data, actor, keys=loss.tensor_keys))
    for k, v in out.items():
        assert torch.isfinite(v).all(), k
    total = out["loss_actor"] + out["loss_value"] + out["loss_bc"]
    total.backward()
    assert all(torch.isfinite(p.grad).all() for p in loss.parameters() if p.grad is not None)


def test_reinforce_set_keys_flow_through():
    loss = ISReinforceLoss(_linear_1d_actor(0.5, 0.0, 0.0), _const_value(0.0), weighting="multiple")
    data = _sequences([[0.1, 0.2]], [[0.1, 0.2]], [[0.0, 0.0]], [[1.0, 2.0]])
    ref = loss(data.clone())
    renamed = data.clone()
    renamed.rename_key_("action_log_prob", "mu_log_prob")
    renamed.rename_key_(("next", "reward"), ("next", "r"))
    renamed["action_log_prob"] = torch.full((1, 2), 5.0)  # a decoy under the old name
    loss.set_keys(behaviour_log_prob="mu_log_prob", reward="r")
    out = loss(renamed)
    for k in ("loss_actor", "loss_value", "log_rho_mean"):
        torch.testing.assert_close(out[k], ref[k])


def test_reinforce_input_errors():
    with pytest.raises(ValueError, match="valid weightings"):
        _make("reinforce", weighting="clipped")
    with pytest.raises(ValueError, match="valid baselines"):
        _make("reinforce", baseline="learned")
    with pytest.raises(ValueError, match=r"\[B, T\]"):
        _make("reinforce")(transitions())


def _seq_batch(B=4, T=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(B, T, OBS, generator=g),
            "action": torch.rand(B, T, ACT, generator=g) * 2 - 1,
            "action_log_prob": torch.randn(B, T, generator=g),
            ("next", "reward"): torch.randn(B, T, 1, generator=g),
            ("next", "done"): torch.zeros(B, T, 1, dtype=torch.bool),
        },
        [B, T],
    )


@pytest.mark.parametrize("cls", ["sac", "ddpg", "reinforce"])
@pytest.mark.parametrize("preset", ["NN", "RBF"])
def test_bc_gradient_shared_with_the_loss_equals_a_separate_policy_pass(cls, preset):
    """The losses reuse their own policy forward for the BC term; the gradient is
    that of bc_coef * -mean log pi(u_bc|x) computed with a separate actor pass."""
    kind = "deterministic" if cls == "ddpg" else "stochastic"
    actor = make_actor(preset, kind, OBS, SPEC)
    with torch.no_grad():  # RBF outputs start at 0: make the mean depend on x
        for p in actor.parameters():
            p.add_(0.3 * torch.randn_like(p))
    if cls == "sac":
        loss = SACBCLoss(actor, make_critic(preset, "Q", OBS, ACT), make_critic(preset, "V", OBS), bc_coef=0.7)
    elif cls == "ddpg":
        loss = DDPGBCLoss(actor, make_critic(preset, "Q", OBS, ACT), bc_coef=0.7)
    else:
        loss = ISReinforceLoss(actor, make_critic(preset, "V", OBS), bc_coef=0.7, weighting="multiple")
    data = transitions() if cls != "reinforce" else _seq_batch()
    data["bc_action"] = torch.rand(*data.shape, ACT, generator=torch.Generator().manual_seed(3)) * 1.8 - 0.9
    params = [p for p in loss.parameters() if p.requires_grad]

    def grads(bc_coef):
        loss.bc_coef = bc_coef
        torch.manual_seed(1)
        out = loss(data.clone())
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        return out, torch.autograd.grad(total, params, allow_unused=True)

    out, shared = grads(0.7)
    _, base = grads(0.0)
    with loss.actor_network_params.to_module(loss.actor_network):
        cross_entropy = -actor.log_density(data, data["bc_action"]).mean()
    bc = torch.autograd.grad(0.7 * cross_entropy, params, allow_unused=True)
    torch.testing.assert_close(out["bc_cross_entropy"], cross_entropy.detach())
    for g, g0, gbc in zip(shared, base, bc):
        expected = None if g0 is None and gbc is None else (0 if g0 is None else g0) + (0 if gbc is None else gbc)
        if expected is None:
            assert g is None
        else:
            torch.testing.assert_close(g, expected, rtol=1e-4, atol=1e-5 * max(1.0, expected.abs().max().item()))


@pytest.mark.parametrize("cls", ["sac", "ddpg", "reinforce"])
@pytest.mark.parametrize("preset", ["NN", "RBF"])
def test_state_value_shortcut_equals_the_loss_path(cls, preset):
    """state_value calls the caller's networks directly while they hold the loss's tensors;
    it must equal the loss's stateless copy under to_module, also after training steps."""
    import copy

    kind = "deterministic" if cls == "ddpg" else "stochastic"
    actor = make_actor(preset, kind, OBS, SPEC)
    if cls == "sac":
        loss = SACBCLoss(actor, make_critic(preset, "Q", OBS, ACT), make_critic(preset, "V", OBS))
    elif cls == "ddpg":
        loss = DDPGBCLoss(actor, make_critic(preset, "Q", OBS, ACT))
    else:
        loss = ISReinforceLoss(actor, make_critic(preset, "V", OBS))
    with torch.no_grad():  # as an optimiser would: in place
        for p in loss.parameters():
            p.add_(0.1 * torch.randn_like(p))
    td = transitions()

    def slow(loss):
        if cls == "ddpg":
            x = td.select("observation")
            with loss.actor_network_params.to_module(loss.actor_network):
                x = loss.actor_network(x)
            with loss.value_network_params.to_module(loss.value_network):
                return loss.value_network(x)["state_action_value"]
        with loss.value_network_params.to_module(loss.value_network):
            return loss.value_network(td.select("observation"))["state_value"]

    from crail_torchrl.objectives.state_value import shares_tensors

    # the online networks are bound to the loss's tensors and called directly
    assert shares_tensors(loss.bound("value_network"), loss.value_network_params)
    torch.testing.assert_close(loss.state_value(td), slow(loss))
    # a deep copy no longer shares the RBF buffers' storage: the loss's own path, same values
    twin = copy.deepcopy(loss)
    torch.testing.assert_close(twin.state_value(td), slow(twin))


@pytest.mark.parametrize("cls", ["sac", "ddpg"])
def test_online_networks_stay_bound_after_copy_and_dtype_change(cls):
    """The losses call their online networks directly; after a deepcopy or .double() they must
    still compute with the loss's own parameters (a copy's own, the new dtype)."""
    import copy

    from crail_torchrl.objectives.state_value import shares_tensors

    loss = _make(cls, bc_coef=0.0)
    data = transitions()
    torch.manual_seed(0)
    ref = loss(data)
    twin = copy.deepcopy(loss)
    with torch.no_grad():  # the copy is independent of the original
        for p in loss.parameters():
            p.add_(1.0)
    torch.manual_seed(0)
    out = twin(data)
    for k in ("loss_actor", "loss_value" if cls == "ddpg" else "loss_qvalue"):
        torch.testing.assert_close(out[k], ref[k])
    assert shares_tensors(twin.bound("actor_network"), twin.actor_network_params)
    twin = twin.double()
    assert shares_tensors(twin.bound("actor_network"), twin.actor_network_params)
    out = twin(data.apply(lambda t: t.double() if t.is_floating_point() else t))
    assert out["loss_actor"].dtype == torch.float64


def _bc_reference(actor, data, bc_coef):
    """bc_coef * KL(pi_bar || pi) by hand: precomputed targets and their behaviour log-probs.

    The targets carry a leading sample dim of 1, as the losses' do, so that rounding is the same."""
    from crail_torchrl.modules import squashed_normal_log_prob

    loc, scale = actor.dist_params(data)
    log_pi = squashed_normal_log_prob(loc, scale, data["bc_action"].unsqueeze(0))
    return bc_coef * (data["bc_action_log_prob"].unsqueeze(0).mean() - log_pi.mean())


@pytest.mark.parametrize("cls", ["sac", "ddpg"])
def test_200_updates_track_torchrl_plus_a_hand_bc_term(cls):
    """Training, not one step: 200 Adam updates on fixed batches of ours (with BC) and of torchrl's
    loss plus the BC term written by hand end at the same parameters, to float32 rounding."""
    torch.manual_seed(0)
    kind = "deterministic" if cls == "ddpg" else "stochastic"
    actor, q, v = make_actor("NN", kind, OBS, SPEC), make_critic("NN", "Q", OBS, ACT), make_critic("NN", "V", OBS)
    batches = [transitions(seed=s) for s in range(4)]
    for b in batches:
        b["bc_action"] = torch.rand(N, ACT, generator=torch.Generator().manual_seed(7)) * 1.8 - 0.9
        b["bc_action_log_prob"] = torch.randn(N, generator=torch.Generator().manual_seed(8))
    import copy

    from torchrl.objectives import SoftUpdate

    def make(ours: bool):
        a, qq, vv = copy.deepcopy(actor), copy.deepcopy(q), copy.deepcopy(v)
        torch.manual_seed(5)
        if cls == "sac":
            loss = SACBCLoss(a, qq, vv, num_qvalue_nets=1, bc_coef=0.3) if ours else SACLoss(a, qq, vv, num_qvalue_nets=1)
        else:
            loss = DDPGBCLoss(a, qq, bc_coef=0.3) if ours else DDPGLoss(a, qq)
        loss.make_value_estimator(gamma=0.99)
        # at lr 1e-3 the DPG + BC dynamics are chaotic: rounding differences of 1e-7 reach 8 % in 200 updates
        return loss, a, torch.optim.Adam(loss.parameters(), lr=1e-4), SoftUpdate(loss, tau=0.05)

    runs = {ours: make(ours) for ours in (True, False)}
    for step in range(200):
        data = batches[step % 4]
        for ours, (loss, a, opt, updater) in runs.items():
            torch.manual_seed(step)
            out = loss(data.clone())
            total = sum(v for k, v in out.items() if k.startswith("loss_") and k != "loss_bc")
            if ours:
                total = total + out["loss_bc"]
            else:
                with loss.actor_network_params.to_module(a):
                    total = total + _bc_reference(a, data, 0.3)
            opt.zero_grad()
            total.backward()
            opt.step()
            updater.step()
    ours, ref = (dict(runs[k][0].named_parameters()) for k in (True, False))
    assert ours.keys() == ref.keys()
    # relative to each tensor's norm. SAC: we take log pi from the pre-tanh draw, torchrl from atanh of the
    # squashed action; 1e-7 apart at the first update, 1.8e-4 after 200 (measured). DDPG: 5e-8.
    rel = {k: ((ours[k] - ref[k]).norm() / ref[k].norm().clamp_min(1e-12)).item() for k in ref}
    assert max(rel.values()) < 1e-3, sorted(rel.items(), key=lambda kv: -kv[1])[:3]


@pytest.mark.parametrize("cls", ["sac", "ddpg", "reinforce"])
def test_a_missing_key_names_the_key_and_the_loss(cls):
    loss = _make(cls)
    data = transitions() if cls != "reinforce" else _seq_batch()
    with pytest.raises(KeyError, match=r"needs \('next', 'reward'\) in its batch.*set_keys"):
        loss(data.exclude(("next", "reward")))


@pytest.mark.parametrize("cls", ["sac", "ddpg"])
def test_one_step_value_estimator_only(cls):
    from torchrl.objectives import ValueEstimators

    loss = _make(cls)
    assert loss.make_value_estimator(ValueEstimators.TD0, gamma=0.9) is loss and loss.gamma == 0.9
    with pytest.raises(NotImplementedError, match=r"valid: \[ValueEstimators.TD0\]"):
        loss.make_value_estimator(ValueEstimators.TDLambda)
    with pytest.raises(ValueError, match="gamma must be in"):
        loss.make_value_estimator(gamma=1.5)


def test_no_entropy_mixing_value_leaves_out_the_entropy_bonus():
    # V_mix = V_soft - alpha * H / (1 - gamma), H the running mean entropy at replay states
    # (the first batch's, then H <- H + 0.01 (H_new - H))
    actor = make_actor("RBF", "stochastic", OBS, SPEC)
    loss = SACBCLoss(actor, make_critic("RBF", "Q", OBS, ACT), make_critic("RBF", "V", OBS), mixing_value="no_entropy")
    loss.make_value_estimator(gamma=0.9)
    soft = SACBCLoss(actor, make_critic("RBF", "Q", OBS, ACT), make_critic("RBF", "V", OBS))
    for each in (loss, soft):
        with torch.no_grad():
            for p in each.value_network_params.values(True, True):
                p.fill_(0.7)
    data = transitions()
    torch.testing.assert_close(loss.state_value(data), torch.full((N, 1), 0.7))  # nothing before an update
    h1 = loss(data)["entropy"].item()
    alpha = loss.alpha.item()
    torch.testing.assert_close(loss.state_value(data), torch.full((N, 1), 0.7 - alpha * h1 / 0.1))
    h2 = loss(transitions(seed=3))["entropy"].item()
    h = h1 + 0.01 * (h2 - h1)
    torch.testing.assert_close(loss.state_value(data), torch.full((N, 1), 0.7 - alpha * h / 0.1))
    soft(data)
    torch.testing.assert_close(soft.state_value(data), torch.full((N, 1), 0.7))  # the paper's soft V keeps it


def test_bc_relative_divides_the_policy_term_by_the_mean_abs_q():
    """TD3+BC's weighting: with every Q at -3 (a zeroed network whose output bias is -3), the policy term of
    bc_relative=True is the plain one divided by 3 (q_scale = |-3|), its actor gradient too, and the BC term is
    unchanged."""
    data = add_bc_targets(transitions(), make_actor("NN", "stochastic", OBS, SPEC), keys=SACBCLoss.default_keys())
    outs = {}
    for relative in (False, True):
        torch.manual_seed(0)
        loss = SACBCLoss(make_actor("NN", "stochastic", OBS, SPEC), make_critic("NN", "Q", OBS, ACT), num_qvalue_nets=1,
                         bc_coef=0.5, bc_relative=relative)
        with torch.no_grad():
            for key, p in loss.qvalue_network_params.flatten_keys(".").items():
                p.zero_()
                if key.endswith("bias") and p.numel() == 1:
                    p.fill_(-3.0)
        torch.manual_seed(1)
        out = loss(data.clone())
        actor = [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]
        outs[relative] = (out, torch.autograd.grad(out["loss_actor"], actor))
    (plain, g_plain), (relative, g_rel) = outs[False], outs[True]
    assert "q_scale" not in plain.keys() and relative["q_scale"].item() == 3.0
    assert torch.allclose(relative["loss_actor"] * 3, plain["loss_actor"], rtol=1e-6, atol=1e-6)
    assert all(torch.allclose(a * 3, b, rtol=1e-5, atol=1e-7) for a, b in zip(g_rel, g_plain))
    assert torch.equal(relative["loss_bc"], plain["loss_bc"])
    with pytest.raises(TypeError, match="bc_relative must be True or False, got 'yes'"):
        SACBCLoss(make_actor("NN", "stochastic", OBS, SPEC), make_critic("NN", "Q", OBS, ACT), bc_relative="yes")
