"""Bad batches and bad values get errors that name the key or tensor and the module; nothing changes."""
import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded

from crail_torchrl.learner import CRAIL, make_replay_buffers
from crail_torchrl.modules import MixtureActor, make_actor, make_critic
from crail_torchrl.objectives import DDPGBCLoss, ISReinforceLoss, SACBCLoss
from crail_torchrl.utils import NonFiniteInputError

OBS, ACT = 5, 3
SPEC = Bounded(-1.0, 1.0, (ACT,))
NAMES = {"sac": "SACBCLoss", "sac2": "SACBCLoss", "ddpg": "DDPGBCLoss", "reinforce": "ISReinforceLoss"}


class MatmulCount(TorchDispatchMode):
    """Counts the matrix products dispatched while active (every network layer is one)."""

    count = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func.__name__.split(".")[0] in ("mm", "addmm", "bmm", "matmul", "linear"):
            self.count += 1
        return func(*args, **(kwargs or {}))


def make(cls):
    if cls == "sac":
        return SACBCLoss(make_actor("RBF", "stochastic", OBS, SPEC), make_critic("RBF", "Q", OBS, ACT), make_critic("RBF", "V", OBS))
    if cls == "sac2":
        return SACBCLoss(make_actor("NN", "state_dependent", OBS, SPEC), make_critic("NN", "Q", OBS, ACT), num_qvalue_nets=2)
    if cls == "ddpg":
        return DDPGBCLoss(make_actor("RBF", "deterministic", OBS, SPEC), make_critic("RBF", "Q", OBS, ACT))
    return ISReinforceLoss(make_actor("RBF", "stochastic", OBS, SPEC), make_critic("RBF", "V", OBS))


def batch(cls, n=8):
    shape = [2, 4] if cls == "reinforce" else [n]
    return TensorDict({
        "observation": torch.randn(*shape, OBS), "action": torch.rand(*shape, ACT) * 1.8 - 0.9,
        "action_log_prob": torch.randn(*shape), ("next", "observation"): torch.randn(*shape, OBS),
        ("next", "reward"): torch.randn(*shape, 1), ("next", "done"): torch.zeros(*shape, 1, dtype=torch.bool),
        ("next", "terminated"): torch.zeros(*shape, 1, dtype=torch.bool),
    }, shape)


@pytest.mark.parametrize("cls", ["sac", "sac2", "ddpg", "reinforce"])
def test_every_required_key_missing_is_named_with_the_loss(cls):
    loss = make(cls)
    data = batch(cls)
    loss(data)  # complete: runs
    assert loss.required_keys()
    for key in loss.required_keys():
        with pytest.raises(KeyError, match=rf"^{NAMES[cls]} needs {key!r}".replace("(", r"\(").replace(")", r"\)")):
            loss(data.exclude(key))


@pytest.mark.parametrize("cls", ["sac", "sac2", "ddpg", "reinforce"])
@pytest.mark.parametrize("key", ["observation", "action", ("next", "reward"), ("next", "observation")])
def test_a_non_finite_input_is_named_before_anything_is_computed(cls, key):
    loss = make(cls)
    data = batch(cls)
    data.get(key).view(-1)[0] = float("nan")
    message = rf"^{NAMES[cls]}: {key!r} holds 1 non-finite".replace("(", r"\(").replace(")", r"\)")
    with MatmulCount() as failing:
        with pytest.raises(NonFiniteInputError, match=message):
            loss(data)
    assert failing.count == 0  # named before any network ran
    with MatmulCount() as good:
        loss(batch(cls))
    assert good.count > 0  # the count does see the networks of a forward


def test_the_replay_buffer_refuses_non_finite_frames_and_stores_nothing():
    transitions, sequences = make_replay_buffers(100, 4, 1, 2)
    data = batch("sac")
    data["next", "reward"][3] = float("inf")
    for buffer in (transitions, sequences):
        with pytest.raises(NonFiniteInputError, match=r"CheckedReplayBuffer.extend: \('next', 'reward'\) holds 1"):
            buffer.extend(data)
        with pytest.raises(NonFiniteInputError, match="CheckedReplayBuffer.extend: .*'reward'"):
            buffer.add(data[3])
    assert len(transitions) == 0
    transitions.extend(batch("sac"))
    assert len(transitions) == 8


def test_the_learner_stops_a_nan_state_before_any_parameter_changes():
    crail = CRAIL.build(["sac-rbf", "dpg-rbf"], OBS, SPEC, bc_coef=0.1)
    transitions, _ = make_replay_buffers(100, 8, 1, 2)
    data = batch("sac")
    data["observation"][0, 0] = float("nan")
    with pytest.raises(NonFiniteInputError, match="'observation'"):
        transitions.extend(data)  # where data enters the learner
    with pytest.raises(NonFiniteInputError, match=r"^MixtureActor: 'observation' holds 1 non-finite"):
        crail.mixture(data.select("observation"))  # where the collector calls the behaviour policy


def test_mixture_components_whose_specs_disagree_are_an_error():
    actor = make_actor("RBF", "stochastic", OBS, SPEC)
    values = [make_critic("RBF", "V", OBS), make_critic("RBF", "V", OBS)]
    other = {
        "shape": Bounded(-1.0, 1.0, (ACT + 1,)),
        "bounds": Bounded(-2.0, 2.0, (ACT,)),
        "dtype": Bounded(-1.0, 1.0, (ACT,), dtype=torch.float64),
        "class": Unbounded((ACT,)),
    }
    for spec in other.values():
        second = make_actor("RBF", "stochastic", OBS, SPEC)
        second.spec = Composite(action=spec)
        with pytest.raises(ValueError, match=r"action specs disagree: .*'a' has BoundedContinuous\(shape=\(3,\).*'b' has"):
            MixtureActor([actor, second], values, names=["a", "b"])
