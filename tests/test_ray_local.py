"""A local Ray instance, from the recipe's own settings, listens on the loopback address only, with nothing
set in the environment beforehand (the recipe sets what Ray needs before torchrl imports it); a sweep on
``hydra/launcher=ray_local`` passes its checks, and one that joins a cluster while Ray is held on the loopback
is refused with the way out. Each Ray process starts in a subprocess whose environment lacks
``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER`` (the other tests set it in conftest.py)."""
import json
import os
import subprocess
import sys
import types
from pathlib import Path

import pytest

from crail_torchrl.ray_local import LOOPBACK_ENV, connects_to_cluster, keep_on_loopback, starts_on_loopback

# under pytest-xdist (make test), the tests that start Ray run one after another in one worker
pytestmark = pytest.mark.xdist_group("ray")

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "recipes" / "config"
LOAD_TRAIN = f"""
import json, os, sys
import crail_torchrl.recipe as recipe
from crail_torchrl.ray_local import init_ray
from crail_torchrl.recipe.sweeps import keep_sweep_on_loopback
from hydra import compose, initialize_config_dir
def config(*overrides):
    with initialize_config_dir(config_dir={str(CONFIG)!r}, version_base="1.3"):
        return compose("config", overrides=list(overrides), return_hydra_config=True)
"""


def python(code: str, **env_vars: str) -> dict:
    """Runs ``code`` in a fresh interpreter without the loopback variable (unless given); returns the JSON it
    prints last."""
    env = {k: v for k, v in os.environ.items() if k != LOOPBACK_ENV}
    env.update(PYTHONPATH=os.pathsep.join([str(ROOT / "tests"), env.get("PYTHONPATH", "")]),
               RAY_USAGE_STATS_ENABLED="0", OMP_NUM_THREADS="1", **env_vars)
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_the_recipes_local_ray_instance_listens_on_loopback_only():
    pytest.importorskip("ray")
    seen = python(LOAD_TRAIN + """
from omegaconf import OmegaConf
from sockets import listening_addresses
cfg = config("learner.mode=async", "learner.backend=ray", "learner.ray_init.num_cpus=1")
recipe.validate(cfg)
init = OmegaConf.to_container(cfg.learner.ray_init)
init_ray(init)
import ray
nodes = [n["NodeManagerAddress"] for n in ray.nodes()]
listening = sorted(listening_addresses(os.getpid()))  # this process and the Ray servers and workers it started
ray.shutdown()
print(json.dumps({"init": init, "nodes": nodes, "listening": listening, "env": os.environ.get("%s")}))
""" % LOOPBACK_ENV)
    assert seen["init"]["address"] == "local" and seen["init"]["_node_ip_address"] == "127.0.0.1"
    assert seen["env"] == "0" and seen["nodes"] == ["127.0.0.1"], seen
    assert seen["listening"] and all(a.startswith("127.") for a in seen["listening"]), seen


def test_sweeps_on_ray_check_the_environment_before_they_start():
    code = LOAD_TRAIN + """
out = {"env": os.environ.get("%s")}
for name, overrides in (("local", ["hydra/launcher=ray_local"]),
                        ("cluster", ["hydra/launcher=ray", "hydra.launcher.ray.init.address=auto"])):
    try:
        keep_sweep_on_loopback(config(*overrides))
        out[name] = "ok"
    except (ValueError, RuntimeError) as err:
        out[name] = str(err)
print(json.dumps(out))
""" % LOOPBACK_ENV
    seen = python(code)  # nothing set: the recipe holds Ray on the loopback
    assert seen["env"] == "0" and seen["local"] == "ok", seen
    assert seen["cluster"].startswith(f"address='auto' joins a Ray cluster, but {LOOPBACK_ENV}=0"), seen
    assert f"start the process with {LOOPBACK_ENV}=1" in seen["cluster"]
    seen = python(code, **{LOOPBACK_ENV: "1"})  # the way out for a cluster; a local instance is then refused
    assert seen["env"] == "1" and seen["cluster"] == "ok", seen
    assert seen["local"].startswith(f"{LOOPBACK_ENV}='1' in the environment lets a local Ray instance"), seen


@pytest.mark.parametrize("init,local,cluster", [
    ({"address": "local", "_node_ip_address": "127.0.0.1"}, True, False),
    ({"address": "local", "_node_ip_address": "::1"}, True, False),
    ({"address": "local", "_node_ip_address": "localhost"}, True, False),
    ({"address": "local", "_node_ip_address": None}, False, False),       # the machine's own address: not loopback
    ({"address": "local", "_node_ip_address": "10.0.0.5"}, False, False),
    ({"address": "local", "_node_ip_address": "node7.cluster"}, False, False),
    ({"address": "auto", "_node_ip_address": None}, False, True),
    ({"address": "10.0.0.1:6379"}, False, True),
    ({"_node_ip_address": "127.0.0.1"}, False, False),                     # may join a running local instance
])
def test_only_a_new_instance_on_a_loopback_address_is_changed(monkeypatch, init, local, cluster):
    monkeypatch.delenv(LOOPBACK_ENV, raising=False)
    monkeypatch.delitem(sys.modules, "ray", raising=False)
    assert starts_on_loopback(init) is local and connects_to_cluster(init) is cluster
    keep_on_loopback(init)
    assert os.environ.get(LOOPBACK_ENV) == ("0" if local else None)


def test_a_setting_that_would_leave_the_loopback_is_refused_with_the_way_out(monkeypatch):
    init = {"address": "local", "_node_ip_address": "127.0.0.1"}
    monkeypatch.setenv(LOOPBACK_ENV, "1")
    with pytest.raises(ValueError, match=f"{LOOPBACK_ENV}='1' in the environment .* unset it"):
        keep_on_loopback(init)
    monkeypatch.delenv(LOOPBACK_ENV)
    monkeypatch.setitem(sys.modules, "ray", types.ModuleType("ray"))
    with pytest.raises(RuntimeError, match=f"Ray was imported before {LOOPBACK_ENV}=0 was set"):
        keep_on_loopback(init)
    assert LOOPBACK_ENV not in os.environ
    monkeypatch.setenv(LOOPBACK_ENV, "0")
    with pytest.raises(ValueError, match=f"start the process with {LOOPBACK_ENV}=1"):
        keep_on_loopback({"address": "auto"})


def test_a_run_that_would_join_a_cluster_from_the_loopback_is_refused_by_its_key(monkeypatch):
    from hydra import compose, initialize_config_dir

    import crail_torchrl.recipe as recipe

    monkeypatch.setenv(LOOPBACK_ENV, "0")
    with initialize_config_dir(config_dir=str(CONFIG), version_base="1.3"):
        cfg = compose("config", overrides=["learner.mode=async", "learner.backend=ray", "learner.ray_init.address=auto",
                                           "learner.ray_init._node_ip_address=null"])
    with pytest.raises(ValueError, match=f"learner.ray_init: address='auto' joins a Ray cluster, but {LOOPBACK_ENV}=0"):
        recipe.validate(cfg)
