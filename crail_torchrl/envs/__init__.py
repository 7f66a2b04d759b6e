"""Env factory and dynamics changes for Gymnasium MuJoCo and dm_control."""
from crail_torchrl.envs.dynamics import body_names, get_body_mass, scale_body_mass
from crail_torchrl.envs.factory import BACKENDS, TASK_FAMILIES, make_env, resolve_task

__all__ = [
    "BACKENDS",
    "TASK_FAMILIES",
    "body_names",
    "get_body_mass",
    "make_env",
    "resolve_task",
    "scale_body_mass",
]
