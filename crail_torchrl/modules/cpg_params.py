"""Shipped HalfCheetah CPG parameters, for both backends.

The paper's fixed module for HalfCheetah (section 4.3) is a hand-tuned CPG.
These parameters were found by ``recipes/find_cpg_params.py`` (a
cross-entropy search on the real env, seed 0) and make the cheetah run
forward when it acts deterministically. Returns are the mean +- std over 10
full-length (1000-step) episodes of ``make_env("halfcheetah", backend,
seed=1000)``, acting deterministically; see ``docs/cpg.md``.

============================ ================== ============== =============
backend (task)               shipped CPG        zero action    uniform random
============================ ================== ============== =============
gymnasium (HalfCheetah-v5)   3284.8 +- 678.9    -0.34 +- 0.52  -298.2 +- 82.9
dm_control (cheetah-run)     134.7 +- 52.8      0.12 +- 0.06   3.69 +- 1.04
============================ ================== ============== =============

Commands (2 shared CPU cores, about 5 minutes each)::

    python recipes/find_cpg_params.py --backend gymnasium --seed 0
    python recipes/find_cpg_params.py --backend dm_control --seed 0 --search-steps 400 --search-episodes 1

The gymnasium gait is fast but open loop: in 1 of the 10 episodes the
cheetah stumbles at the start (torso pitch up to 1.9 rad), moves backward
for about 400 steps, recovers, and scores 1288; the other nine score 3116
to 3601. The dm_control episodes score 78 to 224 (rewards are in [0, 1] per
step).
"""
from __future__ import annotations

import copy
from typing import Any

from torchrl.data import Bounded
from torchrl.envs import EnvBase

from crail_torchrl.modules.cpg import HopfCPG
from crail_torchrl.modules.fixed import FixedPolicy

__all__ = ["HALFCHEETAH_CPG_PARAMS", "cpg_policy_from_params", "env_control_dt", "halfcheetah_cpg"]

# frequency in Hz; amplitude, phase (rad) and offset per joint, in the env's
# action order (bthigh, bshin, bfoot, fthigh, fshin, ffoot on both backends);
# dt is the env's control time step.
HALFCHEETAH_CPG_PARAMS: dict[str, dict] = {
    "gymnasium": {
        "frequency": 4.1045,
        "amplitude": [0.5254, 0.7027, 0.6568, 0.7492, 0.9966, 0.905],
        "phase": [-0.4738, 1.8325, -0.6477, 1.5378, 1.3977, 0.9193],
        "offset": [0.2624, 0.0551, 0.2328, -0.1067, -0.0726, 0.2672],
        "dt": 0.05,
        "gamma": 5.0,
        "mu": 1.0,
    },
    "dm_control": {
        "frequency": 2.8251,
        "amplitude": [1.3442, 0.6044, 1.058, 0.6504, 0.578, 0.6219],
        "phase": [-0.1754, 0.0587, 0.4076, 1.1031, 0.9654, -2.6744],
        "offset": [0.11, -0.0153, 0.2268, 0.1871, -0.0761, -0.0161],
        "dt": 0.01,
        "gamma": 5.0,
        "mu": 1.0,
    },
}


def cpg_policy_from_params(params: dict, *, exploration_scale: float = 0.3, **kwargs: Any) -> FixedPolicy:
    """Builds a :class:`FixedPolicy` around a :class:`HopfCPG` from a parameter dict.

    Args:
        params (dict): with keys ``"frequency"``, ``"amplitude"``, ``"phase"``,
            ``"offset"``, ``"dt"`` and optionally ``"gamma"``, ``"mu"``,
            ``"init_radius"``.

    Keyword Args:
        exploration_scale (float): pre-tanh std of the policy's exploration
            density. Defaults to 0.3.
        **kwargs: passed to :class:`FixedPolicy` (for example ``eps``).

    Examples:
        >>> from crail_torchrl.modules.cpg_params import cpg_policy_from_params
        >>> p = cpg_policy_from_params({"frequency": 2.0, "amplitude": [1.0] * 3, "phase": [0.0, 1.0, 2.0],
        ...                             "offset": [0.0] * 3, "dt": 0.05})
        >>> p.action_dim, p.controller.dt
        (3, 0.05)
    """
    missing = [k for k in ("frequency", "amplitude", "phase", "offset", "dt") if k not in params]
    if missing:
        raise ValueError(f"CPG params miss the keys {missing}; got {sorted(params)}.")
    cpg = HopfCPG(
        params["amplitude"],
        params["phase"],
        params["offset"],
        frequency=params["frequency"],
        dt=params["dt"],
        gamma=params.get("gamma", 5.0),
        mu=params.get("mu", 1.0),
        init_radius=params.get("init_radius"),
    )
    spec = Bounded(-1.0, 1.0, (cpg.action_dim,))
    return FixedPolicy(cpg, spec, exploration_scale=exploration_scale, **kwargs)


def halfcheetah_cpg(backend: str = "gymnasium", *, exploration_scale: float = 0.3, **kwargs: Any) -> FixedPolicy:
    """The shipped HalfCheetah CPG as a :class:`FixedPolicy` (open loop, 6 joints).

    Add its primer to the env so the oscillator state is carried across steps.

    Args:
        backend (str): ``"gymnasium"`` (HalfCheetah-v5, dt = 0.05 s) or
            ``"dm_control"`` (cheetah-run, dt = 0.01 s).

    Keyword Args:
        exploration_scale (float): pre-tanh std of the exploration density. Defaults to 0.3.
        **kwargs: passed to :class:`FixedPolicy`.

    Examples:
        >>> from crail_torchrl.envs import make_env
        >>> from crail_torchrl.modules.cpg_params import halfcheetah_cpg
        >>> policy = halfcheetah_cpg("gymnasium")
        >>> env = make_env("halfcheetah", "gymnasium", seed=0)
        >>> env = env.append_transform(policy.controller.make_tensordict_primer())
        >>> td = env.rollout(5, policy)
        >>> td["next", "cpg_state"].shape
        torch.Size([5, 2])
    """
    if backend not in HALFCHEETAH_CPG_PARAMS:
        raise ValueError(f"Unknown backend {backend!r}; valid backends: {list(HALFCHEETAH_CPG_PARAMS)}.")
    return cpg_policy_from_params(copy.deepcopy(HALFCHEETAH_CPG_PARAMS[backend]), exploration_scale=exploration_scale, **kwargs)


def env_control_dt(env: EnvBase) -> float:
    """The control time step (seconds per env step) of a ``make_env`` env, read from the backend.

    Examples:
        >>> from crail_torchrl.envs import make_env
        >>> from crail_torchrl.modules.cpg_params import env_control_dt
        >>> env_control_dt(make_env("halfcheetah", "gymnasium"))
        0.05
    """
    base = env.base_env
    raw = getattr(base, "_env", None)
    if raw is None:
        raise ValueError(f"cannot read the control time step of {type(base).__name__}.")
    if hasattr(raw, "control_timestep"):  # dm_control
        return float(raw.control_timestep())
    return float(raw.unwrapped.dt)  # gymnasium MuJoCo
