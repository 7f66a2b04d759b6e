"""Changing a running env's dynamics, the same way on both backends.

The paper's section 4.2 triples HalfCheetah's torso mass in the middle of
training. :func:`scale_body_mass` does that for any env built by
:func:`~crail_torchrl.envs.make_env`.
"""
from __future__ import annotations

import mujoco
import numpy as np
from torchrl.envs import EnvBase, TransformedEnv

__all__ = ["body_names", "get_body_mass", "scale_body_mass"]


def _mj_model_data(env: EnvBase) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """Returns the raw ``mujoco.MjModel`` and ``MjData`` behind a Gymnasium or dm_control env."""
    base = env
    while isinstance(base, TransformedEnv):
        base = base.base_env
    inner = getattr(base, "_env", None)
    if inner is None:
        raise TypeError(f"{type(base).__name__} wraps no simulator: expected a GymEnv or DMControlEnv.")
    physics = getattr(inner, "physics", None)
    if physics is not None:  # dm_control
        return physics.model.ptr, physics.data.ptr
    unwrapped = getattr(inner, "unwrapped", inner)
    model = getattr(unwrapped, "model", None)
    if isinstance(model, mujoco.MjModel):
        return model, unwrapped.data
    raise TypeError(f"{type(inner).__name__} is not a MuJoCo env: cannot reach its MjModel.")


def body_names(env: EnvBase) -> list[str]:
    """The names of the bodies of a MuJoCo env, in model order."""
    model, _ = _mj_model_data(env)
    return [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(model.nbody)]


def _body_id(model: mujoco.MjModel, env: EnvBase, body: str) -> int:
    body_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
    if body_id < 0:
        raise ValueError(f"Unknown body {body!r}; bodies of this env: {body_names(env)}.")
    return body_id


def get_body_mass(env: EnvBase, body: str) -> float:
    """The current mass of ``body`` in kg."""
    model, _ = _mj_model_data(env)
    return float(model.body_mass[_body_id(model, env, body)])


def scale_body_mass(env: EnvBase, body: str, scale: float) -> float:
    """Sets the mass of ``body`` to ``scale`` times its mass when the model was built.

    The change applies from the next step on, in a running env, without a
    reset. Calling it again with ``scale=1`` restores the default mass. Only
    the mass changes, not the inertia tensor, as in the paper (section 4.2).

    Args:
        env: an env from :func:`~crail_torchrl.envs.make_env` (either backend).
        body (str): a body name, for example ``"torso"``.
        scale (float): a finite factor > 0.

    Returns:
        the new mass in kg.

    Raises:
        ValueError: for an unknown body (the message lists the bodies) or a
            non-positive or non-finite scale.

    Examples:
        >>> from crail_torchrl.envs import make_env, scale_body_mass
        >>> env = make_env("halfcheetah", seed=0)
        >>> round(scale_body_mass(env, "torso", 3.0), 2)
        18.75
    """
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"scale must be a finite number > 0, got {scale!r}.")
    model, data = _mj_model_data(env)
    body_id = _body_id(model, env, body)
    # Keep the masses the model was built with, so that scales do not compound.
    default = getattr(env, "_crail_default_body_mass", None)
    if default is None:
        default = np.array(model.body_mass, copy=True)
        env._crail_default_body_mass = default
    model.body_mass[body_id] = default[body_id] * scale
    # dm_control steps as mj_step2 then mj_step1, reusing the forward pass
    # of the previous step; recompute it so the change acts on the very next
    # step on both backends. mj_forward does not advance the state.
    mujoco.mj_forward(model, data)
    return float(model.body_mass[body_id])
