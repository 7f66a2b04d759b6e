"""crail_torchrl.compat against the installed torch and torchrl: each place that steps around
nn.Module's bookkeeping, or relies on a torchrl layout, still does what the package needs."""
import pickle

import torch
from torch import nn
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import DDPGLoss, LossModule

from crail_torchrl.compat import (
    ApplyHook, AssignmentHook, functional_networks, get_unregistered, own_code, pop_unregistered, set_unregistered,
)
from crail_torchrl.modules import make_actor, make_critic
from crail_torchrl.objectives import DDPGBCLoss
from torchrl.data import Bounded


def test_an_unregistered_module_is_neither_a_child_nor_trained_nor_saved():
    owner, other = nn.Linear(2, 2), nn.Linear(3, 3)
    set_unregistered(owner, "policy", other)
    assert owner.policy is other and get_unregistered(owner, "policy") is other
    assert len(list(owner.parameters())) == 2 and "policy" not in dict(owner.named_children())
    assert not any(k.startswith("policy") for k in owner.state_dict())
    owner.double()  # nn.Module._apply leaves it alone
    assert other.weight.dtype == torch.float32
    assert pop_unregistered(owner, "policy") is other and get_unregistered(owner, "policy", 7) == 7
    # what nn.Module itself does with the same assignment, which is why the above is needed
    owner.policy = other
    assert "policy" in dict(owner.named_children())


def test_assignment_hook_sees_module_values_before_nn_module_registers_them():
    class Hooked(AssignmentHook):
        def _assign(self, name, value):
            if name == "reference":
                set_unregistered(self, "_reference", value)
                return True, value
            if name == "scale":
                return False, float(value) * 2
            return False, value

    m = Hooked()
    m.reference = nn.Linear(2, 2)
    m.scale = 3
    m.layer = nn.Linear(1, 1)
    assert "reference" not in dict(m.named_children()) and get_unregistered(m, "_reference") is not None
    assert m.scale == 6.0 and "layer" in dict(m.named_children())


def test_apply_hook_runs_before_to_and_double():
    class Hooked(ApplyHook):
        calls = 0

        def __init__(self):
            super().__init__()
            self.layer = nn.Linear(2, 2)

        def _before_apply(self):
            type(self).calls += 1

    m = Hooked()
    m.double()
    m.to(torch.float32)
    assert Hooked.calls == 2 and m.layer.weight.dtype == torch.float32


def test_functional_networks_follow_torchrls_convert_to_functional_layout():
    actor = ValueOperator(MLP(in_features=3, out_features=2, num_cells=[4]), in_keys=["observation"], out_keys=["param"])
    value = ValueOperator(MLP(in_features=5, out_features=1, num_cells=[4]), in_keys=["observation", "action"])
    loss = DDPGLoss(actor, value, delay_actor=True, delay_value=True)
    found = {name: len(tds) for name, _, tds in functional_networks(loss)}
    assert found == {"actor_network": 2, "value_network": 2}  # the online and the target parameters
    for name, net, (params, target) in functional_networks(loss):
        assert isinstance(net, nn.Module) and params is getattr(loss, f"{name}_params")
        assert set(params.keys(True, True)) == set(target.keys(True, True))
    assert list(functional_networks(nn.Linear(2, 2))) == []
    assert isinstance(loss, LossModule)
    # and ours: the BC loss's networks are found the same way
    spec = Bounded(-1.0, 1.0, (2,))
    ours = DDPGBCLoss(make_actor("NN", "deterministic", 3, spec), make_critic("NN", "Q", 3, 2))
    assert {name for name, _, _ in functional_networks(ours)} >= {"actor_network", "value_network"}


def test_own_code_gives_each_instance_a_code_object_of_its_own():
    class Thing:
        def __init__(self, k):
            self.k = k

        def f(self, x):
            return x * self.k

    a, b = Thing(2), Thing(3)
    fa, fb = own_code(a.f), own_code(b.f)
    assert fa.__func__.__code__ is not fb.__func__.__code__ is not Thing.f.__code__
    assert fa.__func__.__code__ == Thing.f.__code__
    assert fa(5) == 10 and fb(5) == 15


def test_the_bc_coefficient_assignment_goes_through_the_hook_and_pickles():
    spec = Bounded(-1.0, 1.0, (2,))
    loss = DDPGBCLoss(make_actor("NN", "deterministic", 3, spec), make_critic("NN", "Q", 3, 2), bc_coef=0.5)
    buffer = loss.bc_coef
    loss.bc_coef = 0.0  # written into the registered buffer, and the hot-path flag follows
    assert loss.bc_active is False and loss.bc_coef.item() == 0.0 and loss.bc_coef is buffer
    copy = pickle.loads(pickle.dumps(loss))
    assert copy.bc_active is False
    copy.bc_coef = 0.25
    assert copy.bc_active is True
