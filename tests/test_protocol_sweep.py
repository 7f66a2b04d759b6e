"""bench/protocol.py: a tiny sweep of two configurations through the recipe, two runs at once, resumed and
exported; its report checked against the runs' own CSVs."""
import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "bench" / "protocol.py"
TINY = ["--frames", "40", "--every", "20", "--episodes", "2"]
RECIPE_TINY = ["collector.frames_per_batch=20", "eval.max_episode_steps=10", "buffer.batch_size=16",
               "agent.seq_len=10", "agent.num_sequences=2", "buffer.capacity=1000", "agent.rbf_fit_frames=0"]


def run(*args, check=True):
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, check=check,
                          env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})


def curve(path: Path) -> dict[int, float]:
    return {int(float(s)): float(v) for s, v in csv.reader(path.open())}


@pytest.mark.xdist_group("protocol_sweep")
def test_sweep_runs_resumes_exports_and_reports_from_the_csvs(tmp_path):
    runs, docs = tmp_path / "runs", tmp_path / "docs"
    args = ["--configs", "crail_arbiter_gap_b6", "single_dpg-nn", "--seeds", "0", *TINY, "--runs", str(runs)]
    out = run("sweep", *args, "--jobs", "2", "--export", str(docs), "--", *RECIPE_TINY).stdout
    mixture, alone = "crail_arbiter_gap_b6_HalfCheetah-v5_s0", "single_dpg-nn_HalfCheetah-v5_s0"
    assert f"{mixture}: done" in out and f"{alone}: done" in out, out
    config = (runs / mixture / "config.yaml").read_text()
    assert "mixing_source: arbiter" in config and "beta: 6.0" in config and "scale: gap" in config
    assert "same_initial_states: true" in config and "stochastic_modules: true" in config
    assert "module: dpg-nn" in (runs / alone / "config.yaml").read_text()
    # the summaries: evaluations and weights, no checkpoint, losses or timings
    for name in (mixture, alone):
        exported = docs / name
        assert (exported / "baselines.json").is_file() and not (exported / "checkpoint").exists()
        assert not (exported / "logs" / "scalars" / "loss").exists() and not list(exported.rglob("*seconds*.csv"))
        assert (exported / "logs" / "scalars" / "weights").is_dir()
    rerun = run("sweep", *args, "--", *RECIPE_TINY).stdout
    assert f"{mixture}: finished before, skipped" in rerun and f"{alone}: finished before, skipped" in rerun, rerun
    # another machine: no run folders, the summaries under --export
    elsewhere = run("sweep", *args[:-1], str(tmp_path / "new_runs"), "--export", str(docs), "--", *RECIPE_TINY).stdout
    assert f"{mixture}: finished before, skipped" in elsewhere and f"{alone}: finished before, skipped" in elsewhere
    assert not (tmp_path / "new_runs" / mixture).exists()
    # the report, by hand from the exported CSVs: AUC = mean of the evaluations at 20 and 40 frames
    report = run("report", str(docs), *TINY, "--seeds", "0", "--figure", str(tmp_path / "figures")).stdout
    ev = docs / mixture / "logs" / "scalars" / "eval"
    pi_bar = curve(ev / "mixture_stochastic" / "return.csv")
    auc = (pi_bar[20] + pi_bar[40]) / 2
    assert f"| crail_arbiter_gap_b6_HalfCheetah-v5 | mixture_stochastic | s0 {auc:.0f} |" in report, report
    own = curve(docs / alone / "logs" / "scalars" / "eval" / "dpg_nn" / "return_stochastic.csv")
    alone_auc = (own[20] + own[40]) / 2
    verdict = "met" if auc >= alone_auc else "not met"
    assert (f"pi_bar AUC {auc:.0f} over 1 seed(s), {auc:.0f} to {auc:.0f} >= best module alone, stochastic "
            f"(single_dpg-nn) {alone_auc:.0f} over 1 seed(s), {alone_auc:.0f} to {alone_auc:.0f}: {verdict}") in report
    assert "against crail_own: not run yet" in report
    modules = json.loads((docs / mixture / "run.json").read_text())["modules"]
    top, best = max((curve(ev / m / "return.csv")[40], m) for m in modules)
    greedy = curve(ev / "mixture" / "return.csv")[40]
    assert f"{mixture}: greedy mixture {greedy:.0f} at 40, its best module {best} {top:.0f}" in report
    assert f"within 100 of its run's best module at 40: {int(greedy >= top - 100)} of 1 run(s)" in report
    assert "rank agreement from 20 frames, crail_arbiter_gap_b6: mean" in report
    # a figure for the mixture run, none for the module alone
    assert (tmp_path / "figures" / f"rank_{mixture}.png").read_bytes()[:4] == b"\x89PNG"
    assert not (tmp_path / "figures" / f"rank_{alone}.png").exists()


def test_unknown_configuration_is_refused_with_the_valid_ones(tmp_path):
    result = run("sweep", "--configs", "crail_arbiter_b6", "--runs", str(tmp_path / "runs"), check=False)
    assert result.returncode == 2
    assert "unknown configurations ['crail_arbiter_b6']; valid: ['crail_arbiter_gap_b6', 'crail_own'" in result.stderr
    assert not (tmp_path / "runs").exists()
