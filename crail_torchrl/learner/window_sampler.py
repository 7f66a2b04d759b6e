"""Sequences of T consecutive steps that may run past the end of their episode."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from tensordict import NestedKey
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage

__all__ = ["EpisodeWindowSampler"]


class EpisodeWindowSampler(Sampler):
    """Samples K windows of T consecutive storage steps, each from a random start.

    torchrl's ``SliceSampler(strict_length=True)`` only returns slices that
    fit inside one trajectory, so on tasks whose episodes end early (Hopper,
    Walker2d, Ant fall over) no sequence of T = 300 steps may exist for a
    long time and REINFORCE never trains. The paper's h (Eq. 3) is an
    episode of at most T steps. A window here starts at any stored step and
    may run past its episode's end; :class:`~crail_torchrl.objectives.ISReinforceLoss`
    masks every step after the first ``("next", "done")``, so only the
    episode's own steps count.

    A window is rejected (and drawn again) if the trajectory id changes
    before the first done: this is the write cursor of a full circular
    storage, where the newest step meets the oldest one, or a resumed run.

    Args:
        seq_len (int): T.

    Keyword Args:
        traj_key: the trajectory id written by torchrl's collectors.
        done_key: the done flag of a step.
        max_tries (int): redraws of rejected windows before giving up.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from crail_torchrl.learner import EpisodeWindowSampler
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), sampler=EpisodeWindowSampler(5), batch_size=10)
        >>> done = torch.zeros(20, 1, dtype=torch.bool); done[3::4] = True  # episodes of 4 steps < T = 5
        >>> _ = rb.extend(TensorDict({"x": torch.arange(20.), ("collector", "traj_ids"): torch.arange(20) // 4,
        ...                           ("next", "done"): done}, [20]))
        >>> rb.sample().reshape(2, 5)["x"].diff(dim=-1).eq(1).all().item()  # consecutive steps
        True
    """

    def __init__(self, seq_len: int, *, traj_key: NestedKey = ("collector", "traj_ids"), done_key: NestedKey = ("next", "done"),
                 max_tries: int = 100) -> None:
        super().__init__()
        if int(seq_len) < 1:
            raise ValueError(f"seq_len must be >= 1, got {seq_len!r}.")
        self.seq_len = int(seq_len)
        self.traj_key, self.done_key, self.max_tries = traj_key, done_key, int(max_tries)

    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        T = self.seq_len
        if batch_size % T:
            raise ValueError(f"batch_size={batch_size} must be a multiple of seq_len={T}.")
        n, capacity = len(storage), storage.max_size
        full = n >= capacity
        if n < T:
            raise RuntimeError(f"the storage holds {n} steps, fewer than seq_len={T}.")
        k = batch_size // T
        offsets = torch.arange(T)
        index = torch.empty(k, T, dtype=torch.long)
        todo = torch.arange(k)
        for _ in range(self.max_tries):
            starts = torch.randint(n if full else n - T + 1, (len(todo),))
            candidate = (starts[:, None] + offsets) % capacity
            data = storage[candidate.reshape(-1)]
            ids = data.get(self.traj_key).reshape(len(todo), T)
            done = data.get(self.done_key).reshape(len(todo), T)
            # first step whose trajectory differs from the window's first, and first done
            changed = ids != ids[:, :1]
            first_change = torch.where(changed.any(-1), changed.float().argmax(-1), T)
            first_done = torch.where(done.any(-1), done.float().argmax(-1), T)
            ok = (first_change == T) | (first_change > first_done)
            index[todo[ok]] = candidate[ok]
            todo = todo[~ok]
            if not len(todo):
                return index.reshape(-1), {}
        raise RuntimeError(f"no window of {T} steps without a trajectory break before its first done after {self.max_tries} tries.")

    def _empty(self) -> None:
        pass

    def dumps(self, path: str | Path) -> None:
        ...

    def loads(self, path: str | Path) -> None:
        ...

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        return
