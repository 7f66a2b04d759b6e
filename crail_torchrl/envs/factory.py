"""One factory for the paper's tasks on Gymnasium MuJoCo and dm_control.

``make_env("halfcheetah", backend="dm_control")`` and
``make_env("halfcheetah")`` give the same interface: a flat float32
``"observation"``, a float32 action bounded in [-1, 1], and the usual
bookkeeping transforms (``InitTracker``, ``StepCounter``, ``RewardSum``).
"""
from __future__ import annotations

import warnings
from typing import Any

import torch
from torchrl.envs import (
    ActionScaling,
    CatTensors,
    Compose,
    DMControlEnv,
    DoubleToFloat,
    GymEnv,
    InitTracker,
    RewardSum,
    StepCounter,
    Transform,
    TransformedEnv,
)

__all__ = ["BACKENDS", "TASK_FAMILIES", "make_env", "resolve_task"]

BACKENDS = ("gymnasium", "dm_control")

# The paper's four task families (section 4.1, Table 1) and their
# counterparts on each backend. The paper used gym v2; we use v5 (docs/envs.md).
TASK_FAMILIES: dict[str, dict[str, str]] = {
    "hopper": {"gymnasium": "Hopper-v5", "dm_control": "hopper-hop"},
    "halfcheetah": {"gymnasium": "HalfCheetah-v5", "dm_control": "cheetah-run"},
    "walker2d": {"gymnasium": "Walker2d-v5", "dm_control": "walker-walk"},
    "ant": {"gymnasium": "Ant-v5", "dm_control": "quadruped-run"},
}


def resolve_task(task: str, backend: str = "gymnasium") -> str:
    """Maps a family name or a raw id to the id of ``backend``.

    A raw id of either backend is accepted, so ``resolve_task("cheetah-run",
    "gymnasium")`` returns ``"HalfCheetah-v5"``: switching backends is one
    argument.

    Raises:
        ValueError: for an unknown backend or task; the message lists the
            valid names.
    """
    if backend not in BACKENDS:
        raise ValueError(f"Unknown backend {backend!r}; valid backends: {list(BACKENDS)}.")
    if not isinstance(task, str):
        raise ValueError(f"task must be a string, got {task!r}.")
    key = task.lower()
    if key in TASK_FAMILIES:
        return TASK_FAMILIES[key][backend]
    for family in TASK_FAMILIES.values():
        if task in family.values():
            return family[backend]
    valid = list(TASK_FAMILIES) + [i for f in TASK_FAMILIES.values() for i in f.values()]
    raise ValueError(f"Unknown task {task!r}; valid tasks: {valid}.")


def _base_env(task_id: str, backend: str, device: torch.device | str, **options: Any) -> GymEnv | DMControlEnv:
    if backend == "gymnasium":
        return GymEnv(task_id, device=device, **options)
    domain, name = task_id.split("-", 1)
    return DMControlEnv(domain, name, device=device, **options)


def make_env(
    task: str,
    backend: str = "gymnasium",
    seed: int | None = None,
    *,
    device: torch.device | str = "cpu",
    max_episode_steps: int | None = None,
    transform: Transform | None = None,
    **options: Any,
) -> TransformedEnv:
    """Builds a TorchRL env for one of the paper's tasks.

    Args:
        task (str): a family name (``"hopper"``, ``"halfcheetah"``,
            ``"walker2d"``, ``"ant"``) or a raw id of either backend
            (``"HalfCheetah-v5"``, ``"cheetah-run"``).
        backend (str): ``"gymnasium"`` (default) or ``"dm_control"``.
        seed (int, optional): seeds the env.

    Keyword Args:
        device: the env's device. Defaults to ``"cpu"``.
        max_episode_steps (int, optional): truncates episodes after this
            many steps (``StepCounter(max_steps=...)``). The backends' own
            limits (1000 steps for all eight tasks) still apply.
        transform (Transform, optional): appended last, e.g. a mixture's
            ``make_tensordict_primer()`` (its state per env). Give each env
            its own (``.clone()``). ``functools.partial(make_env, ...,
            transform=...)`` pickles, so it can make the envs of collector
            worker processes.
        **options: passed to ``GymEnv`` or ``DMControlEnv``
            (for example ``frame_skip``).

    Returns:
        a ``TransformedEnv`` with a float32 ``"observation"`` of shape
        ``[obs_dim]``, a float32 action spec bounded in [-1, 1], and the
        entries ``"is_init"``, ``"step_count"`` and ``"episode_reward"``.

    Examples:
        >>> from crail_torchrl.envs import make_env
        >>> env = make_env("halfcheetah", backend="dm_control", seed=0)
        >>> env.observation_spec["observation"].shape
        torch.Size([17])
        >>> td = env.rollout(3)
        >>> td["next", "episode_reward"].shape
        torch.Size([3, 1])
    """
    task_id = resolve_task(task, backend)
    with warnings.catch_warnings():
        # MuJoCo 4 warns about a deprecated compiler attribute in the
        # shipped XML of some tasks; it is not ours to fix.
        warnings.filterwarnings("ignore", message=".*settotalmass.*")
        base = _base_env(task_id, backend, device, **options)
    transforms = []
    if backend == "dm_control":
        obs_keys = [k for k in base.observation_spec.keys(True, True)]
        transforms.append(CatTensors(in_keys=obs_keys, out_key="observation", del_keys=True))
    transforms.append(DoubleToFloat())
    space = base.action_spec.space
    if not (torch.all(space.low == -1) and torch.all(space.high == 1)):
        # e.g. quadruped-run: some actuators range over [-1, 1.1].
        transforms.append(ActionScaling())
    transforms += [InitTracker(), StepCounter(max_steps=max_episode_steps), RewardSum()]
    env = TransformedEnv(base, Compose(*transforms))
    if transform is not None:
        env.append_transform(transform)
    if seed is not None:
        env.set_seed(seed)
    env.task_id = task_id
    env.backend = backend
    return env
