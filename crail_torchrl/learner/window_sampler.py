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

    **Several envs.** A collector over ``num_envs`` envs yields batches of
    shape ``[num_envs, steps_per_env]``; flattened into the storage, each
    batch holds one block of ``steps_per_env`` consecutive steps per env,
    env after env. A window then follows one env: its step ``j`` after
    env-time ``tau`` of env ``e`` is at storage index
    ``((tau + j) // steps_per_env) * B + e * steps_per_env + (tau + j) % steps_per_env``,
    with ``B = num_envs * steps_per_env`` the frames of a batch. Every write
    must be a whole batch of that layout, and the capacity a multiple of
    ``B``. With one env this is the storage order itself.

    Args:
        seq_len (int): T.

    Keyword Args:
        traj_key: the trajectory id written by torchrl's collectors.
        done_key: the done flag of a step.
        max_tries (int): redraws of rejected windows before giving up.
        num_envs (int): envs whose steps each write interleaves, in blocks. Defaults to 1.
        steps_per_env (int, optional): the steps of one env in each write
            (``frames_per_batch / num_envs``); needed when ``num_envs > 1``.
        recent (int): ``0`` (the default): windows start anywhere in the storage; ``R > 0``: each window
            starts among the last ``R`` stored steps (``R / num_envs`` of each env; the last ``T`` while
            fewer than ``T`` are that recent), so that an n-step return, which is the return of whatever
            policy acted, comes from the recent policies. Only while the storage has not wrapped (its
            newest step is then its last one); a full storage is a ``RuntimeError``.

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
                 max_tries: int = 100, num_envs: int = 1, steps_per_env: int | None = None, recent: int = 0) -> None:
        super().__init__()
        if int(recent) < 0:
            raise ValueError(f"recent must be >= 0 (0: the whole storage), got {recent!r}.")
        if int(seq_len) < 1:
            raise ValueError(f"seq_len must be >= 1, got {seq_len!r}.")
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs!r}.")
        if num_envs > 1 and (steps_per_env is None or int(steps_per_env) < 1):
            raise ValueError(f"num_envs={num_envs} needs steps_per_env >= 1 (frames_per_batch / num_envs), got {steps_per_env!r}.")
        self.seq_len = int(seq_len)
        self.traj_key, self.done_key, self.max_tries = traj_key, done_key, int(max_tries)
        self.num_envs = int(num_envs)
        self.steps_per_env = int(steps_per_env) if num_envs > 1 and steps_per_env is not None else None
        self.recent = int(recent)

    def window_index(self, env: torch.Tensor, env_time: torch.Tensor) -> torch.Tensor:
        """The storage index of step ``env_time`` of env ``env`` (before the wrap at the capacity)."""
        if self.steps_per_env is None:
            return env_time
        b = self.steps_per_env
        return (env_time // b) * (self.num_envs * b) + env * b + env_time % b

    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        T = self.seq_len
        if batch_size % T:
            raise ValueError(f"batch_size={batch_size} must be a multiple of seq_len={T}.")
        n, capacity = len(storage), storage.max_size
        full = n >= capacity
        per_batch = self.num_envs * (self.steps_per_env or 1)
        if capacity % per_batch or n % per_batch:
            raise RuntimeError(
                f"with num_envs={self.num_envs} blocks of steps_per_env={self.steps_per_env}, the capacity ({capacity}) "
                f"and the stored steps ({n}) must be multiples of {per_batch}: write whole collector batches.")
        length = n // self.num_envs  # steps stored per env
        if length < T:
            raise RuntimeError(f"the storage holds {length} steps per env, fewer than seq_len={T}.")
        low, high = 0, (length if full else length - T + 1)  # window starts: low <= start < high
        if self.recent:
            if full:
                raise RuntimeError(f"recent={self.recent}: the storage is full ({capacity} steps) and has wrapped, so "
                                   "its newest steps are not its last ones; give it a capacity of at least the run's frames.")
            low = max(0, min(length - -(-self.recent // self.num_envs), length - T))
        k = batch_size // T
        offsets = torch.arange(T)
        index = torch.empty(k, T, dtype=torch.long)
        todo = torch.arange(k)
        for _ in range(self.max_tries):
            starts = torch.randint(low, high, (len(todo),))
            envs = torch.zeros_like(starts) if self.num_envs == 1 else torch.randint(self.num_envs, (len(todo),))
            candidate = self.window_index(envs[:, None], starts[:, None] + offsets) % capacity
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
