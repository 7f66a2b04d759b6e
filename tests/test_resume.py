"""Checkpoints and resume: atomic folders, sizes that follow the stored frames, named corruption,
refused hyperparameter changes, and exactly-once logs after a SIGKILL at fixed points."""
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from crail_torchrl.learner import make_replay_buffers
from crail_torchrl.learner.checkpoint import (
    CheckpointError, buffer_state, find_checkpoint, load_buffer_state, load_checkpoint_files, recover_checkpoint,
    save_checkpoint,
)

# under pytest-xdist (make test) this file's tests share one worker, which builds the module's fixture once
pytestmark = pytest.mark.xdist_group("resume")

ROOT = Path(__file__).resolve().parents[1]


import crail_torchrl.recipe as recipe  # noqa: E402
from scripts import load_script  # noqa: E402
faults = load_script("bench/fault_injection.py", "crail_fault_injection")


def frames(n, obs_dim=17, act_dim=6):
    return TensorDict({
        "observation": torch.randn(n, obs_dim), "action": torch.rand(n, act_dim) * 2 - 1,
        "action_log_prob": torch.randn(n), ("collector", "traj_ids"): torch.zeros(n, dtype=torch.long),
        ("next", "observation"): torch.randn(n, obs_dim), ("next", "reward"): torch.randn(n, 1),
        ("next", "done"): torch.zeros(n, 1, dtype=torch.bool), ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
    }, [n])


# ----------------------------------------------------------------------------- checkpoint folders
def test_checkpoint_size_follows_the_stored_frames_not_the_capacity(tmp_path):
    """The bound: buffer.pt <= 8 KiB + 1.1 x the bytes of the stored frames, at any capacity."""
    per_frame = sum(v.element_size() * v[0].numel() for v in frames(1).values(True, True))
    sizes = {}
    for capacity in (100, 100_000):
        for n in (40, 80):
            transitions, _ = make_replay_buffers(capacity, 8, 1, 5)
            transitions.extend(frames(n))
            written = save_checkpoint(tmp_path / f"c{capacity}_{n}", {"buffer.pt": buffer_state(transitions)})
            sizes[capacity, n] = written["buffer.pt"]
            assert written["buffer.pt"] <= 8192 + 1.1 * n * per_frame
    assert sizes[100, 40] == sizes[100_000, 40]
    assert sizes[100, 80] > sizes[100, 40]


def test_buffer_state_round_trip(tmp_path):
    transitions, _ = make_replay_buffers(50, 8, 1, 5)
    data = frames(70)  # wraps around: the writer's cursor must come back too
    transitions.extend(data)
    save_checkpoint(tmp_path / "c", {"buffer.pt": buffer_state(transitions)})
    fresh, _ = make_replay_buffers(50, 8, 1, 5)
    load_buffer_state(fresh, load_checkpoint_files(tmp_path / "c", ("buffer.pt",))["buffer.pt"])
    assert len(fresh) == 50
    assert torch.equal(fresh.storage[:50]["observation"], transitions.storage[:50]["observation"])
    assert fresh.writer.state_dict() == transitions.writer.state_dict()


@pytest.mark.parametrize("state", ["tmp_incomplete", "old_and_tmp_complete", "old_and_tmp_incomplete", "old_and_final"])
def test_an_interrupted_write_never_loses_the_previous_checkpoint(tmp_path, state):
    path = tmp_path / "checkpoint"
    save_checkpoint(path, {"state.pt": {"frames": 1}}, info={"frames": 1})
    save_checkpoint(tmp_path / "next", {"state.pt": {"frames": 2}}, info={"frames": 2})
    tmp, old = tmp_path / "checkpoint.tmp", tmp_path / "checkpoint.old"
    if state == "tmp_incomplete":  # killed while writing the new files
        tmp.mkdir()
        (tmp / "state.pt").write_bytes(b"half")
        expected = 1
    elif state == "old_and_tmp_complete":  # killed between the two renames
        path.rename(old)
        (tmp_path / "next").rename(tmp)
        expected = 2
    elif state == "old_and_tmp_incomplete":
        path.rename(old)
        tmp.mkdir()
        expected = 1
    else:  # killed before the previous one was deleted
        path.rename(old)
        (tmp_path / "next").rename(path)
        expected = 2
    found, why = find_checkpoint(path)
    assert found is not None and why
    assert recover_checkpoint(path) == path
    assert load_checkpoint_files(path, ("state.pt",))["state.pt"] == {"frames": expected}
    assert not tmp.exists() and not old.exists()


@pytest.mark.parametrize("damage,cause", [
    ("truncate", r"it holds 5 bytes, \d+ were written: truncated or overwritten"),
    ("alter", "its SHA-256 differs"),
    ("delete", "the file is missing"),
])
def test_a_corrupt_checkpoint_names_the_file_and_the_cause(tmp_path, damage, cause):
    save_checkpoint(tmp_path / "checkpoint", {"state.pt": {"x": torch.zeros(100)}})
    file = tmp_path / "checkpoint" / "state.pt"
    if damage == "truncate":
        file.write_bytes(b"trunc")
    elif damage == "alter":
        raw = bytearray(file.read_bytes())
        raw[-10] ^= 0xFF
        file.write_bytes(bytes(raw))
    else:
        file.unlink()
    with pytest.raises(CheckpointError, match=f"cannot resume from {file}: {cause}") as info:
        load_checkpoint_files(tmp_path / "checkpoint", ("state.pt",))
    assert info.value.path == file and "configuration" not in str(info.value)


# ----------------------------------------------------------------------------- the recipe
def config(run_dir, *overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
        return compose("config", overrides=[f"run_dir={run_dir}", *faults.TINY, *overrides])


def test_resuming_with_other_hyperparameters_is_refused_with_the_diff(tmp_path, capsys):
    recipe.run(config(tmp_path, "collector.total_frames=20"))
    saved = (tmp_path / "config.yaml").read_text()
    with pytest.raises(ValueError, match=r"(?s)other hyperparameters.*agent.beta: 0.05 -> 0.3\n  buffer.batch_size: 16 -> 8"):
        recipe.run(config(tmp_path, "collector.total_frames=20", "agent.beta=0.3", "buffer.batch_size=8"))
    with pytest.raises(ValueError, match="agent.weighting: 'per_decision_self_normalized' -> 'multiple'"):
        recipe.run(config(tmp_path, "collector.total_frames=20", "agent.weighting=multiple"))
    capsys.readouterr()
    # the documented keys may change: a longer run, other evaluations, another logger setting, threads
    result = recipe.run(config(tmp_path, "collector.total_frames=40", "eval.episodes=2", "threads=1", "checkpoint.every_frames=20"))
    assert result["frames"] == 40
    out = capsys.readouterr().out.splitlines()
    assert out[0] == f"resuming {tmp_path} from frame 20: checkpoint {tmp_path / 'checkpoint'} (the latest checkpoint)"
    assert "  resumed with collector.total_frames: 20 -> 40" in out
    assert (tmp_path / "config.yaml").read_text() == saved  # the configuration the run started with


@pytest.mark.parametrize("experiment,override", [
    ("clis", "agent.bc_coef=0.3"), ("clis_original", "agent.bc_coef=0.3"), ("single", "agent.bc_coef=0.3"),
    ("clis_original", "agent.weighting=multiple"),
])
def test_an_override_the_experiment_ignores_is_an_error(tmp_path, experiment, override):
    key = override.split("=")[0].split(".")[1]
    with pytest.raises(ValueError, match=rf"experiment=\S+ fixes experiment.{key}=.*so {override.split('=')[0]}=.*would be ignored"):
        recipe.preflight(config(tmp_path / "run", f"experiment={experiment}", override))
    recipe.preflight(config(tmp_path / "run", f"experiment={experiment}", f"experiment.{override.split('.', 1)[1]}"))
    recipe.preflight(config(tmp_path / "run", "experiment=crail", override))  # crail follows agent.*
    assert not (tmp_path / "run").exists()


def test_a_bad_override_leaves_the_filesystem_untouched_with_hydra(tmp_path):
    run_dir = tmp_path / "run"
    out = subprocess.run([sys.executable, str(ROOT / "recipes" / "train.py"), f"run_dir={run_dir}", "env.task=halfcheeta"],
                         capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert out.returncode == 1
    assert "Unknown task 'halfcheeta'; valid tasks" in out.stderr
    assert list(tmp_path.iterdir()) == []  # no run_dir, no hydra/, no train.log, no outputs/


def test_a_second_process_in_a_run_folder_is_refused_and_a_killed_holder_frees_it(tmp_path, hold_elsewhere):
    from crail_torchrl.learner.run_lock import RunFolderInUse, check_run_folder_free, hold_run_folder

    run_dir = tmp_path / "run"
    frames = recipe.run(config(run_dir))["frames"]  # a finished run: its folder is free again once run() returns
    files = lambda: {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file() and p.name != ".lock"}  # noqa: E731
    before = files()
    holder = hold_elsewhere(run_dir)
    with pytest.raises(RunFolderInUse, match=f"is in use by another process \\(pid {holder.pid}\\)"):
        recipe.run(config(run_dir))
    with pytest.raises(RunFolderInUse, match=str(run_dir)):
        with hold_run_folder(run_dir):
            pass
    assert files() == before  # nothing written
    holder.kill()  # SIGKILL: the operating system drops the lock with its holder
    holder.wait()
    check_run_folder_free(run_dir)
    with hold_run_folder(run_dir), hold_run_folder(run_dir):  # one process may hold its folder twice
        check_run_folder_free(run_dir)
    assert recipe.run(config(run_dir))["frames"] == frames  # the finished run, rerun


def test_csv_truncation_drops_later_and_cut_rows(tmp_path):
    log = tmp_path / "scalars" / "eval" / "x.csv"
    log.parent.mkdir(parents=True)
    log.write_text("20,1.0\n40,2.0\n60,3.0\n8")  # "8": the start of "80,..." that a kill cut
    (tmp_path / "scalars" / "y.csv").write_text("60,1.0\n")
    assert recipe.truncate_csv_logs(tmp_path / "scalars", 40) == 3
    assert log.read_text() == "20,1.0\n40,2.0\n"
    assert not (tmp_path / "scalars" / "y.csv").exists()


def _reference(tmp_path):
    recipe.run(config(tmp_path / "reference"))
    return faults.snapshot(tmp_path / "reference")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return _reference(tmp_path_factory.mktemp("fault"))


@pytest.mark.parametrize("kill_at", [
    "evaluate:2",  # during the first evaluation, before the first checkpoint
    "evaluate:11",  # during the evaluation at frame 60, after the checkpoint at 40
    "rename:3",  # during the second checkpoint write, between its two renames
])
def test_sigkill_then_rerun_logs_every_step_once(tmp_path, reference, kill_at, capsys):
    run_dir = tmp_path / "run"
    code, text = faults.run_child(run_dir, faults.TINY, kill_at=kill_at)
    assert code == -9, text
    found = find_checkpoint(run_dir / "checkpoint")[0]
    capsys.readouterr()
    recipe.run(config(run_dir))  # the same command again
    first = capsys.readouterr().out.splitlines()[0]
    got = faults.snapshot(run_dir)
    assert faults.compare(reference, got) == []
    if found is not None:
        assert first.startswith(f"resuming {run_dir} from frame ") and f"checkpoint {found}" in first
    else:
        assert first == f"{run_dir} holds no checkpoint: starting at frame 0, its log rows are rewritten"


def test_rerunning_a_finished_run_logs_nothing_twice(tmp_path, reference):
    run_dir = tmp_path / "run"
    recipe.run(config(run_dir))
    assert faults.compare(reference, faults.snapshot(run_dir)) == []
    recipe.run(config(run_dir))
    assert faults.compare(reference, faults.snapshot(run_dir)) == []
    assert json.loads((run_dir / "checkpoint" / "manifest.json").read_text())["info"] == {"frames": 60, "stored": 60}


def test_keys_another_config_version_added_or_removed_are_allowed_and_printed(tmp_path, capsys):
    recipe.run(config(tmp_path, "collector.total_frames=20"))
    saved = tmp_path / "config.yaml"
    text = saved.read_text()
    assert "  mixing_value: soft\n" in text
    saved.write_text(text.replace("  mixing_value: soft\n", "  retired_key: 1\n"))  # an older recipe's config
    capsys.readouterr()
    recipe.run(config(tmp_path, "collector.total_frames=20"))
    out = capsys.readouterr().out
    assert "  resumed with agent.mixing_value: '<absent>' -> 'soft'" in out
    assert "  resumed with agent.retired_key: 1 -> '<absent>'" in out
