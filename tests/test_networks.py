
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
