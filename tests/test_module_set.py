"""A changing set of modules: CRAIL.add_module and CRAIL.retire_module, by hand on small batches."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from crail_torchrl.learner import CRAIL, LearningModule
from crail_torchrl.objectives import ISReinforceLoss

OBS, ACT, T = 3, 2, 4
SPEC = Bounded(-1.0, 1.0, (ACT,))


def states(n=6):
    return TensorDict({"observation": torch.randn(n, OBS)}, [n])


def transitions(n=8):
    return TensorDict({"observation": torch.randn(n, OBS), "action": SPEC.rand((n,)), "action_log_prob": torch.randn(n),
                       "next": {"observation": torch.randn(n, OBS), "reward": torch.randn(n, 1),
                                "done": torch.zeros(n, 1, dtype=torch.bool),
                                "terminated": torch.zeros(n, 1, dtype=torch.bool)}}, [n])


def log_density_by_hand(loc, scale, u):
    """tanh(N(loc, scale^2)) at u: the Normal's log-density at atanh(u) less log(1 - u^2), summed over dims."""
    z = torch.atanh(u.double().clamp(-1 + 1e-6, 1 - 1e-6))
    loc = loc.double()
    scale = torch.as_tensor(scale, dtype=torch.float64).expand_as(loc)
    normal = -0.5 * ((z - loc) / scale) ** 2 - scale.log() - 0.5 * torch.log(torch.tensor(2 * torch.pi, dtype=torch.float64))
    return (normal - torch.log1p(-u.double() ** 2)).sum(-1)


def mixture_by_hand(crail, td, action):
    """Eq. 1 and Eq. 2 from the modules' own V_i and densities: log sum_i softmax(beta V)_i pi_i(u|x)."""
    values = torch.stack([m.value_network(td.select(*m.value_network.in_keys).clone())["state_value"].reshape(-1)
                          for m in crail.modules.values()], -1).double()
    alpha = torch.softmax(crail.mixture.beta * values, -1)
    dens = torch.stack([log_density_by_hand(*m.actor.dist_params(td), action) for m in crail.modules.values()], -1)
    return (alpha * dens.exp()).sum(-1).log(), alpha


def test_add_and_retire_keep_shapes_and_densities_by_hand():
    torch.manual_seed(0)
    crail = CRAIL.build(["sac-rbf", "dpg-rbf"], OBS, SPEC, seq_len=T, beta=0.7)
    added = crail.add_module("reinforce-rbf")
    assert isinstance(added, LearningModule) and list(crail.modules) == ["sac_rbf", "dpg_rbf", "reinforce_rbf"]
    assert crail.mixture.names == list(crail.modules) and crail.mixture.value_offsets.shape == (3,)
    with torch.no_grad():  # distinct values, so that the weights are not uniform
        for i, m in enumerate(crail.modules.values()):
            for p in m.value_network.parameters():
                p.add_(0.3 * (i + 1))
    td = states()
    with set_exploration_type(ExplorationType.RANDOM):
        out = crail.mixture(td.clone())
    by_hand, alpha = mixture_by_hand(crail, td, out["action"])
    assert out["mixture_weights"].shape == (6, 3)
    torch.testing.assert_close(out["mixture_weights"].double(), alpha, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["action_log_prob"].double(), by_hand, rtol=1e-4, atol=1e-4)
    retired = crail.retire_module("dpg_rbf")
    assert list(crail.modules) == ["sac_rbf", "reinforce_rbf"] and crail.retired == {"dpg_rbf": retired}
    with set_exploration_type(ExplorationType.RANDOM):
        out = crail.mixture(td.clone())
    by_hand, alpha = mixture_by_hand(crail, td, out["action"])
    assert out["mixture_weights"].shape == (6, 2)
    torch.testing.assert_close(out["action_log_prob"].double(), by_hand, rtol=1e-4, atol=1e-4)
    # the BC target is the new pi_bar; the retired module no longer trains
    batch = crail.add_bc_targets(transitions(), "transitions")
    assert batch["bc_action"].shape == (8, ACT)
    crail.update(transitions(), transitions(2 * T))
    assert crail.modules["sac_rbf"].num_updates == 1 and crail.modules["reinforce_rbf"].num_updates == 1
    assert retired.num_updates == 0


def test_the_arbiter_follows_the_set_and_keeps_what_it_learned():
    torch.manual_seed(1)
    crail = CRAIL.build(["sac-rbf", "dpg-rbf"], OBS, SPEC, seq_len=T, beta=0.5, mixing_source="arbiter")
    for _ in range(3):
        crail.update(transitions())
    old = crail.arbiter
    td = states()
    before = crail.mixture.mixing_values(td)
    crail.add_module("sac2-rbf")
    assert crail.arbiter is not old and crail.mixture.scorer is crail.arbiter.loss
    assert crail.arbiter.num_updates == 3 and len(crail.arbiter.loss.actors) == 3
    after = crail.mixture.mixing_values(td)
    torch.testing.assert_close(after[:, :2], before)  # the kept heads score their modules as before
    # the new module's head starts at the mean of the others' rows (weights and bias)
    keys = crail.arbiter.loss.output_keys()
    for key in keys:
        new = crail.arbiter.loss.qvalue_network_params.get(tuple(key.split(".")))
        was = old.loss.qvalue_network_params.get(tuple(key.split(".")))
        dim = -2 if key.endswith("weight") else -1
        torch.testing.assert_close(new.narrow(dim, 2, 1), was.mean(dim, keepdim=True))
        torch.testing.assert_close(new.narrow(dim, 0, 2), was)
    # Adam's moments were carried, row by row
    moments = dict(old.loss.named_parameters())
    for name, p in crail.arbiter.loss.named_parameters():
        new_state, old_state = crail.arbiter.optimizer.state[p], old.optimizer.state[moments[name]]
        assert int(new_state["step"]) == int(old_state["step"]) == 3
    crail.retire_module("sac_rbf")
    torch.testing.assert_close(crail.mixture.mixing_values(td), after[:, 1:])
    crail.update(transitions())
    assert crail.arbiter.num_updates == 4


def _tensors(crail):
    out = {}
    for group in (crail.modules, crail.retired):
        for n, m in group.items():
            out.update({f"{n}/{k}": v for k, v in m.loss.state_dict().items()})
            for i, st in m.optimizer.state_dict()["state"].items():
                out.update({f"{n}/opt{i}/{k}": v for k, v in st.items() if torch.is_tensor(v)})
    if crail.arbiter is not None:
        out.update({f"arbiter/{k}": v for k, v in crail.arbiter.loss.state_dict().items()})
    return out


@pytest.mark.parametrize("source", ["own", "arbiter"])
def test_a_checkpoint_after_changes_loads_into_the_first_set(source):
    torch.manual_seed(2)
    kw = dict(seq_len=T, beta=0.5, mixing_source=source)
    crail = CRAIL.build(["sac-rbf", "dpg-rbf"], OBS, SPEC, **kw)
    crail.update(transitions())
    crail.add_module("dpg-rbf:b", gamma=0.9)
    crail.add_module("sac2-rbf")
    crail.update(transitions())
    crail.retire_module("sac2_rbf")  # added, then retired
    crail.retire_module("dpg_rbf")
    crail.update(transitions())
    crail.mixture.set_value_offsets({"dpg_rbf_b": 1.5})
    state = crail.state_dict()
    fresh = CRAIL.build(["sac-rbf", "dpg-rbf"], OBS, SPEC, **kw)
    fresh.load_state_dict(state)
    assert list(fresh.modules) == ["sac_rbf", "dpg_rbf_b"] and sorted(fresh.retired) == ["dpg_rbf", "sac2_rbf"]
    assert fresh.modules["dpg_rbf_b"].loss.gamma == 0.9
    assert fresh.mixture.value_offsets_by_name() == {"sac_rbf": 0.0, "dpg_rbf_b": 1.5}
    a, b = _tensors(crail), _tensors(fresh)
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], msg=k, equal_nan=True)
    td = states()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        torch.testing.assert_close(crail.mixture(td.clone())["action"], fresh.mixture(td.clone())["action"])


def test_bad_changes_are_named():
    crail = CRAIL.build(["sac-rbf", "dpg-rbf"], OBS, SPEC, seq_len=T)
    with pytest.raises(ValueError, match=r"no module named 'x' to retire; the modules are \['sac_rbf', 'dpg_rbf'\]"):
        crail.retire_module("x")
    with pytest.raises(ValueError, match=r"a module named 'sac_rbf' is already in the learner"):
        crail.add_module("sac-rbf")
    with pytest.raises(ValueError, match=r"Unknown module 'ppo-rbf'"):
        crail.add_module("ppo-rbf")
    with pytest.raises(ValueError, match=r"module 'dpg_rbf_b': unknown meta-parameters \['discount'\]"):
        crail.add_module("dpg-rbf:b", discount=0.9)
    assert list(crail.modules) == ["sac_rbf", "dpg_rbf"]  # nothing changed
    crail.retire_module("dpg_rbf")
    with pytest.raises(ValueError, match=r"'dpg_rbf' is a retired module"):
        crail.add_module("dpg-rbf")
    with pytest.raises(ValueError, match=r"'sac_rbf' is the last module"):
        crail.retire_module("sac_rbf")
    # a module added as an object has no description: its checkpoint names it
    other = CRAIL.build(["reinforce-rbf"], OBS, SPEC, seq_len=T)
    crail.add_module(other.modules["reinforce_rbf"])
    with pytest.raises(ValueError, match=r"module 'reinforce_rbf', which was added as a LearningModule"):
        CRAIL.build(["sac-rbf", "dpg-rbf"], OBS, SPEC, seq_len=T).load_state_dict(crail.state_dict())
    assert isinstance(other.modules["reinforce_rbf"].loss, ISReinforceLoss)
