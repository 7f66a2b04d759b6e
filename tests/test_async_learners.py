"""Asynchronous module learners on a real HalfCheetah-v5, torchrl collector and replay storage: worker
processes that update every module, publish versions and record the version that acted, checkpoint and
resume; the same on a local Ray instance (loopback only, no dashboard, no usage statistics); a time
budget that survives resume; and the refusals of bad learner settings."""
import ipaddress
import os
import re
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType

from crail_torchrl.envs import make_env
from crail_torchrl.learner import CRAIL, make_replay_buffers
from crail_torchrl.learner.async_learners import VERSION_KEY, AsyncLearners, LearnerError
from crail_torchrl.learner.checkpoint import load_checkpoint_files
from sockets import listening_addresses

import crail_torchrl.recipe as recipe
from crail_torchrl.recipe import loop

ROOT = Path(__file__).resolve().parents[1]

MODULES = ["sac_rbf", "dpg_rbf", "reinforce_rbf"]
TINY = [
    "experiment=crail", "experiment.modules=[sac-rbf,dpg-rbf,reinforce-rbf]",
    "collector.frames_per_batch=20", "collector.updates_per_frame=1", "agent.rbf_fit_frames=20",
    "buffer.batch_size=16", "buffer.capacity=1000", "agent.seq_len=10", "agent.num_sequences=2",
    "eval.every_frames=100", "eval.episodes=1", "eval.max_episode_steps=10", "checkpoint.every_frames=100",
    "logger.progress=false",
]
LAG = 30
ASYNC = ["learner.mode=async", "learner.sync_every=2", "learner.groups=[[sac_rbf,dpg_rbf],[reinforce_rbf]]",
         f"learner.max_lag={LAG}"]


def config(run_dir, *overrides):
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
        return compose("config", overrides=[f"run_dir={run_dir}", *TINY, *overrides])


def checkpoint(run_dir):
    files = load_checkpoint_files(Path(run_dir) / "checkpoint", ("state.pt", "buffer.pt"))
    return files["state.pt"], files["buffer.pt"]["data"]


def steps(run_dir, name):
    return [int(line.split(",")[0]) for line in (Path(run_dir) / "logs" / "scalars" / f"{name}.csv").read_text().splitlines()]


def check_learner_state(state):
    """Every module was updated, and its optimiser state is the one of its updates (Adam's step count)."""
    for name in MODULES:
        module = state["learner"]["modules"][name]
        assert module["num_updates"] > 0, name
        assert {s["step"].item() for s in module["optimizer"]["state"].values()} == {module["num_updates"]}, name


def check_versions(versions, state, first=20):
    """Versions per frame from frame ``first`` on: one per module, never decreasing over the frames, at most what
    the modules reached, and within learner.max_lag of the ceiling: the batch that starts at frame f (updates
    began at frame 20, one per frame) acts with versions >= f - LAG."""
    assert versions.shape[-1] == len(MODULES) and (versions >= 0).all()
    assert (versions.diff(dim=0) >= 0).all()
    reached = torch.tensor([state["learner"]["modules"][n]["num_updates"] for n in MODULES])
    assert (versions <= reached).all() and (versions[-1] > 0).all()
    starts = torch.arange(first, first + len(versions), 20)
    assert (versions[starts - first] >= (starts - LAG).unsqueeze(-1)).all(), versions[starts - first]


# ----------------------------------------------------------------------------- the library
def test_the_collector_acts_with_the_recorded_versions_and_a_failed_learner_is_named():
    """The mixture's density of every collected action, recomputed from the parameters of the versions
    stored with it, is the density stored when it acted: the recorded versions are the ones that acted."""
    env = make_env("HalfCheetah-v5", "gymnasium", seed=0)
    crail = CRAIL.build(["sac-rbf", "dpg-rbf", "reinforce-rbf"], 17, env.full_action_spec["action"], seq_len=10)
    transitions, sequences = make_replay_buffers(1000, 16, 2, 10, sequence_sampler="window")
    learners = AsyncLearners(crail, transitions, sequences, groups=[["sac_rbf", "dpg_rbf"], ["reinforce_rbf"]], sync_every=3,
                             max_lag=5)
    collector = Collector(env, crail.mixture, frames_per_batch=20, total_frames=240, exploration_type=ExplorationType.RANDOM)
    seen, budget = [], 0.0
    for data in collector:
        data.set(VERSION_KEY, learners.acting_versions(data.batch_size))
        torch.testing.assert_close(crail.mixture.log_prob(data, data["action"]), data["action_log_prob"])
        learners.extend(data)
        budget += data.numel()
        if not learners.started:
            learners.start(budget)
        learners.allow(budget)
        learners.pull()
        seen.append(data[VERSION_KEY][0])
    collector.shutdown()
    live = learners.state_dict()["modules"]  # the workers' states: at least the published versions
    assert all(live[n]["num_updates"] >= v for n, v in learners.versions.items())
    learners.close()
    seen = torch.stack(seen)
    assert (seen.diff(dim=0) >= 0).all()
    assert all(v % 3 == 0 for v in seen.flatten().tolist())  # published every 3 updates
    ceiling = torch.arange(len(seen)).unsqueeze(-1) * 20  # batch k acts after the pull under the ceiling 20 k
    assert (seen >= ceiling - 5).all() and (seen[1:] > 0).all(), seen  # max_lag=5: waited for the learners
    assert all(0 < m.num_updates <= budget for m in crail.modules.values())
    assert learners.versions == {n: m.num_updates for n, m in crail.modules.items()}  # the final states, loaded
    # a learner that fails is named, with its error, in the main process
    with torch.no_grad():
        crail.modules["sac_rbf"].loss.log_alpha.fill_(float("nan"))
    failing = AsyncLearners(crail, transitions, sequences, groups="approximator", sync_every=3)
    failing.start(budget + 5)
    with pytest.raises(LearnerError, match=r"(?s)modules \['sac_rbf', 'dpg_rbf', 'reinforce_rbf'\] failed.*NonFiniteLossError"):
        for _ in range(3000):
            failing.pull()
            time.sleep(0.01)
    failing.terminate()
    # a learner that cannot reach the ceiling minus max_lag in time is named, with its version
    with pytest.raises(ValueError, match=re.escape("max_lag must be None (no bound) or an integer >= sync_every - 1 = 2 "
                                                   "(a module publishes every sync_every=3 updates), got 1.")):
        AsyncLearners(crail, transitions, sequences, sync_every=3, max_lag=1)
    with torch.no_grad():
        crail.modules["sac_rbf"].loss.log_alpha.fill_(0.0)
    slow = AsyncLearners(crail, transitions, sequences, groups="approximator", sync_every=3, max_lag=2)
    slow.start(budget + 100_000)
    slow.timeout = 0.5  # far too short for the 100,000 updates allowed
    with pytest.raises(LearnerError, match=r"the modules \{'sac_rbf': \d+, 'dpg_rbf': \d+, 'reinforce_rbf': \d+\} \(name: "
                       rf"published version\) did not reach version {int(budget) + 99_998} \(the ceiling "
                       rf"{int(budget) + 100_000} minus max_lag=2\) within 0.5 s."):
        slow.pull()
    slow.terminate()


# ----------------------------------------------------------------------------- the recipe
class Interrupted(Exception):
    pass


def test_async_recipe_on_processes_checkpoints_and_resumes(tmp_path, monkeypatch, capsys):
    run_dir = tmp_path / "run"
    evaluate_all = recipe.evaluate_all

    def interrupted(crail, env, cfg, videos=None, step=0, batch=None):  # the run dies after its checkpoint at frame 100
        if step >= 200:
            raise Interrupted
        return evaluate_all(crail, env, cfg, videos, step, batch)

    monkeypatch.setattr(loop, "evaluate_all", interrupted)
    with pytest.raises(Interrupted):
        recipe.run(config(run_dir, "collector.total_frames=300", *ASYNC))
    monkeypatch.undo()
    state, data = checkpoint(run_dir)
    assert state["counters"]["frames"] == 100
    check_learner_state(state)  # the workers' live states, gathered for the checkpoint
    check_versions(data[VERSION_KEY][20:], state)
    assert (data[VERSION_KEY][:20] == 0).all()  # the first batch acted before any update
    at_100 = torch.tensor([state["learner"]["modules"][n]["num_updates"] for n in MODULES])

    capsys.readouterr()
    result = recipe.run(config(run_dir, "collector.total_frames=300", *ASYNC))  # the same command again
    assert capsys.readouterr().out.startswith(f"resuming {run_dir} from frame 100")
    assert result["frames"] == 300
    state, data = checkpoint(run_dir)
    check_learner_state(state)
    check_versions(data[VERSION_KEY][20:], state)
    assert (data[VERSION_KEY][100] == at_100).all()  # the first batch after the resume acted with the checkpoint's states
    assert (torch.tensor([state["learner"]["modules"][n]["num_updates"] for n in MODULES]) > at_100).all()
    for name in MODULES:
        assert steps(run_dir, f"learner/{name}/version") == list(range(20, 301, 20))  # each step once
        assert steps(run_dir, f"loss/{name}/loss_value")  # the learners' loss terms reach the logs
    assert set(result["eval"]) == {*MODULES, "mixture", "mixture_stochastic"}


@pytest.mark.xdist_group("ray")  # with the other tests that start Ray, one after another (make test)
def test_async_recipe_on_a_local_ray_instance(tmp_path, monkeypatch):
    ray = pytest.importorskip("ray")
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    assert not ray.is_initialized()
    ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1", configure_logging=False)
    try:
        nodes = [n["NodeManagerAddress"] for n in ray.nodes()]
        result = recipe.run(config(tmp_path, "collector.total_frames=140", *ASYNC, "learner.backend=ray"))
        listening = listening_addresses(os.getpid())  # this process and the Ray servers and workers it started
    finally:
        ray.shutdown()
    assert nodes == ["127.0.0.1"] and listening and all(ipaddress.ip_address(a).is_loopback for a in listening), listening
    assert result["frames"] == 140
    state, data = checkpoint(tmp_path)
    check_learner_state(state)
    check_versions(data[VERSION_KEY][20:], state)


def test_a_time_budget_stops_the_run_and_holds_on_resume(tmp_path, capsys):
    budget = ["collector.total_frames=100000", "eval.every_frames=100000", "checkpoint.every_frames=100000"]
    result = recipe.run(config(tmp_path, *budget, "collector.max_seconds=0.1"))  # past it after a batch or two
    spent = checkpoint(tmp_path)[0]["counters"]["seconds"]
    assert spent >= 0.1 and result["frames"] < 100000
    assert steps(tmp_path, "train/seconds")[-1] == result["frames"]
    rows = {p: p.read_text() for p in (tmp_path / "logs" / "scalars").rglob("*.csv")}
    again = recipe.run(config(tmp_path, *budget, "collector.max_seconds=0.1"))  # spent: nothing is trained or logged again
    assert again["frames"] == result["frames"] and {p: p.read_text() for p in rows} == rows
    more = round(spent + 0.05, 3)
    capsys.readouterr()
    longer = recipe.run(config(tmp_path, *budget, f"collector.max_seconds={more}"))  # a larger budget goes on
    assert f"  resumed with collector.max_seconds: 0.1 -> {more}" in capsys.readouterr().out
    assert longer["frames"] > result["frames"] and checkpoint(tmp_path)[0]["counters"]["seconds"] >= more


@pytest.mark.parametrize("override,message", [
    ("learner.mode=asynch", "Unknown learner.mode 'asynch'; valid modes: ['sync', 'async']."),
    ("learner.backend=threads", "Unknown learner.backend 'threads'; valid backends: ['processes', 'ray']."),
    ("learner.sync_every=0", "learner.sync_every must be a positive integer, got 0."),
    ("learner.groups=modules", "Unknown learner.groups 'modules'; valid: ['module', 'approximator', 'all'] or a list of lists"),
    ("learner.groups=[[sac_rbf,dpg_rbf]]", "learner.groups=[['sac_rbf', 'dpg_rbf']] must be one of ['module', 'approximator', "
     "'all'] or a list of non-empty lists that holds every module once; the modules are ['sac_rbf', 'dpg_rbf', "
     "'reinforce_rbf'] (missing: ['reinforce_rbf'])."),
    ("learner.groups=[[sac_rbf,dpg_rbf],[reinforce_nn]]", "(unknown: ['reinforce_nn']) (missing: ['reinforce_rbf'])."),
    ("learner.max_lag=10", "learner.max_lag=10 must be null (no bound) or at least learner.sync_every - 1 = 49: a module "
     "publishes its parameters every learner.sync_every=50 updates."),
    ("learner.max_lag=-1", "learner.max_lag must be null (no bound) or an integer >= learner.sync_every - 1, got -1."),
    ("collector.max_seconds=-1", "collector.max_seconds must be null (no time budget) or a number > 0, got -1."),
])
def test_bad_learner_settings_name_the_key_the_value_and_the_choices(tmp_path, override, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        recipe.preflight(config(tmp_path / "run", override))
    assert not (tmp_path / "run").exists()


def test_the_synchronous_default_and_the_resumable_placement_keys(tmp_path):
    cfg = config(tmp_path)
    assert cfg.learner.mode == "sync" and cfg.collector.max_seconds is None
    assert all(recipe.resumable(k) for k in ("learner.backend", "learner.groups", "learner.ray_init.address", "collector.max_seconds"))
    assert not any(recipe.resumable(k) for k in ("learner.mode", "learner.sync_every"))
