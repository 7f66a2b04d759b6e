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


# ----------------------------------------------------------------------------- the recipe's schedule
import sys  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

from hydra import compose, initialize_config_dir  # noqa: E402

import crail_torchrl.recipe as recipe  # noqa: E402
from crail_torchrl.learner.checkpoint import load_checkpoint_files  # noqa: E402
from crail_torchrl.recipe.logs import module_changes  # noqa: E402
from crail_torchrl.recipe.run_dir import export_summary  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from scripts import load_script  # noqa: E402

faults = load_script("bench/fault_injection.py", "crail_fault_injection_set")
SCHEDULE = [*faults.TINY, "collector.total_frames=100", "agent.schedule.retire_below=0.99", "agent.schedule.window_frames=20",
            "agent.schedule.queue=[dpg-rbf,sac2-rbf]", "agent.schedule.min_modules=2"]


def config(run_dir, *overrides):
    with initialize_config_dir(config_dir=str(recipe.CONFIG_DIR), version_base="1.3"):
        return compose("config", overrides=[f"run_dir={run_dir}", *SCHEDULE, *overrides])


@pytest.mark.xdist_group("resume")
def test_the_schedule_replaces_modules_logs_why_and_resumes_after_a_kill_across_a_change(tmp_path):
    reference = tmp_path / "reference"
    result = recipe.run(config(reference))
    changes = module_changes(reference)
    # a module joins at its first batch (20) and is judged 20 frames later: at 40 and at 60 the lower of the two
    # (every weight is < 0.99) retires and the next queued one takes its place; at 80 the queue is empty and two
    # modules (min_modules) remain
    assert [(f, c, m) for f, c, m, _ in changes][1::2] == [(40, "add", "dpg_rbf"), (60, "add", "sac2_rbf")]
    assert [(f, c) for f, c, _, _ in changes][0::2] == [(40, "retire"), (60, "retire")]
    assert all("< 0.99 over the last 20 frames" in r for _, c, _, r in changes if c == "retire")
    state = load_checkpoint_files(reference / "checkpoint", ("state.pt",))["state.pt"]
    learner = state["learner"]
    assert learner["order"] == [n for n in ["sac_rbf", "reinforce_rbf", "dpg_rbf", "sac2_rbf"]
                                if n not in {m for _, c, m, _ in changes if c == "retire"}]
    assert sorted(learner["retired"]) == sorted(m for _, c, m, _ in changes if c == "retire")
    assert set(result["eval"]) == set(learner["order"]) | {"mixture", "mixture_stochastic"}
    # the weights of a module added at 60 start there
    added = (reference / "logs" / "scalars" / "weights" / "sac2_rbf.csv").read_text().splitlines()
    assert [int(r.split(",")[0]) for r in added] == [80, 100]
    # killed while storing the 4th batch (frames 61-80), after the checkpoint at 40 and the change at 60
    run_dir = tmp_path / "run"
    code, text = faults.run_child(run_dir, SCHEDULE, kill_at="extend:4")
    assert code == -9, text
    assert len(module_changes(run_dir)) == 4  # the change at 60 was logged before the kill
    recipe.run(config(run_dir))
    assert faults.compare(faults.snapshot(reference), faults.snapshot(run_dir)) == []
    assert module_changes(run_dir) == changes


def test_a_set_that_shrinks_goes_on_collecting(tmp_path):
    """With the queue empty a module retires and the set shrinks: the mixture's per-module outputs change size,
    and the collector stacks each batch afresh (torch is deprecating the resize of a preallocated output)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = recipe.run(config(tmp_path, "agent.schedule.queue=[]", "agent.schedule.min_modules=1"))
    assert [(f, c) for f, c, _, _ in module_changes(tmp_path)] == [(40, "retire")]
    assert result["frames"] == 100 and len(result["eval"]) == 3  # one module, the mixture greedy and stochastic
    assert not [w for w in caught if "was resized" in str(w.message)], [str(w.message) for w in caught]
    # the run's summary for docs/: its changes and scalars, byte for byte, and no checkpoint
    dest = tmp_path.parent / f"{tmp_path.name}_summary"
    written = export_summary(tmp_path, dest, drop=("fps", "seconds"))
    assert (dest / "logs" / "module_set.csv").read_bytes() == (tmp_path / "logs" / "module_set.csv").read_bytes()
    scalars = sorted(p.relative_to(tmp_path) for p in (tmp_path / "logs" / "scalars").rglob("*.csv")
                     if "fps" not in p.name and "seconds" not in p.name)
    assert scalars and all((dest / p).read_bytes() == (tmp_path / p).read_bytes() for p in scalars)
    assert not (dest / "checkpoint").exists() and not list(dest.rglob("*fps*"))
    assert len(written) == len(scalars) + 4  # run.json, config.yaml, baselines.json, module_set.csv


@pytest.mark.parametrize("override,message", [
    ("agent.schedule.queue=[ppo-nn]", r"Unknown module 'ppo-nn'"),
    ("agent.schedule.queue=[sac-rbf]", r"queued modules \['sac_rbf'\] are already in the mixture"),
    ("agent.schedule.queue=[dpg-rbf,dpg-rbf]", r"the queue lists \['dpg_rbf'\] twice"),
    ("learner.mode=async", r"agent.schedule.retire_below > 0 changes the set of modules while training, which "
                           r"learner.mode=async does not follow"),
    ("+agent.module_options.ppo_nn.gamma=0.9", r"agent.module_options names unknown modules \['ppo_nn'\]"),
])
def test_a_bad_schedule_is_refused_before_anything_is_written(tmp_path, override, message):
    with pytest.raises(ValueError, match=message):
        recipe.run(config(tmp_path / "run", override))
    assert not (tmp_path / "run").exists()
