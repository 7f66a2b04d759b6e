"""One replay storage D, two views of it: random transitions and sequences of length T."""
from __future__ import annotations

from typing import Any

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler, SliceSampler

from crail_torchrl.learner.window_sampler import EpisodeWindowSampler
from crail_torchrl.utils import check_finite

__all__ = ["CheckedReplayBuffer", "SEQUENCE_SAMPLERS", "make_replay_buffers", "make_window_buffer", "sample_sequences"]


SEQUENCE_SAMPLERS = ("slice", "window")


class CheckedReplayBuffer(TensorDictReplayBuffer):
    """A ``TensorDictReplayBuffer`` that refuses non-finite data where it enters.

    ``add`` and ``extend`` check every floating-point entry of the data
    (observations, actions, rewards, log-probabilities) before writing it and
    raise :class:`~crail_torchrl.utils.NonFiniteInputError` naming the entry;
    nothing is stored then. One device synchronisation per call, outside any
    update step, so the losses trained from this buffer need not check again.
    """

    def _check(self, data: TensorDictBase) -> None:
        check_finite(dict(data.items(True, True)), f"{type(self).__name__}.extend")

    def add(self, data: TensorDictBase) -> int:
        self._check(data)
        return super().add(data)

    def extend(self, data: TensorDictBase, *args: Any, **kwargs: Any) -> torch.Tensor:
        self._check(data)
        return super().extend(data, *args, **kwargs)


def make_replay_buffers(
    capacity: int,
    batch_size: int,
    num_sequences: int,
    seq_len: int,
    *,
    traj_key: NestedKey = ("collector", "traj_ids"),
    sequence_sampler: str = "slice",
    device: torch.device | str | None = None,
    num_envs: int = 1,
    steps_per_env: int | None = None,
) -> tuple[TensorDictReplayBuffer, TensorDictReplayBuffer]:
    """Two :class:`CheckedReplayBuffer` s (``TensorDictReplayBuffer`` s that refuse NaN and inf) over one
    ``LazyTensorStorage``.

    Extend either one (they share the storage); sample transitions for SAC
    and DPG from the first and ``num_sequences`` sequences of ``seq_len``
    consecutive steps of one trajectory (a flat batch of
    ``num_sequences * seq_len``) for REINFORCE from the second.

    Args:
        capacity (int): the storage size (transitions).
        batch_size (int): transitions per sample.
        num_sequences (int): K, sequences per sample.
        seq_len (int): T.

    Keyword Args:
        traj_key: the trajectory id written by torchrl's collectors.
        sequence_sampler (str): ``"slice"``: torchrl's ``SliceSampler``,
            T steps inside one trajectory (none until some episode lasts T
            steps). ``"window"``: :class:`EpisodeWindowSampler`, T steps from
            any start, running past the episode's end (masked by the loss):
            for tasks whose episodes end early.
        device: where the storage lives (``LazyTensorStorage(device=)``);
            samples come out on it. Defaults to ``None``: the device of the
            first data written.
        num_envs (int): envs whose steps every write interleaves (a collector
            batch ``[num_envs, steps_per_env]``, flattened): the window
            sampler then follows one env per sequence. Needs
            ``sequence_sampler="window"`` when above 1. Defaults to 1.
        steps_per_env (int, optional): steps of one env per write
            (``frames_per_batch / num_envs``); needed when ``num_envs > 1``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from crail_torchrl.learner import make_replay_buffers
        >>> transitions, sequences = make_replay_buffers(100, 8, 2, 5)
        >>> data = TensorDict({"x": torch.arange(20.), ("collector", "traj_ids"): torch.arange(20) // 10}, [20])
        >>> _ = transitions.extend(data)
        >>> len(sequences), sequences.sample().shape
        (20, torch.Size([10]))
    """
    for name, value in (("capacity", capacity), ("batch_size", batch_size), ("num_sequences", num_sequences), ("seq_len", seq_len)):
        if int(value) < 1:
            raise ValueError(f"{name} must be >= 1, got {value!r}.")
    if sequence_sampler not in SEQUENCE_SAMPLERS:
        raise ValueError(f"Unknown sequence_sampler {sequence_sampler!r}; valid samplers: {list(SEQUENCE_SAMPLERS)}.")
    if num_envs > 1 and sequence_sampler != "window":
        raise ValueError(
            f"num_envs={num_envs} interleaves the envs' steps in the storage, which sequence_sampler={sequence_sampler!r} "
            "reads as one trajectory; use sequence_sampler='window', which follows one env per sequence.")
    if num_envs > 1 and (steps_per_env is None or capacity % (num_envs * steps_per_env)):
        raise ValueError(
            f"with num_envs={num_envs}, capacity={capacity} must be a multiple of num_envs * steps_per_env "
            f"(steps_per_env={steps_per_env}: the frames of one collector batch), so that every env keeps its "
            "place in the storage when it wraps.")
    storage = LazyTensorStorage(capacity, device="auto" if device is None else device)
    transitions = CheckedReplayBuffer(storage=storage, sampler=RandomSampler(), batch_size=batch_size)
    if sequence_sampler == "slice":
        sampler = SliceSampler(slice_len=seq_len, traj_key=traj_key, strict_length=True)
    else:
        sampler = EpisodeWindowSampler(seq_len, traj_key=traj_key, num_envs=num_envs, steps_per_env=steps_per_env)
    sequences = CheckedReplayBuffer(storage=storage, sampler=sampler, batch_size=num_sequences * seq_len)
    return transitions, sequences


def make_window_buffer(
    transitions: TensorDictReplayBuffer,
    window_len: int,
    windows: int,
    *,
    traj_key: NestedKey = ("collector", "traj_ids"),
    num_envs: int = 1,
    steps_per_env: int | None = None,
    recent: int = 0,
) -> CheckedReplayBuffer:
    """A third view of ``transitions``' storage: ``windows`` windows of ``window_len`` consecutive steps per
    sample (``EpisodeWindowSampler``, flat ``windows * window_len``), for an n-step target such as the arbiter's
    (``ArbiterLoss(n_steps=window_len)``, ``CRAIL.update(windows=...)``). ``num_envs`` and ``steps_per_env`` as
    in :func:`make_replay_buffers`; ``recent > 0`` starts every window among the last ``recent`` stored steps
    (``EpisodeWindowSampler``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from crail_torchrl.learner import make_replay_buffers, make_window_buffer, sample_sequences
        >>> transitions, _ = make_replay_buffers(100, 8, 2, 5)
        >>> windows = make_window_buffer(transitions, 4, 3)
        >>> _ = transitions.extend(TensorDict({"x": torch.arange(20.), ("collector", "traj_ids"): torch.zeros(20, dtype=torch.long),
        ...                                    ("next", "done"): torch.zeros(20, 1, dtype=torch.bool)}, [20]))
        >>> sample_sequences(windows).reshape(3, 4)["x"].diff(dim=-1).eq(1).all().item()
        True
    """
    for name, value in (("window_len", window_len), ("windows", windows)):
        if int(value) < 1:
            raise ValueError(f"{name} must be >= 1, got {value!r}.")
    sampler = EpisodeWindowSampler(window_len, traj_key=traj_key, num_envs=num_envs, steps_per_env=steps_per_env,
                                   recent=recent)
    return CheckedReplayBuffer(storage=transitions.storage, sampler=sampler, batch_size=windows * window_len)


def sample_sequences(sequences: TensorDictReplayBuffer) -> TensorDictBase | None:
    """A batch of sequences, or ``None`` while the storage cannot serve one: fewer than
    ``batch_size`` steps or no trajectory of ``slice_len`` steps yet for the slice sampler,
    fewer than T steps for the window sampler (REINFORCE then waits; SAC and DPG go on).

    Examples:
        >>> from crail_torchrl.learner import make_replay_buffers, sample_sequences
        >>> _, sequences = make_replay_buffers(100, 8, 2, 5)
        >>> sample_sequences(sequences) is None
        True
    """
    if len(sequences) < sequences.batch_size and not isinstance(sequences.sampler, EpisodeWindowSampler):
        return None  # windows are drawn with replacement: T stored steps are enough
    try:
        return sequences.sample()
    except RuntimeError:  # no trajectory holds T steps yet
        return None
