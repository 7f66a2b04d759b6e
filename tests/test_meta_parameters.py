"""Meta-parameters per module: labels that tell two modules of one kind apart, and each module's own discount,
step size, target rate (checked on one soft update by hand) and gradient clip."""
import pytest
import torch
from torchrl.data import Bounded

from crail_torchrl.learner import CRAIL, module_name

OBS, ACT = 3, 2
SPEC = Bounded(-1.0, 1.0, (ACT,))


def build(**kw):
    return CRAIL.build(["sac2-rbf:short", "sac2-rbf:long", "reinforce-rbf"], OBS, SPEC, seq_len=4,
                       module_options={"sac2_rbf_short": {"gamma": 0.9, "lr": 0.05, "tau": 0.5, "max_grad_norm": 1.0},
                                       "reinforce_rbf": {"gamma": 0.5}}, **kw)


def test_labels_name_modules_and_options_reach_each_module():
    assert module_name("sac2-nn256:Fast") == "sac2_nn256_fast" and module_name("dpg-rbf") == "dpg_rbf"
    crail = build(gamma=0.99, tau=0.005)
    short, long, reinforce = (crail.modules[n] for n in ("sac2_rbf_short", "sac2_rbf_long", "reinforce_rbf"))
    assert list(crail.modules) == ["sac2_rbf_short", "sac2_rbf_long", "reinforce_rbf"]
    assert (short.loss.gamma, long.loss.gamma, reinforce.loss.gamma) == (0.9, 0.99, 0.5)
    assert short.optimizer.param_groups[0]["lr"] == 0.05
    assert long.optimizer.param_groups[0]["lr"] == 1e-2  # the shared table's sac2-rbf step size
    assert short.max_grad_norm == 1.0 and long.max_grad_norm is None


def test_soft_update_rate_per_module():
    crail = build(tau=0.005)
    short, long = crail.modules["sac2_rbf_short"], crail.modules["sac2_rbf_long"]
    for m, tau in ((short, 0.5), (long, 0.005)):
        key = next(k for k, v in m.loss.qvalue_network_params.items(True, True) if isinstance(v, torch.nn.Parameter))
        online, target = m.loss.qvalue_network_params.get(key), m.loss.target_qvalue_network_params.get(key)
        before = target.detach().clone()
        with torch.no_grad():
            online.data.add_(1.0)
        m.target_updater.step()
        torch.testing.assert_close(target.detach(), before + tau * (online.detach() - before))


@pytest.mark.parametrize("kwargs,message", [
    ({"module_options": {"sac2_rbf_x": {"gamma": 0.9}}},
     r"module_options for unknown modules \['sac2_rbf_x'\]; the modules are \['sac2_rbf_short', 'sac2_rbf_long'\]"),
    ({"module_options": {"sac2_rbf_short": {"discount": 0.9}}},
     r"module 'sac2_rbf_short': unknown meta-parameters \['discount'\]; valid: \['gamma', 'lr', 'tau', 'max_grad_norm'\]"),
    ({"module_options": {"sac2_rbf_short": {"gamma": 1.5}}}, r"module 'sac2_rbf_short': gamma must be a number in \(0, 1\], got 1.5"),
    ({"module_options": {"sac2_rbf_short": {"lr": 0}}}, r"module 'sac2_rbf_short': lr must be a number > 0, got 0"),
])
def test_bad_meta_parameters_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        CRAIL.build(["sac2-rbf:short", "sac2-rbf:long"], OBS, SPEC, **kwargs)


def test_two_modules_of_one_kind_need_labels():
    with pytest.raises(ValueError, match=r"module 'sac2_nn256' is listed twice; give two modules of one kind labels"):
        CRAIL.build(["sac2-nn256", "sac2-nn256"], OBS, SPEC)
    with pytest.raises(ValueError, match=r"Unknown module 'sac2-nn256:'.*optional ':<label>'"):
        CRAIL.build(["sac2-nn256:"], OBS, SPEC)
