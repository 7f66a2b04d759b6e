"""The public API without traps: assignable behaviour policy, one wiring helper, value estimators,
a schedulable bc_coef that checkpoints keep."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.objectives import ValueEstimators

from crail_torchrl.learner import CRAIL, make_mixture
from crail_torchrl.modules import MixtureActor, make_actor, make_critic
from crail_torchrl.objectives import DDPGBCLoss, ISReinforceLoss, SACBCLoss, add_bc_targets

OBS, ACT = 5, 3
SPEC = Bounded(-1.0, 1.0, (ACT,))


def losses(bc_coef=0.1):
    return {
        "sac": SACBCLoss(make_actor("RBF", "stochastic", OBS, SPEC), make_critic("RBF", "Q", OBS, ACT),
                         make_critic("RBF", "V", OBS), bc_coef=bc_coef),
        "dpg": DDPGBCLoss(make_actor("RBF", "deterministic", OBS, SPEC), make_critic("RBF", "Q", OBS, ACT), bc_coef=bc_coef),
        "reinforce": ISReinforceLoss(make_actor("RBF", "stochastic", OBS, SPEC), make_critic("RBF", "V", OBS), bc_coef=bc_coef),
    }


def batch_for(name):
    if name != "reinforce":
        return transitions()
    td = transitions().reshape(2, 8)
    td["action_log_prob"] = torch.randn(2, 8)
    return td


def transitions(n=16):
    return TensorDict({
        "observation": torch.randn(n, OBS), "action": torch.rand(n, ACT) * 1.8 - 0.9,
        ("next", "observation"): torch.randn(n, OBS), ("next", "reward"): torch.randn(n, 1),
        ("next", "done"): torch.zeros(n, 1, dtype=torch.bool), ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
    }, [n])


def test_a_loss_reads_its_bc_targets_and_add_bc_targets_draws_them():
    ls = losses()
    sac, other = ls["sac"], ls["reinforce"]
    mixture = MixtureActor([other.actor_network], [other.state_value_network()])
    with pytest.raises(KeyError, match=r"SACBCLoss: bc_coef=0.1.* > 0 needs BC targets under 'bc_action'.*add_bc_targets"):
        sac(transitions())
    batch = transitions()
    torch.manual_seed(3)
    with_targets = add_bc_targets(batch, mixture, keys=sac.tensor_keys)
    assert "bc_action" not in batch.keys()  # the input batch is not written to
    # the targets are the mixture's own draws: the same seed, the same actions and densities
    torch.manual_seed(3)
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    with set_exploration_type(ExplorationType.RANDOM):
        direct = mixture(batch.select("observation").clone())
    torch.testing.assert_close(with_targets["bc_action"], direct["action"])
    torch.testing.assert_close(with_targets["bc_action_log_prob"], direct["action_log_prob"])
    out = sac(with_targets)
    torch.testing.assert_close(out["bc_kl"], (direct["action_log_prob"] - sac.actor_network.log_density(
        batch, direct["action"])).mean(), rtol=1e-5, atol=1e-5)
    picked = add_bc_targets(batch, mixture, max_states=5)
    assert picked["bc_mask"].sum() == 5 and (picked["bc_action"][~picked["bc_mask"]] == 0).all()
    with pytest.raises(TypeError, match="BC targets come from a TensorDict policy"):
        add_bc_targets(batch, "mixture")


@pytest.mark.parametrize("order", ["losses_first", "loss_after_the_mixture"])
def test_make_mixture_wires_both_ways_in_either_order(order):
    ls = losses()
    late = ls.pop("reinforce") if order == "loss_after_the_mixture" else None
    mixture = make_mixture(ls, beta=0.05)
    assert mixture.names == list(ls) and mixture.beta == 0.05
    if late is not None:  # a loss built after the mixture reads the same targets
        late = ISReinforceLoss(make_actor("RBF", "stochastic", OBS, SPEC), make_critic("RBF", "V", OBS), bc_coef=0.1)
        seq = add_bc_targets(batch_for("reinforce"), mixture.as_stepwise(), keys=late.tensor_keys)
        assert torch.isfinite(late(seq)["loss_bc"])
    # V_i come from the losses' own (trained) parameters: a change of the loss shows in the weights
    td = TensorDict({"observation": torch.randn(4, OBS)}, [4])
    before = mixture.state_values(td)
    with torch.no_grad():
        for p in ls["sac"].value_network_params.values(True, True):
            p.add_(1.0)
    assert not torch.allclose(before[..., 0], mixture.state_values(td)[..., 0])
    for name, loss in ls.items():
        assert torch.isfinite(loss(add_bc_targets(batch_for(name), mixture.as_stepwise(), keys=loss.tensor_keys))["loss_bc"])
    others = losses()
    episodic = make_mixture(others, mode="episodic")  # the BC target is pi_bar at each state: its stepwise view
    assert episodic.mode == "episodic" and episodic.as_stepwise().mode == "stepwise"
    with pytest.raises(TypeError, match="loss 'x' .* has no actor_network"):
        make_mixture({"x": torch.nn.Linear(2, 2)})


def test_reinforce_make_value_estimator_sets_gamma_or_says_why_not():
    loss = losses()["reinforce"]
    assert loss.make_value_estimator(gamma=0.9) is loss and loss.gamma == 0.9
    assert loss.make_value_estimator(ValueEstimators.TD1, gamma=0.95).gamma == 0.95
    for other in (ValueEstimators.TD0, ValueEstimators.TDLambda, ValueEstimators.GAE):
        with pytest.raises(NotImplementedError, match=r"importance-weighted Monte Carlo returns .*valid: \[ValueEstimators.TD1\]"):
            loss.make_value_estimator(other)
    with pytest.raises(TypeError, match=r"unknown arguments \['lmbda'\]"):
        loss.make_value_estimator(lmbda=0.9)
    with pytest.raises(ValueError, match="gamma must be in"):
        loss.make_value_estimator(gamma=2.0)


@pytest.mark.parametrize("name", ["sac", "dpg", "reinforce"])
def test_bc_coef_is_a_schedulable_buffer_saved_with_the_state(name):
    loss = losses()[name]
    assert "bc_coef" in dict(loss.named_buffers()) and "bc_coef" in type(loss)._schedulable_buffers
    buffer = loss.bc_coef
    loss.bc_coef = 0.25  # torchrl's convention: in place, device and dtype kept
    assert loss.bc_coef is buffer and loss.bc_coef.item() == 0.25 and loss.bc_active
    loss.bc_coef = 0
    assert not loss.bc_active and loss(batch_for(name))["loss_bc"] == 0  # no behaviour policy needed at 0
    with pytest.raises(ValueError, match="bc_coef must be a finite number >= 0, got -1"):
        loss.bc_coef = -1.0
    loss.bc_coef = 0.5
    state = loss.state_dict()
    assert state["bc_coef"].item() == 0.5
    fresh = losses(bc_coef=0.0)[name]
    assert not fresh.bc_active
    fresh.load_state_dict(state)
    assert fresh.bc_coef.item() == 0.5 and fresh.bc_active


def test_the_learner_checkpoint_restores_a_scheduled_bc_coef():
    crail = CRAIL.build(["sac-rbf", "reinforce-rbf"], OBS, SPEC, bc_coef=0.1)
    crail.bc_coef = 0.02  # a schedule lowered eta during training
    fresh = CRAIL.build(["sac-rbf", "reinforce-rbf"], OBS, SPEC, bc_coef=0.1)
    fresh.load_state_dict(crail.state_dict())
    assert fresh.bc_coef == pytest.approx(0.02)
    assert all(m.loss.bc_coef.item() == pytest.approx(0.02) for m in fresh.modules.values())


def test_a_state_dict_from_before_bc_coef_was_saved_still_loads():
    loss = losses(bc_coef=0.3)["sac"]
    state = {k: v for k, v in loss.state_dict().items() if k != "bc_coef"}
    fresh = losses(bc_coef=0.1)["sac"]
    fresh.load_state_dict(state)  # strict: bc_coef keeps the value it was built with
    assert fresh.bc_coef.item() == pytest.approx(0.1) and fresh.bc_active
