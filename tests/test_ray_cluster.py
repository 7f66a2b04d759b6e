"""Asynchronous learners on a Ray cluster of several nodes, all on 127.0.0.1 (``ray.cluster_utils.Cluster``):
each group's learner runs on the node its ``learner.placement`` resource names, the hub on the driver's node,
every socket listens on the loopback address; a worker node killed mid-run stops the run with a
``LearnerError`` naming the node and its modules, the checkpoint and logs written before stay, and the same
command resumes once a node with that resource is back."""
import ipaddress
import os
import re
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

import crail_torchrl.recipe as recipe
from crail_torchrl.learner.async_learners import AsyncLearners, LearnerError, PlacedRayTransport, check_placement
from crail_torchrl.learner.checkpoint import load_checkpoint_files
from crail_torchrl.recipe import loop
from sockets import listening_addresses
from test_async_learners import MODULES
from test_async_learners import TINY as ASYNC_TINY

# under pytest-xdist (make test), the tests that start Ray run one after another in one worker
pytestmark = pytest.mark.xdist_group("ray")

ROOT = Path(__file__).resolve().parents[1]
LOOPBACK = {"node_ip_address": "127.0.0.1", "include_dashboard": False}
TINY = [*ASYNC_TINY, "collector.total_frames=300"]  # the asynchronous learners' tiny run, to 300 frames
# the SAC and DPG learner on the driver's node ("here"), the REINFORCE one on a worker node ("far")
PLACED = ["learner.mode=async", "learner.backend=ray", "learner.sync_every=2",
          "learner.groups=[[sac_rbf,dpg_rbf],[reinforce_rbf]]", "learner.placement=[here,far]",
          "learner.max_lag=30"]  # every module past its checkpointed count by the end of the resumed run


def config(run_dir, *overrides):
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
        return compose("config", overrides=[f"run_dir={run_dir}", *TINY, *overrides])


def scalars(run_dir):
    return {p.relative_to(run_dir): p.read_text() for p in (Path(run_dir) / "logs" / "scalars").rglob("*.csv")}


def rows_up_to(text, step):
    return [row for row in text.splitlines() if int(row.split(",")[0]) <= step]


@pytest.fixture(scope="module")
def cluster():
    """A head node (the driver's, resource ``here``) and a worker node (resource ``far``), 1 CPU each, on 127.0.0.1."""
    ray = pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    assert os.environ.get("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER") == "0"  # conftest.py: Ray stays on the loopback
    assert not ray.is_initialized()
    nodes = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "resources": {"here": 1}, **LOOPBACK},
                    enable_token_auth=False)
    try:
        nodes.add_node(num_cpus=1, resources={"far": 1}, **LOOPBACK)
        ray.init(address=nodes.address, configure_logging=False)
        yield nodes
    finally:
        ray.shutdown()
        nodes.shutdown()


def test_placement_settings_are_checked_before_anything_starts(tmp_path):
    check_placement([["a"], ["b"]], None)
    check_placement([["a"], ["b"]], ["x", None])
    with pytest.raises(ValueError, match=re.escape("placement=['x'] has 1 entries for 2 groups [['a'], ['b']]")):
        check_placement([["a"], ["b"]], ["x"])
    for override, message in [
        ("learner.placement=5", "learner.placement must be null (every learner anywhere) or a list of one Ray resource "
         "name (or null: anywhere) per group, got 5."),
        ("learner.placement=[here]", "learner.placement=['here'] has 1 entries for 2 groups [['sac_rbf', 'dpg_rbf'], "
         "['reinforce_rbf']]; give one Ray resource name (or null: anywhere) per group, in that order."),
        ("learner.backend=processes", "learner.placement=['here', 'far'] chooses Ray nodes; it needs learner.backend=ray, "
         "got learner.backend='processes'."),
    ]:
        with pytest.raises(ValueError, match=re.escape(message)):
            recipe.preflight(config(tmp_path / "run", *PLACED, override))
    assert not (tmp_path / "run").exists()
    assert config(tmp_path).learner.placement is None  # the default: wherever Ray puts each learner


def test_placed_learners_run_on_their_nodes_and_a_killed_node_is_named(cluster, tmp_path, monkeypatch):
    import ray

    head = cluster.head_node.node_id
    far = next(iter(cluster.worker_nodes))
    assert ray.get_runtime_context().get_node_id() == head
    assert [n["NodeManagerAddress"] for n in ray.nodes()] == ["127.0.0.1"] * 2
    run_dir = tmp_path / "run"
    seen = {}
    make_learners, save_checkpoint = loop.make_learners, loop.save_checkpoint

    def keep(*args):
        seen["learners"] = make_learners(*args)
        return seen["learners"]

    def saved_then_killed(run_dir, crail, transitions, counters, *args):  # the worker node dies after the checkpoint at 200
        out = save_checkpoint(run_dir, crail, transitions, counters, *args)
        if counters["frames"] == 200:
            learners = seen["learners"]
            seen["transport"], seen["nodes"], seen["hub"] = type(learners.transport), dict(learners.nodes), learners.transport.hub_node()
            seen["listening"] = listening_addresses(os.getpid())  # this process, the nodes it started and their workers
            seen["written"] = scalars(run_dir)
            cluster.remove_node(far, allow_graceful=False)
        return out

    monkeypatch.setattr(loop, "make_learners", keep)
    monkeypatch.setattr(loop, "save_checkpoint", saved_then_killed)
    with pytest.raises(LearnerError) as failed:
        recipe.run(config(run_dir, *PLACED))
    assert seen["transport"] is PlacedRayTransport and seen["nodes"] == {0: head, 1: far.node_id} and seen["hub"] == head
    assert seen["listening"] and all(ipaddress.ip_address(a).is_loopback for a in seen["listening"]), seen["listening"]
    message = str(failed.value)
    assert (f"the learner of modules ['reinforce_rbf'] on Ray node {far.node_id}, placed by resource 'far' "
            "(the modules on that node: [['reinforce_rbf']]) stopped: its Ray task failed (NodeDiedError") in message, message

    # what was written stays: the checkpoint at 200, and the logs up to it
    files = load_checkpoint_files(run_dir / "checkpoint", ("state.pt", "buffer.pt"))
    assert files["state.pt"]["counters"]["frames"] == 200 and len(files["buffer.pt"]["data"]) == 200
    after = scalars(run_dir)
    assert set(seen["written"]) <= set(after)
    assert all(rows_up_to(after[p], 200) == rows_up_to(text, 200) for p, text in seen["written"].items())

    # a node with the lost resource comes back, and the same command resumes from the checkpoint
    again = cluster.add_node(num_cpus=1, resources={"far": 1}, **LOOPBACK)
    monkeypatch.setattr(loop, "save_checkpoint", save_checkpoint)
    result = recipe.run(config(run_dir, *PLACED))
    assert result["frames"] == 300 and seen["learners"].nodes == {0: head, 1: again.node_id}
    state = load_checkpoint_files(run_dir / "checkpoint", ("state.pt",))["state.pt"]
    assert all(state["learner"]["modules"][n]["num_updates"] > files["state.pt"]["learner"]["modules"][n]["num_updates"]
               for n in MODULES)
    version = (run_dir / "logs" / "scalars" / "learner" / "reinforce_rbf" / "version.csv").read_text().splitlines()
    assert [int(r.split(",")[0]) for r in version] == list(range(20, 301, 20))  # each step once


def test_a_resource_that_no_node_holds_is_refused(cluster, tmp_path):
    from crail_torchrl.envs import make_env
    from crail_torchrl.learner import CRAIL, make_replay_buffers

    env = make_env("HalfCheetah-v5", "gymnasium", seed=0)
    crail = CRAIL.build(["sac-rbf"], 17, env.full_action_spec["action"], seq_len=10)
    buffers = make_replay_buffers(100, 4, 1, 10)
    buffers[0].extend(env.rollout(5).reshape(-1))
    learners = AsyncLearners(crail, *buffers, groups="module", backend="ray", placement=["gpu_box"],
                             make_replay=lambda: make_replay_buffers(100, 4, 1, 10))
    with pytest.raises(ValueError, match=re.escape("no live node of the Ray cluster holds resource 'gpu_box', which "
                                                   "placement asks for; the nodes' custom resources: ['far', 'here']")):
        learners.start()
    assert not learners.started
