"""The CRAIL learner on real envs with tiny networks."""
import copy

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.data import Bounded

from crail_torchrl.envs import make_env
from crail_torchrl.learner import CRAIL, NonFiniteLossError, make_replay_buffers, parse_module, sample_sequences
from crail_torchrl.modules import FixedPolicy

T = 10  # sequence length, tiny


def _snapshot(module):
    return {k: v.detach().clone() for k, v in module.loss.named_parameters()}


def _changed(before, module):
    now = dict(module.loss.named_parameters())
    return {k for k in before if not torch.equal(before[k], now[k].detach())}


def _setup(modules, backend="gymnasium", fixed=False, **kw):
    env = make_env("halfcheetah", backend, seed=0)
    obs_dim = env.observation_spec["observation"].shape[-1]
    spec = env.full_action_spec["action"]
    controllers = {"sine": FixedPolicy(lambda obs: torch.sin(obs[..., :6]), spec)} if fixed else None
    crail = CRAIL.build(modules, obs_dim, spec, fixed=controllers, seq_len=T, beta=0.5, **kw)
    transitions, sequences = make_replay_buffers(1000, 32, 2, T)
    collector = Collector(env, crail.mixture, frames_per_batch=3 * T, total_frames=3 * T)
    for data in collector:
        transitions.extend(data.reshape(-1))
    collector.shutdown()
    return crail, transitions, sequences


def test_one_update_trains_every_learning_module_and_no_fixed_policy():
    crail, transitions, sequences = _setup(["sac-rbf", "dpg-nn", "reinforce-base"], fixed=True, bc_coef=0.5)
    before = {n: _snapshot(m) for n, m in crail.modules.items()}
    fixed = crail.modules["sine"]
    td = transitions.sample()
    action_before = fixed.actor.dist_params(td)[0].clone()
    out = crail.update(transitions.sample(), sequences.sample())
    assert set(out) == {"sac_rbf", "dpg_nn", "reinforce_base", "sine"}
    for name in ("sac_rbf", "dpg_nn", "reinforce_base"):
        changed = _changed(before[name], crail.modules[name])
        assert any(k.startswith("actor_network_params") for k in changed), (name, changed)
        assert any(not k.startswith("actor_network_params") for k in changed), (name, changed)
        assert out[name]["loss_bc"] > 0
    # the fixed controller: its V is trained, its policy is what it was
    changed = _changed(before["sine"], fixed)
    assert changed and all(k.startswith("value_network_params") for k in changed)
    assert not any(p.requires_grad for p in fixed.actor.parameters())
    torch.testing.assert_close(fixed.actor.dist_params(td)[0], action_before)
    assert "loss_actor" not in out["sine"].keys()
    for m in crail.modules.values():
        assert m.num_updates == 1


@pytest.mark.parametrize("fixed_values", ["train", "skip"])
def test_under_the_arbiter_a_fixed_controllers_own_v_trains_or_is_skipped(fixed_values):
    """fixed_values="skip" (arbiter only): Eq. 2 reads the arbiter's scores, so update() leaves the fixed
    controller out (its V unchanged, no update counted) and no sequence batch is drawn for it; "train" is the paper's."""
    crail, transitions, sequences = _setup(["sac2-rbf"], fixed=True, mixing_source="arbiter", fixed_values=fixed_values,
                                           arbiter_kwargs={"preset": "BASE"})
    fixed = crail.modules["sine"]
    before = _snapshot(fixed)
    assert crail.needs("sequences") is (fixed_values == "train") and crail.needs("transitions")
    batches = crail.sample_batches(transitions, sequences)
    assert (batches[1] is None) is (fixed_values == "skip")
    out = crail.update(*batches)
    assert crail.modules["sac2_rbf"].num_updates == 1 and crail.arbiter.num_updates == 1
    if fixed_values == "skip":
        assert set(out) == {"sac2_rbf", "arbiter"} and fixed.num_updates == 0 and not _changed(before, fixed)
    else:
        assert "sine" in out and fixed.num_updates == 1
        assert {k.split(".")[0] for k in _changed(before, fixed)} == {"value_network_params"}


def test_skipping_the_fixed_values_needs_the_arbiter_and_names_the_choices():
    spec = Bounded(-1.0, 1.0, (2,))
    sine = {"sine": FixedPolicy(lambda obs: torch.sin(obs[..., :2]), spec)}
    with pytest.raises(ValueError, match=r"fixed_values='skip' .* \(mixing_source='own'\) Eq. 2 weighs every module by its own V_i"):
        CRAIL.build(["sac2-rbf"], 3, spec, fixed=sine, fixed_values="skip")
    with pytest.raises(ValueError, match=r"Unknown fixed_values 'never'; valid: \['train', 'skip'\]"):
        CRAIL.build(["sac2-rbf"], 3, spec, fixed=sine, mixing_source="arbiter", fixed_values="never")


def test_modules_update_independently():
    crail, transitions, sequences = _setup(["sac-rbf", "dpg-rbf"])
    before = {n: _snapshot(m) for n, m in crail.modules.items()}
    crail.update_module("dpg_rbf", transitions.sample())
    crail.update_module("dpg_rbf", transitions.sample())
    assert _changed(before["dpg_rbf"], crail.modules["dpg_rbf"])
    assert not _changed(before["sac_rbf"], crail.modules["sac_rbf"])
    assert crail.modules["dpg_rbf"].num_updates == 2 and crail.modules["sac_rbf"].num_updates == 0
    with pytest.raises(ValueError, match="Unknown module 'sac_nn'.*'dpg_rbf'"):
        crail.update_module("sac_nn", transitions.sample())


def test_bc_target_is_the_current_mixture():
    crail, transitions, _ = _setup(["sac-rbf", "reinforce-rbf"], bc_coef=1.0)
    assert crail.bc_policy.actors is crail.mixture.actors and crail.bc_policy.mode == "stepwise"
    assert not any(hasattr(m.loss, "behaviour_policy") for m in crail.modules.values())  # the learner owns the targets


def test_mixture_reads_the_trained_value_functions():
    crail, transitions, _ = _setup(["sac-rbf", "dpg-rbf"])
    td = transitions.sample()
    sac = crail.modules["sac_rbf"]
    with torch.no_grad():
        for p in sac.loss.value_network_params.values(True, True):
            p.add_(1.0)
    values = crail.mixture.state_values(td)
    torch.testing.assert_close(values[:, 0:1], sac.loss.state_value(td))
    torch.testing.assert_close(values[:, 1:2], crail.modules["dpg_rbf"].loss.state_value(td))


def test_dpg_only_mixture_warns():
    env = make_env("hopper")
    obs_dim, spec = env.observation_spec["observation"].shape[-1], env.full_action_spec["action"]
    with pytest.warns(UserWarning, match="at least one stochastic module"):
        CRAIL.build(["dpg-nn", "dpg-rbf"], obs_dim, spec)


def test_non_finite_loss_stops_training_and_names_module_and_term():
    crail, transitions, _ = _setup(["sac-rbf", "dpg-rbf"])
    batch = transitions.sample()
    batch["next", "reward"][0] = float("nan")
    module = crail.modules["dpg_rbf"]
    before = _snapshot(module)
    with pytest.raises(NonFiniteLossError, match="module 'dpg_rbf': loss_value"):
        crail.update_module("dpg_rbf", batch)
    assert not _changed(before, module)
    assert module.num_updates == 0


def test_bad_descriptions():
    env = make_env("hopper")
    obs_dim, spec = env.observation_spec["observation"].shape[-1], env.full_action_spec["action"]
    with pytest.raises(ValueError, match="Unknown module 'ppo-nn'; valid modules: .*'sac-nn'"):
        CRAIL.build(["ppo-nn"], obs_dim, spec)
    with pytest.raises(ValueError, match="bc_coef"):
        CRAIL.build(["sac-rbf"], obs_dim, spec, bc_coef=-1)
    with pytest.raises(ValueError, match="beta"):
        CRAIL.build(["sac-rbf"], obs_dim, spec, beta=-1)
    with pytest.raises(ValueError, match="listed twice"):
        CRAIL.build(["sac-rbf", "SAC-RBF"], obs_dim, spec)
    assert parse_module("Reinforce-Deep") == ("reinforce", "DEEP")


@pytest.mark.parametrize("backend", ["gymnasium", "dm_control"])
def test_paper_six_modules_train_on_both_backends(backend):
    crail, transitions, sequences = _setup(
        ["sac-nn", "sac-rbf", "dpg-nn", "dpg-rbf", "reinforce-nn", "reinforce-rbf"], backend, bc_coef=1.0
    )
    out = crail.update(transitions.sample(), sequences.sample())
    assert len(out) == 6
    for name, terms in out.items():
        for k, v in terms.items():
            assert torch.isfinite(v).all(), (name, k)


def test_state_dict_round_trip():
    crail, transitions, sequences = _setup(["sac-rbf", "reinforce-rbf"])
    crail.update(transitions.sample(), sequences.sample())
    state = copy.deepcopy(crail.state_dict())
    other, _, _ = _setup(["sac-rbf", "reinforce-rbf"])
    other.load_state_dict(state)
    td = transitions.sample()
    torch.testing.assert_close(other.mixture.state_values(td), crail.mixture.state_values(td))
    assert other.modules["sac_rbf"].num_updates == 1
    wrong, _, _ = _setup(["sac-rbf"])
    with pytest.raises(ValueError, match="checkpoint holds modules"):
        wrong.load_state_dict(state)


def test_one_module_batch_writes_do_not_reach_the_next_module():
    # SACLoss writes the actor's loc/scale (with their graph) and td_error into its input
    crail, transitions, sequences = _setup(["sac-rbf", "dpg-rbf"], bc_coef=0.5)
    batch = transitions.sample()
    keys = set(batch.keys(True, True))
    crail.update(batch, None)
    assert set(batch.keys(True, True)) == keys


def test_compiled_update_matches_eager():
    """compile=True gives the eager update's losses and parameters (same random draws);
    sac2 has two Q networks, which run under vmap."""
    import torch._inductor.config as inductor_config

    modules = ["sac2-rbf", "reinforce-rbf"]
    torch.manual_seed(0)
    eager, transitions, sequences = _setup(modules, bc_coef=0.5)
    torch.manual_seed(0)
    compiled, _, _ = _setup(modules, bc_coef=0.5, compile=True)
    compiled.load_state_dict(eager.state_dict())
    batches = [(transitions.sample(), sequences.sample()) for _ in range(2)]
    with inductor_config.patch(fallback_random=True):  # the same random numbers as eager
        for t, s in batches:
            torch.manual_seed(1)
            out_e = eager.update(t, s)
            torch.manual_seed(1)
            out_c = compiled.update(t, s)
            for name in modules:
                name = name.replace("-", "_")
                for term in ("loss_actor", "loss_bc"):
                    torch.testing.assert_close(out_c[name][term], out_e[name][term], rtol=1e-4, atol=1e-5)
    for name, m in eager.modules.items():
        for (k, p_e), p_c in zip(m.loss.named_parameters(), compiled.modules[name].loss.parameters()):
            torch.testing.assert_close(p_c, p_e, rtol=1e-4, atol=1e-5, msg=f"{name}.{k}")
        assert compiled.modules[name].num_updates == 2


def _mixture_calls(crail, batches):
    """The BC targets of ``[transitions, sequences]``, and the batch shape of every mixture call made for them."""
    calls = []
    sampler = crail.bc_policy
    hook = sampler.register_forward_hook(lambda mod, args, out: calls.append(out.shape))
    try:
        return calls, crail.add_bc_targets(batches, ["transitions", "sequences"])
    finally:
        hook.remove()


def test_bc_states_draws_the_bc_sample_at_that_many_states_of_each_batch():
    crail, transitions, sequences = _setup(["sac-rbf", "reinforce-rbf"], bc_coef=1.0, bc_states=8)
    t, s = transitions.sample(), sequences.sample()
    calls, (t2, s2) = _mixture_calls(crail, [t, s])
    assert calls == [torch.Size([16])]  # 8 states of each batch, in one mixture call
    for before, after in ((t, t2), (s, s2)):
        mask = after["bc_mask"]
        assert mask.shape == before.shape and mask.sum().item() == 8
        assert (after["bc_action"][~mask] == 0).all() and (after["bc_action"][mask].abs() > 0).any()
        assert "bc_mask" not in before.keys()
    out = crail.update(t, s)
    assert all(torch.isfinite(v).all() for terms in out.values() for v in terms.values())
    with pytest.raises(ValueError, match="bc_states must be None .* got 0"):
        CRAIL.build(["sac-rbf"], 17, Bounded(-1.0, 1.0, (6,)), bc_states=0)


def test_bc_targets_for_both_batches_in_one_mixture_call():
    crail, transitions, sequences = _setup(["sac-rbf", "reinforce-rbf"], bc_coef=1.0)
    t, s = transitions.sample(), sequences.sample()
    calls, (t2, s2) = _mixture_calls(crail, [t, s])
    assert calls == [torch.Size([t.numel() + s.numel()])]
    for before, after in ((t, t2), (s, s2)):
        assert "bc_action" not in before.keys()  # the inputs are not modified
        assert after["bc_action"].shape == before["action"].shape
        assert after["bc_action_log_prob"].shape == before.shape
        # each target is a mixture action with its log pi_bar: check it at the batch's own states
        torch.testing.assert_close(
            crail.mixture.log_prob(after, after["bc_action"]), after["bc_action_log_prob"], rtol=1e-5, atol=1e-5
        )
    # one batch alone, and a batch no loss needs
    assert "bc_action" in crail.add_bc_targets(t, "transitions").keys()
    crail.bc_coef = 0.0
    assert crail.add_bc_targets(t, "transitions") is t


def test_compile_per_instance_keeps_one_cache_per_object():
    """Objects sharing a method's code must not share dynamo's cache (and its recompile limit)."""
    import torch._dynamo.config as dynamo_config

    from crail_torchrl.learner.module import compile_per_instance

    class Scaled:
        def __init__(self, k):
            self.k = k

        def f(self, x):
            return x * self.k

    x = torch.ones(3)
    with dynamo_config.patch(recompile_limit=1, fail_on_recompile_limit_hit=True):
        for k in (2, 3, 4):
            obj = Scaled(k)
            torch.testing.assert_close(compile_per_instance(obj.f)(x), x * k)
        torch._dynamo.reset()
        with pytest.raises(Exception, match="recompile_limit|cache_size_limit"):  # the control: one shared cache
            for k in (2, 3, 4):
                torch.compile(Scaled(k).f)(x)
    torch._dynamo.reset()


def test_window_sampler_serves_episodes_shorter_than_T_and_never_crosses_a_break():
    from tensordict import TensorDict

    from crail_torchrl.learner import EpisodeWindowSampler
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    T, K = 6, 50
    _, strict = make_replay_buffers(100, 8, K, T)
    transitions, windows = make_replay_buffers(100, 8, K, T, sequence_sampler="window")
    n = 40  # episodes of 4 steps: shorter than T
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[3::4] = True
    data = TensorDict({"x": torch.arange(n), ("collector", "traj_ids"): torch.arange(n) // 4, ("next", "done"): done}, [n])
    transitions.extend(data)
    strict.extend(data)
    assert sample_sequences(strict) is None  # the slice sampler has nothing to give
    batch = sample_sequences(windows).reshape(K, T)
    assert (batch["x"].diff(dim=-1) == 1).all()  # T consecutive steps
    # every step before the first done belongs to the window's first trajectory
    ids, d = batch["collector", "traj_ids"], batch["next", "done"].squeeze(-1)
    first_done = torch.where(d.any(-1), d.float().argmax(-1), T)
    for k in range(K):
        assert (ids[k, : first_done[k] + 1] == ids[k, 0]).all()
    # a full circular storage: the write cursor joins the newest step (no done) to the oldest one
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), sampler=EpisodeWindowSampler(3), batch_size=300)
    rb.extend(TensorDict({"x": torch.arange(14), ("collector", "traj_ids"): torch.zeros(14, dtype=torch.long) + (torch.arange(14) >= 10),
                          ("next", "done"): torch.zeros(14, 1, dtype=torch.bool)}, [14]))
    # storage now: x = 10..13 at slots 0-3 (trajectory 1), 4..9 at slots 4-9 (trajectory 0); cursor at slot 4
    windows_x = rb.sample().reshape(-1, 3)["x"]
    assert (windows_x.diff(dim=-1) == 1).all(), "a window crossed the write cursor"
    with pytest.raises(ValueError, match="Unknown sequence_sampler 'episodes'"):
        make_replay_buffers(100, 8, 2, T, sequence_sampler="episodes")


def test_gradient_clipping_by_algorithm_clips_only_the_named_modules():
    crail, transitions, _ = _setup(["sac-nn", "dpg-nn", "dpg-rbf"], max_grad_norm={"dpg": 1e-3, "dpg-rbf": None})
    assert [m.max_grad_norm for m in crail.modules.values()] == [None, 1e-3, None]
    batch = transitions.sample()
    dpg = crail.modules["dpg_nn"]
    # the norm before clipping, by hand: the same loss's gradient on a copy of the module
    ref = copy.deepcopy(dpg.loss)
    b = crail.add_bc_targets(batch, "transitions")
    terms = ref(b)
    sum(terms[k] for k in dpg.terms(terms)).backward()
    by_hand = torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in ref.parameters() if p.grad is not None]))
    out = crail.update_module("dpg_nn", b)
    torch.testing.assert_close(out["grad_norm"], by_hand)
    assert out["grad_clipped"] == 1.0
    # the clipped gradient has the bound's norm
    clipped = torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in dpg.loss.parameters() if p.grad is not None]))
    torch.testing.assert_close(clipped, torch.tensor(1e-3), rtol=1e-4, atol=0)
    assert "grad_norm" not in crail.update_module("sac_nn", b).keys()


def test_bad_gradient_clipping_names_the_key_and_the_choices():
    with pytest.raises(ValueError, match=r"Unknown keys in max_grad_norm: \['dqn'\].*'sac'"):
        _setup(["sac-nn"], max_grad_norm={"dqn": 1.0})
    with pytest.raises(ValueError, match=r"max_grad_norm\['sac'\] must be a number > 0 or None.*-1"):
        _setup(["sac-nn"], max_grad_norm={"sac": -1})


def test_episodic_ratios_use_the_density_of_the_module_chosen_for_the_episode():
    # Alg. 2: one module acts for a whole episode, so given that choice the behaviour density of a
    # window is pi_selected; a module's own windows then have log rho = 0 exactly at every step
    env = make_env("halfcheetah", seed=0, max_episode_steps=2 * T)
    obs_dim, spec = env.observation_spec["observation"].shape[-1], env.full_action_spec["action"]
    crail = CRAIL.build(["reinforce-base", "reinforce-rbf"], obs_dim, spec, mode="episodic", seq_len=T, beta=0.0)
    assert all(m.loss.tensor_keys.behaviour_log_prob == "selected_log_prob" for m in crail.modules.values())
    stepwise = CRAIL.build(["reinforce-base"], obs_dim, spec, seq_len=T)
    assert stepwise.modules["reinforce_base"].loss.tensor_keys.behaviour_log_prob == "action_log_prob"
    env.append_transform(crail.mixture.make_tensordict_primer())
    collector = Collector(env, crail.mixture, frames_per_batch=8 * T, total_frames=8 * T)
    data = next(iter(collector))
    collector.shutdown()
    component = data[crail.mixture.component_key]
    for i, m in enumerate(crail.modules.values()):
        own = component == i
        assert own.any() and (~own).any()
        log_pi = m.actor.log_density(data, data["action"])
        log_rho = log_pi - data["selected_log_prob"]
        assert log_rho[own].abs().max() < 1e-4  # pi_i / pi_i, by hand
        assert (log_rho[~own] != 0).all()


def test_device_places_every_network_optimiser_and_storage():
    # the code path of device="cuda", run on the CPU: every tensor of the learner and of the storage
    # is created on, or moved to, the device asked for
    env = make_env("halfcheetah", seed=0)
    obs_dim, spec = env.observation_spec["observation"].shape[-1], env.full_action_spec["action"]
    device = torch.device("cpu")
    crail = CRAIL.build(["sac-rbf", "dpg-nn", "reinforce-base"], obs_dim, spec, seq_len=T, device=device,
                        fixed={"sine": FixedPolicy(lambda obs: torch.sin(obs[..., :6]), spec)})
    for m in crail.modules.values():
        assert {p.device for p in m.loss.parameters()} | {b.device for b in m.loss.buffers()} == {device}
    transitions, sequences = make_replay_buffers(100, 8, 2, T, device=device, sequence_sampler="window")
    assert transitions.storage.device == device
    collector = Collector(env, crail.mixture, frames_per_batch=2 * T, total_frames=2 * T,
                          env_device="cpu", policy_device=device, storing_device=device)
    for data in collector:
        transitions.extend(data.reshape(-1))
    collector.shutdown()
    out = crail.update(transitions.sample(), sample_sequences(sequences))
    assert set(out) == {"sac_rbf", "dpg_nn", "reinforce_base", "sine"}
    assert all(m.optimizer.state for m in crail.modules.values())
    assert {s["exp_avg"].device for m in crail.modules.values() for s in m.optimizer.state.values()} == {device}


def test_sample_batches_draws_what_the_modules_train_on():
    """SAC and DPG alone train on transitions: no sequence batch is drawn; with REINFORCE a batch of K sequences
    of T steps is; windows only from a window view, as its own batch."""
    crail, transitions, sequences = _setup(["sac-rbf", "dpg-nn"])
    t, s, w = crail.sample_batches(transitions, sequences)
    assert t.batch_size == torch.Size([32]) and s is None and w is None
    crail, transitions, sequences = _setup(["sac-rbf", "reinforce-base"])
    _, windows = make_replay_buffers(1000, 8, 2, T, sequence_sampler="window")
    windows.extend(transitions.storage[: len(transitions)])
    t, s, w = crail.sample_batches(transitions, sequences, windows)
    assert t.batch_size == torch.Size([32]) and s.numel() == 2 * T and w.numel() == 2 * T
    crail, transitions, sequences = _setup(["reinforce-base"])
    assert crail.sample_batches(transitions, sequences)[0] is None  # no module trains on transitions
    out = crail.update(*crail.sample_batches(transitions, sequences))
    assert set(out) == {"reinforce_base"}
