
import pytest
import torch
from torch import nn

from crail_torchrl.networks import PRESETS, NormalizedRBF, make_approximator


def _hidden_sizes(net):
    linears = [m for m in net.modules() if isinstance(m, nn.Linear)]
    return tuple(m.out_features for m in linears[:-1])


# Table 2 and Table 3 of the paper
PAPER = {
    ("NN", "V"): (64, 64),
    ("NN", "Q"): (400, 300),
    ("NN", "pi"): (400, 300),
    ("BASE", "V"): (64, 64),
    ("BASE", "pi"): (64, 64),
    ("WIDE", "V"): (64, 64),
    ("WIDE", "pi"): (400, 300),
    ("DEEP", "V"): (64, 64),
    ("DEEP", "pi"): (100, 50, 25),
}


@pytest.mark.parametrize("preset,role", list(PAPER))
def test_mlp_presets_have_the_papers_layers(preset, role):
    net = make_approximator(preset, role, 17, 3)
    assert _hidden_sizes(net) == PAPER[preset, role]
    assert all(isinstance(m, nn.ReLU) for m in net.modules() if isinstance(m, (nn.ReLU, nn.Tanh, nn.ELU)))
    assert sum(isinstance(m, nn.ReLU) for m in net.modules()) == len(PAPER[preset, role])
    assert net(torch.randn(5, 17)).shape == (5, 3)


@pytest.mark.parametrize("role", ["V", "Q", "pi"])
def test_rbf_presets_have_64_bases(role):
    net = make_approximator("RBF", role, 17, 2)
    assert isinstance(net, NormalizedRBF) and net.num_bases == 64
    assert PRESETS["RBF"][role].cells == (64,)


def test_rbf_bases_sum_to_one_and_match_the_formula():
    net = NormalizedRBF(3, 2, num_bases=5)
    x = torch.randn(7, 3)
    b = net.bases(x)
    torch.testing.assert_close(b.sum(-1), torch.ones(7))
    # hand computation of a_j and b_j
    a = torch.exp(-(((x[:, None, :] - net.centers[None]) * net.scales[None]) ** 2).sum(-1))
    torch.testing.assert_close(b, a / a.sum(-1, keepdim=True))
    # linear in the bases
    with torch.no_grad():
        net.linear.weight.normal_()
    torch.testing.assert_close(net(x), b @ net.linear.weight.T)


def test_rbf_far_from_every_centre_stays_finite():
    net = NormalizedRBF(17, 1, num_bases=64)
    b = net.bases(torch.full((2, 17), 1e3))
    assert torch.isfinite(b).all()
    torch.testing.assert_close(b.sum(-1), torch.ones(2))


def test_rbf_heuristic_widths():
    net = NormalizedRBF(2, 1, num_bases=16, low=-2.0, high=2.0)
    # 16 bases in 2-d: a virtual 4x4 grid over a box of side 4 -> s = 4 / 4
    torch.testing.assert_close(net.scales, torch.ones(16, 2))
    assert (net.centers >= -2).all() and (net.centers <= 2).all()
    assert not net.centers.requires_grad


def test_rbf_gradients_reach_parameters():
    net = NormalizedRBF(4, 2, num_bases=8, learn_centers=True)
    with torch.no_grad():
        net.linear.weight.normal_()
    net(torch.randn(16, 4)).pow(2).sum().backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    fixed = NormalizedRBF(4, 2, num_bases=8)
    fixed(torch.randn(16, 4)).sum().backward()
    assert fixed.linear.weight.grad.abs().sum() > 0
    assert [n for n, _ in fixed.named_parameters()] == ["linear.weight"]


def test_rbf_reset_from_data():
    net = NormalizedRBF(3, 1, num_bases=10)
    data = torch.randn(200, 3) * torch.tensor([1.0, 10.0, 0.1])
    net.reset_from_data(data)
    # every centre is a data point
    assert all((data == c).all(-1).any() for c in net.centers)
    # with a = exp(-1) at the median nearest-neighbour distance, the bases are not degenerate
    b = net.bases(data)
    assert b.max(-1).values.mean() < 0.99
    with pytest.raises(ValueError, match="at least num_bases"):
        net.reset_from_data(data[:5])


def test_bad_presets():
    with pytest.raises(ValueError, match="valid presets.*'NN'"):
        make_approximator("MLP", "V", 3, 1)
    with pytest.raises(ValueError, match="valid roles"):
        make_approximator("NN", "value", 3, 1)


# ----------------------------------------------------------------------------- input standardisation
def test_rbf_inputs_default_to_identity():
    net = NormalizedRBF(3, 1, num_bases=5)
    torch.testing.assert_close(net.input_loc, torch.zeros(3))
    torch.testing.assert_close(net.input_scale, torch.ones(3))
    x = torch.randn(4, 3)
    torch.testing.assert_close(net.standardize(x), x)


def test_rbf_fit_inputs_by_hand():
    x = torch.tensor([[0.0, -5.0, 3.0], [1.0, 5.0, 3.0], [2.0, 15.0, 3.0], [3.0, 25.0, 3.0], [4.0, 35.0, 3.0]])
    net = NormalizedRBF(3, 1, num_bases=5)
    # quantile 0: [min, max] -> [-1, 1]; a constant dimension is only shifted
    loc, scale = net.fit_inputs(x, method="quantile", quantile=0.0)
    torch.testing.assert_close(loc, torch.tensor([2.0, 15.0, 3.0]))
    torch.testing.assert_close(scale, torch.tensor([2.0, 20.0, 1.0]))
    torch.testing.assert_close(net.input_loc, loc)
    torch.testing.assert_close(net.standardize(x)[[0, -1], :2], torch.tensor([[-1.0, -1.0], [1.0, 1.0]]))
    # quantile 0.25 of [0..4] is 1, 0.75 is 3 (linear interpolation)
    net.fit_inputs(x, quantile=0.25)
    torch.testing.assert_close(net.input_loc[:2], torch.tensor([2.0, 15.0]))
    torch.testing.assert_close(net.input_scale[:2], torch.tensor([1.0, 10.0]))
    # mean / std
    net.fit_inputs(x, method="std")
    torch.testing.assert_close(net.input_loc, x.mean(0))
    torch.testing.assert_close(net.input_scale[:2], x.std(0)[:2])
    # only some dimensions: the others pass through unchanged
    net.fit_inputs(x, quantile=0.0, dims=slice(0, 1))
    torch.testing.assert_close(net.input_loc, torch.tensor([2.0, 0.0, 0.0]))
    torch.testing.assert_close(net.input_scale, torch.tensor([2.0, 1.0, 1.0]))
    # onto the centres' own box
    boxed = NormalizedRBF(3, 1, num_bases=5, low=-2.0, high=2.0)
    boxed.fit_inputs(x, quantile=0.0)
    torch.testing.assert_close(boxed.standardize(x)[[0, -1], :2], torch.tensor([[-2.0, -2.0], [2.0, 2.0]]))
    with pytest.raises(ValueError, match="valid methods"):
        net.fit_inputs(x, method="minmax")
    with pytest.raises(ValueError, match="width in_features=3"):
        net.fit_inputs(x[:, :2])


def test_rbf_fit_inputs_spreads_wide_data_over_the_bases():
    # joint velocities of HalfCheetah-v5 have std 5 to 7: far wider than the centres' box [-1, 1]
    x = torch.randn(2000, 17) * torch.cat([torch.full((11,), 0.5), torch.full((6,), 7.0)])
    net = NormalizedRBF(17, 1, num_bases=64)
    raw = net.active_bases(x).mean()
    net.fit_inputs(x)
    fitted = net.active_bases(x).mean()
    assert raw < 5 and fitted > 15, (raw, fitted)
    # exp(entropy): 1 for a one-hot b(x), N for uniform bases
    flat = NormalizedRBF(2, 1, num_bases=8)
    with torch.no_grad():
        flat.scales.zero_()
    torch.testing.assert_close(flat.active_bases(torch.randn(3, 2)), torch.full((3,), 8.0))


def test_rbf_input_stats_survive_a_state_dict_round_trip(tmp_path):
    net = NormalizedRBF(4, 2, num_bases=8)
    x = torch.randn(100, 4) * 5 + 3
    net.fit_inputs(x)
    assert {"input_loc", "input_scale"} <= set(net.state_dict())
    torch.save(net.state_dict(), tmp_path / "rbf.pt")
    other = NormalizedRBF(4, 2, num_bases=8)
    other.load_state_dict(torch.load(tmp_path / "rbf.pt"))
    torch.testing.assert_close(other.input_loc, net.input_loc)
    torch.testing.assert_close(other.input_scale, net.input_scale)
    torch.testing.assert_close(other.bases(x), net.bases(x))


def _rbf_nets(obs_dim=5, act_dim=2):
    from torchrl.data import Bounded

    from crail_torchrl.modules import make_actor, make_critic

    spec = Bounded(-1.0, 1.0, (act_dim,))
    return nn.ModuleDict({
        "actor": make_actor("RBF", "stochastic", obs_dim, spec),
        "v": make_critic("RBF", "V", obs_dim),
        "q": make_critic("RBF", "Q", obs_dim, act_dim),
        "mlp": make_critic("NN", "V", obs_dim),
    })


def _data(n=500, obs_dim=5, act_dim=2):
    return torch.randn(n, obs_dim) * 6 + 2, torch.rand(n, act_dim) * 1.6 - 0.8


def test_fit_rbf_inputs_dispatches_by_width():
    from crail_torchrl.networks import fit_rbf_inputs, input_statistics

    nets, (obs, act) = _rbf_nets(), _data()
    names = fit_rbf_inputs(nets, obs, act)
    assert names == ["actor.module.0.module.net", "v.module", "q.module"]
    loc, scale = input_statistics(obs)
    for rbf in (nets["actor"].module[0].module.net, nets["v"].module):
        torch.testing.assert_close(rbf.input_loc, loc)
        torch.testing.assert_close(rbf.input_scale, scale)
    q = nets["q"].module
    torch.testing.assert_close(q.input_loc, torch.cat([loc, torch.zeros(2)]))  # actions: already in [-1, 1]
    torch.testing.assert_close(q.input_scale, torch.cat([scale, torch.ones(2)]))
    fit_rbf_inputs(nets, obs, act, fit_action_dims=True)
    torch.testing.assert_close(q.input_scale[5:], input_statistics(act)[1])


def test_fit_rbf_inputs_errors_name_the_network_and_widths():
    from crail_torchrl.networks import fit_rbf_inputs

    nets, (obs, act) = _rbf_nets(), _data()
    with pytest.raises(ValueError, match=r"'q.module' takes inputs of width 7.*observation=5 \(pass the actions"):
        fit_rbf_inputs(nets, obs)
    with pytest.raises(ValueError, match=r"'actor.module.0.module.net' takes inputs of width 5.*observation=4, "
                                         r"observation\+action=6"):
        fit_rbf_inputs(nets, obs[:, :4], act)
    assert fit_rbf_inputs(nets["mlp"], obs) == []


@pytest.mark.parametrize("num_qvalue_nets", [1, 2])
def test_fit_rbf_inputs_on_a_loss_reaches_its_copies(num_qvalue_nets):
    from torchrl.objectives import SACLoss

    from crail_torchrl.networks import fit_rbf_inputs, input_statistics

    nets, (obs, act) = _rbf_nets(), _data()
    loss = SACLoss(nets["actor"], nets["q"], value_network=nets["v"], num_qvalue_nets=num_qvalue_nets)
    # the loss holds clones of the Q's buffers (expanded, even for one network) and of the targets':
    # fitting the network itself after the loss is built does not reach them
    fit_rbf_inputs(nets, obs, act)
    assert (loss.qvalue_network_params["module", "input_scale"] == 1).all()
    names = fit_rbf_inputs(loss, obs, act)
    assert names == ["actor_network.module.0.module.net", "value_network.module", "qvalue_network.module"]
    loc, scale = input_statistics(obs)
    q_scale = torch.cat([scale, torch.ones(2)])
    for td in (loss.qvalue_network_params, loss.target_qvalue_network_params):
        assert td["module", "input_scale"].shape == (num_qvalue_nets, 7)
        torch.testing.assert_close(td["module", "input_scale"], q_scale.expand(num_qvalue_nets, 7))
    for td in (loss.value_network_params, loss.target_value_network_params):
        torch.testing.assert_close(td["module", "input_loc"], loc)
    torch.testing.assert_close(loss.actor_network_params["module", "0", "module", "net", "input_scale"], scale)
    # and the loss's forward uses them: its V equals a network fitted directly
    from tensordict import TensorDict

    td = TensorDict({"observation": obs[:8]}, [8])
    with loss.value_network_params.to_module(loss.value_network):
        v_loss = loss.value_network(td.clone())["state_value"]
    ref = _rbf_nets()["v"]
    ref.load_state_dict(nets["v"].state_dict())
    fit_rbf_inputs(ref, obs)
    torch.testing.assert_close(v_loss, ref(td.clone())["state_value"])
    # a loss inside another module is found too
    assert fit_rbf_inputs(nn.ModuleDict({"sac": loss}), obs, act)[0] == "sac.actor_network.module.0.module.net"


@pytest.mark.filterwarnings("ignore:The name target_actor_network_params:UserWarning")  # torchrl's DDPGLoss
def test_fitted_input_stats_are_in_the_learners_checkpoint():
    import copy

    from torchrl.data import Bounded

    from crail_torchrl.learner import CRAIL
    from crail_torchrl.networks import fit_rbf_inputs

    obs, act = _data(obs_dim=17, act_dim=6)
    spec = Bounded(-1.0, 1.0, (6,))
    crail = CRAIL.build(["sac-rbf", "dpg-rbf"], 17, spec, bc_coef=0.0)
    for m in crail.modules.values():
        fit_rbf_inputs(m.loss, obs, act)
    state = copy.deepcopy(crail.state_dict())
    other = CRAIL.build(["sac-rbf", "dpg-rbf"], 17, spec, bc_coef=0.0)
    other.load_state_dict(state)
    for name in crail.modules:
        ours, theirs = crail.modules[name].loss.state_dict(), other.modules[name].loss.state_dict()
        keys = [k for k in ours if k.endswith(("input_loc", "input_scale"))]
        assert len(keys) >= 4 and any((ours[k] != 1).any() for k in keys if k.endswith("input_scale"))
        for k in keys:
            torch.testing.assert_close(theirs[k], ours[k])


def _readout_shift(lr, updates=300, obs_dim=17):
    """An RBF actor maximising a fixed critic Q(x, u) = -||u - 0.8||^2 with Adam: mean |loc| moved."""
    from tensordict import TensorDict
    from torchrl.data import Bounded

    from crail_torchrl.modules import make_actor

    actor = make_actor("RBF", "stochastic", obs_dim, Bounded(-1.0, 1.0, (6,)))
    states = TensorDict({"observation": torch.randn(256, obs_dim)}, [256])
    opt = torch.optim.Adam(actor.parameters(), lr=lr)
    loc0 = actor.dist_params(states)[0].detach()
    for _ in range(updates):
        loc, _ = actor.dist_params(states)
        loss = (torch.tanh(loc) - 0.8).square().sum(-1).mean()  # -Q at the greedy action
        opt.zero_grad()
        loss.backward()
        opt.step()
    return (actor.dist_params(states)[0].detach() - loc0).abs().mean().item()


def test_rbf_actor_moves_at_the_rbf_step_size():
    from crail_torchrl.networks import RBF_LR

    # the RBF readout starts at 0 and moves by about lr per Adam update: at the NN's
    # 3e-4 it cannot leave zero in 300 updates, at the RBF default it does
    assert _readout_shift(RBF_LR["sac"]) > 0.3
    assert _readout_shift(3e-4) < 0.3
