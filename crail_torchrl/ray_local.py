"""A Ray instance that stays on this machine.

``ray.init(address="local", _node_ip_address="127.0.0.1")`` alone does not keep
Ray on the loopback address: Ray 2.61 replaces a loopback node address by the
machine's own one, and its servers then listen on every interface, unless the
process had ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` in its environment when it
imported Ray. torchrl imports Ray when it is installed (its Ray replay buffer),
so the variable must be set before torchrl is imported: ``crail_torchrl.recipe``
sets it first thing unless it is set. :func:`keep_on_loopback` sets it (or
says why it cannot) for the settings that start a new instance on a loopback
address, and refuses it for a connection to a cluster, which a process with
the variable at 0 cannot join.
"""
from __future__ import annotations

import ipaddress
import os
import sys
from collections.abc import Mapping
from typing import Any

LOOPBACK_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


def starts_on_loopback(init: Mapping[str, Any]) -> bool:
    """Whether ``ray.init(**init)`` starts a new instance (``address="local"``) on a loopback node address."""
    node_ip = init.get("_node_ip_address")
    if init.get("address") != "local" or node_ip is None:
        return False
    if node_ip == "localhost":
        return True
    try:
        return ipaddress.ip_address(str(node_ip)).is_loopback
    except ValueError:  # a host name: not ours to judge
        return False


def connects_to_cluster(init: Mapping[str, Any]) -> bool:
    """Whether ``ray.init(**init)`` joins a running cluster (an ``address`` other than ``"local"`` or none)."""
    return init.get("address") not in (None, "local")


def keep_on_loopback(init: Mapping[str, Any]) -> None:
    """Makes a Ray instance started with ``ray.init(**init)`` listen on the loopback address only.

    If ``init`` starts a new instance on a loopback node address, it sets
    ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, which Ray reads when it is imported, so it must run before
    ``import ray`` (or ``import torchrl``): if Ray was imported without it, or the variable holds another
    value, it raises and says how to start the process instead. If ``init`` joins a cluster while the
    variable is 0, it raises too: such a process would look for its node on 127.0.0.1.
    """
    value = os.environ.get(LOOPBACK_ENV)
    if connects_to_cluster(init) and value == "0":
        raise ValueError(f"address={init['address']!r} joins a Ray cluster, but {LOOPBACK_ENV}=0 in the environment keeps "
                         f"Ray on the loopback address, where no other node is (recipes/train.py sets it to 0 unless it is "
                         f"set); start the process with {LOOPBACK_ENV}=1.")
    if not starts_on_loopback(init):
        return
    if value == "0":
        return
    if value is not None:
        raise ValueError(f"{LOOPBACK_ENV}={value!r} in the environment lets a local Ray instance started on "
                         f"{init['_node_ip_address']} listen on every interface; unset it (or set it to 0) for a local "
                         "instance, or connect to a cluster (address=auto, _node_ip_address=null).")
    if "ray" in sys.modules:
        raise RuntimeError(f"Ray was imported before {LOOPBACK_ENV}=0 was set, so a local instance started on "
                           f"{init['_node_ip_address']} would listen on every interface; start the process with "
                           f"{LOOPBACK_ENV}=0 in its environment, or call keep_on_loopback before importing ray or "
                           "torchrl (torchrl imports ray when it is installed).")
    os.environ[LOOPBACK_ENV] = "0"


def init_ray(init: Mapping[str, Any]) -> None:
    """Connects this process to Ray: the instance it is already connected to, else ``ray.init(**init)``
    with its ``None`` values left out, kept on the loopback address when it starts a local instance there."""
    if "ray" in sys.modules and sys.modules["ray"].is_initialized():
        return
    kwargs = {key: value for key, value in init.items() if value is not None}
    keep_on_loopback(kwargs)
    import ray

    if not ray.is_initialized():
        ray.init(**kwargs)
