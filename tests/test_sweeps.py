"""Sweeps of recipes/train.py through hydra's launchers: two tiny runs each, locally (joblib), on a local
Ray instance (loopback only, no dashboard, no usage statistics) and with submitit's local launcher.
Each launcher starts in a subprocess of its own, as from the command line; the Ray one starts one instance."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

# under pytest-xdist (make test) this file's tests share one worker, which builds the module's fixture once;
# the one that starts Ray runs with the other tests that do, one after another
pytestmark = pytest.mark.xdist_group("sweeps")

ROOT = Path(__file__).resolve().parents[1]
TRAIN = ROOT / "recipes" / "train.py"
TINY = [
    "experiment=single", "experiment.module=sac-nn",
    "collector.total_frames=40", "collector.frames_per_batch=20", "collector.updates_per_frame=0.1",
    "buffer.batch_size=16", "buffer.capacity=1000", "eval.every_frames=20", "eval.episodes=1",
    "eval.max_episode_steps=10", "checkpoint.every_frames=20", "logger.progress=false",
]
RUNS = ["single_sac-nn_halfcheetah_gymnasium_s0", "single_sac-nn_halfcheetah_gymnasium_s1"]


def sweep(sweep_dir: Path, *overrides: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1", RAY_USAGE_STATS_ENABLED="0")
    cmd = [sys.executable, str(TRAIN), "-m", f"hydra.sweep.dir={sweep_dir}", "seed=0,1", *TINY, *overrides]
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=400)


def mixture_returns(run_dir: Path) -> str:
    return (run_dir / "logs" / "scalars" / "eval" / "mixture" / "return.csv").read_text()


def check_runs(sweep_dir: Path, out: subprocess.CompletedProcess) -> None:
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    for name in RUNS:
        run_dir = sweep_dir / name
        assert (run_dir / "checkpoint" / "manifest.json").is_file(), name
        # the run's own folder is its run_dir, and the config it recorded says so
        assert f"run_dir: {Path(sweep_dir.name) / name}\n" in (run_dir / "config.yaml").read_text()
        assert [line.split(",")[0] for line in mixture_returns(run_dir).splitlines()] == ["20", "40"]
    assert mixture_returns(sweep_dir / RUNS[0]) != mixture_returns(sweep_dir / RUNS[1])  # two seeds


@pytest.fixture(scope="module")
def single_run(tmp_path_factory):
    """Seed 0 run alone (no sweep): a sweep's run with the same overrides logs the same returns."""
    from hydra import compose, initialize_config_dir

    import crail_torchrl.recipe as recipe

    run_dir = tmp_path_factory.mktemp("single") / "run"
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
        cfg = compose("config", overrides=[f"run_dir={run_dir}", "seed=0", *TINY])
    recipe.run(cfg)
    return mixture_returns(run_dir)


def test_joblib_sweep_runs_two_at_a_time_and_a_rerun_finishes_only_what_is_missing(tmp_path, single_run):
    sweep_dir = tmp_path / "sweep"
    out = sweep(sweep_dir, "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", cwd=tmp_path)
    check_runs(sweep_dir, out)
    assert mixture_returns(sweep_dir / RUNS[0]) == single_run
    # one run lost its checkpoint and logs: the rerun trains it again and only resumes the finished one
    before = mixture_returns(sweep_dir / RUNS[0])
    shutil.rmtree(sweep_dir / RUNS[1])
    out = sweep(sweep_dir, "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", cwd=tmp_path)
    check_runs(sweep_dir, out)
    text = out.stdout + out.stderr
    assert f"resuming sweep/{RUNS[0]} from frame 40" in text
    assert f"resuming sweep/{RUNS[1]}" not in text
    assert mixture_returns(sweep_dir / RUNS[0]) == before  # nothing logged twice


@pytest.mark.xdist_group("ray")
def test_ray_sweep_on_a_local_loopback_instance(tmp_path, single_run):
    sweep_dir = tmp_path / "sweep"
    out = sweep(sweep_dir, "hydra/launcher=ray_local", "hydra.launcher.ray.init.num_cpus=2", cwd=tmp_path)
    check_runs(sweep_dir, out)
    text = out.stdout + out.stderr
    assert "'include_dashboard': False" in text and "'_node_ip_address': '127.0.0.1'" in text
    assert mixture_returns(sweep_dir / RUNS[0]) == single_run


def test_submitit_local_sweep(tmp_path, single_run):
    sweep_dir = tmp_path / "sweep"
    out = sweep(sweep_dir, "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=10", cwd=tmp_path)
    check_runs(sweep_dir, out)
    assert (sweep_dir / ".submitit").is_dir()
    assert mixture_returns(sweep_dir / RUNS[0]) == single_run


def test_a_sweep_whose_runs_would_share_a_folder_is_refused_before_anything_is_written(tmp_path):
    sweep_dir = tmp_path / "sweep"
    out = sweep(sweep_dir, "agent.beta=0.1,0.2", cwd=tmp_path)
    assert out.returncode != 0
    assert "would share the folder 'single_sac-nn_halfcheetah_gymnasium_s0'" in out.stderr + out.stdout
    assert "agent.beta=0.1" in out.stderr + out.stdout and "hydra.sweep.subdir=" in out.stderr + out.stdout
    assert not sweep_dir.exists()
    out = sweep(sweep_dir, f"run_dir={tmp_path / 'x'}", cwd=tmp_path)
    assert out.returncode != 0 and "run_dir= is set per run in a multirun" in out.stderr + out.stdout
    assert not sweep_dir.exists()
    out = sweep(sweep_dir, "env.task=halfcheeta", cwd=tmp_path)  # a bad shared override: the sweep never starts
    assert out.returncode != 0 and "halfcheeta" in out.stderr + out.stdout
    assert not sweep_dir.exists()


def test_a_run_folder_in_use_is_refused_before_anything_is_written(tmp_path, hold_elsewhere):
    sweep_dir = tmp_path / "sweep"
    busy = sweep_dir / RUNS[1]
    holder = hold_elsewhere(busy)
    in_use = f"{busy} is in use by another process (pid {holder.pid})"
    # the sweep that holds the folder: a second one is refused before it starts
    out = sweep(sweep_dir, cwd=tmp_path)
    assert out.returncode != 0 and in_use in out.stderr + out.stdout
    # one run into it, as from the command line
    env = dict(os.environ, OMP_NUM_THREADS="1")
    out = subprocess.run([sys.executable, str(TRAIN), f"run_dir={busy}", "seed=1", *TINY], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=400)
    assert out.returncode == 1 and in_use in out.stderr
    assert sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*")) == [
        "sweep", f"sweep/{RUNS[1]}", f"sweep/{RUNS[1]}/.lock"]  # no other run folder, no hydra/, no train.log
    holder.kill()  # SIGKILL: the operating system drops the lock with its holder
    holder.wait()
    out = sweep(sweep_dir, cwd=tmp_path)
    check_runs(sweep_dir, out)
