"""bench/prior_vs_sac.py: the mixture and the module alone run through the recipe at a tiny budget, the report
checked against the definitions computed from the run folders' own CSVs, the stock side's CSV written by hand."""
import csv
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "bench" / "prior_vs_sac.py"
TINY = ["--frames", "40", "--every", "20", "--episodes", "2"]
RECIPE_TINY = ["collector.frames_per_batch=20", "eval.max_episode_steps=10", "buffer.batch_size=16",
               "agent.seq_len=10", "agent.num_sequences=2", "buffer.capacity=1000"]


def run(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, check=True,
                          env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}).stdout


def curve(path: Path) -> dict[int, float]:
    return {int(float(s)): float(v) for s, v in csv.reader(path.open())}


@pytest.mark.xdist_group("prior_vs_sac")
def test_report_of_real_tiny_runs_against_the_definitions(tmp_path):
    runs, stock, docs = tmp_path / "runs", tmp_path / "stock", tmp_path / "docs"
    stock.mkdir()
    # the sweep: both recipe sides of seed 0 as two processes at once, the mixture's own overrides to it only,
    # over its kept configuration
    out = run("sweep", *TINY, "--seeds", "0", "--sides", "mixture", "alone", "--jobs", "2", "--runs", str(runs),
              "--stock-dir", str(stock), "--label", "cpg_sac_arbiter", "--export", str(docs),
              "--mixture", "agent.arbiter.n_steps=5", "agent.arbiter.recent_frames=30",
              "--", *RECIPE_TINY, "collector.init_random_frames=20")
    assert "mixture s0: done" in out and "alone s0: done" in out, out
    assert "| mixture (greedy) [cpg_sac_arbiter] | 1 |" in out and "| SAC alone | 1 |" in out, out
    assert (runs / "logs" / "mixture_s0.log").is_file() and (runs / "logs" / "alone_s0.log").is_file()
    mixture_config = (runs / "cpg_sac_arbiter_s0" / "config.yaml").read_text()
    for line in ["mode: episodic", "mixing_source: arbiter", "scale: gap", "beta: 0.25", "num_qvalue_nets: 2",
                 "acted_only: true", "n_steps: 5", "recent_frames: 30"]:
        assert line in mixture_config, line  # prior_vs_sac.KEPT, then the overrides
    alone_config = (runs / "single_sac2_nn256_s0" / "config.yaml").read_text()
    assert "recent_frames: 0" in alone_config and "mixing_source: own" in alone_config  # the mixture's only
    rerun = run("sweep", *TINY, "--seeds", "0", "--sides", "mixture", "alone", "--runs", str(runs),
                "--stock-dir", str(stock), "--label", "cpg_sac_arbiter")
    assert "mixture s0: finished before, skipped" in rerun and "alone s0: finished before, skipped" in rerun, rerun
    # on a machine without the run folders, the exported summaries stand for them, and the report reads them
    elsewhere = run("sweep", *TINY, "--seeds", "0", "--sides", "mixture", "alone", "--runs", str(tmp_path / "new"),
                    "--stock-dir", str(stock), "--label", "cpg_sac_arbiter", "--export", str(docs))
    assert "mixture s0: finished before, skipped" in elsewhere and "alone s0: finished before, skipped" in elsewhere
    assert "| mixture (greedy) [cpg_sac_arbiter] | 1 |" in elsewhere and not (tmp_path / "new").exists(), elsewhere
    (stock / "stock_s0.csv").write_text("frames,return,return_stochastic,seconds\n20,1.0,0.5,3.0\n40,9.0,2.0,7.0\n")
    # the exported summary holds the scalars, not the checkpoint
    exported = docs / "cpg_sac_arbiter_s0"
    assert (exported / "run.json").is_file() and not (exported / "checkpoint").exists()
    assert (exported / "logs" / "scalars" / "train" / "seconds.csv").is_file()
    assert not list(exported.rglob("fps.csv"))
    out = run("report", *TINY, "--runs", str(runs), "--stock-dir", str(stock), "--reach", "5",
              "--figure", str(tmp_path / "f.png"))
    ev = runs / "cpg_sac_arbiter_s0" / "logs" / "scalars" / "eval"
    greedy, cpg = curve(ev / "mixture" / "return.csv"), curve(ev / "cpg" / "return.csv")
    alone = curve(runs / "single_sac2_nn256_s0" / "logs" / "scalars" / "eval" / "sac2_nn256" / "return.csv")
    assert {20, 40} <= set(greedy)

    def fmt(x):
        return f"{x:,.0f}"

    auc = (greedy[20] + greedy[40]) / 2
    row = f"| mixture (greedy) [cpg_sac_arbiter] | 1 | s0 {fmt(auc)} | {fmt(auc)} ({fmt(auc)} to {fmt(auc)}) | {fmt(greedy[40])} |"
    assert row in out, out
    assert f"| SAC alone | 1 | s0 {fmt((alone[20] + alone[40]) / 2)} |" in out
    assert "| stock SAC | 1 | s0 5 | 5 (5 to 5) | 9 | s0 40 (7 s) |" in out  # (1 + 9) / 2; 9 >= 5 first at 40
    assert "| stock SAC, stochastic | 1 | s0 1 | 1 (1 to 1) | 2 | s0 not reached |" in out
    lowest = min((greedy[f] / cpg[f], f) for f in (20, 40))
    assert f"cpg_sac_arbiter: greedy mixture / CPG alone, seed means from 20 frames on: lowest {lowest[0]:.2f}" in out
    assert f"AUC greedy mixture / stock SAC: {auc / 5:.2f}" in out
    assert (tmp_path / "f.png").read_bytes()[:4] == b"\x89PNG"
    # a seed still under way (evaluated at 20 frames, not yet at 40) is shown as such, and the targets wait for it
    shutil.copytree(runs / "cpg_sac_arbiter_s0", runs / "cpg_sac_arbiter_s1", ignore=shutil.ignore_patterns("checkpoint"))
    for path in (runs / "cpg_sac_arbiter_s1" / "logs" / "scalars" / "eval").rglob("*.csv"):
        path.write_text("".join(row for row in path.read_text().splitlines(keepends=True) if float(row.split(",")[0]) <= 20))
    out = run("report", "--frames", "40", "--every", "40", "--episodes", "2", "--runs", str(runs), "--stock-dir", str(stock))
    assert f"| mixture (greedy) [cpg_sac_arbiter] | 2 | s0 {fmt(greedy[40])}, s1 - | - ({fmt(greedy[40])} to " in out, out
    assert "cpg_sac_arbiter: greedy mixture / CPG alone: no evaluation from 40 frames on that every seed has reached" in out


def test_stock_without_a_torchrl_checkout_is_named(tmp_path):
    result = subprocess.run([sys.executable, str(SCRIPT), "stock", "--rl-repo", str(tmp_path)], capture_output=True, text=True)
    assert result.returncode == 1
    assert f"no torchrl SAC recipe under {tmp_path}/sota-implementations/sac: pass --rl-repo" in result.stderr


@pytest.mark.parametrize("args,message", [
    (["--sides", "mixture", "stok"], "unknown sides ['stok']; valid: ['mixture', 'alone', 'stock']"),
    (["--sides", "stock"], "the stock side needs a checkout of pytorch/rl: no sota-implementations/sac under --rl-repo"),
])
def test_a_sweep_refuses_before_it_runs_anything(tmp_path, args, message):
    result = subprocess.run([sys.executable, str(SCRIPT), "sweep", "--runs", str(tmp_path / "runs"), *args],
                            capture_output=True, text=True)
    assert result.returncode == 1 and message in result.stderr, result.stderr
    assert not (tmp_path / "runs").exists()


def test_cheetah_run_report_shows_the_published_sac_at_its_control_steps(tmp_path):
    (tmp_path / "stock_s0.csv").write_text("frames,return,return_stochastic,seconds\n"
                                           "50000,100.0,90.0,10.0\n100000,200.0,150.0,20.0\n")
    run_dir = tmp_path / "cpg_sac_s0"  # a run's summary, as export_summary writes it
    (run_dir / "logs" / "scalars" / "eval" / "mixture").mkdir(parents=True)
    (run_dir / "run.json").write_text("{}")
    (run_dir / "logs" / "scalars" / "eval" / "mixture" / "return.csv").write_text("50000,120.0\n100000,320.0\n")
    out = run("report", "--backend", "dm_control", "--frames", "100000", "--every", "50000", "--runs", str(tmp_path),
              "--stock-dir", str(tmp_path), "--reach", "1000")
    # TD-MPC2's SAC at 100k of its steps, seeds 1 to 3: (362.4 + 236.9 + 331.1) / 3 = 310.13
    assert "| published SAC (TD-MPC2), 100k of its steps = 200k control steps | 3 | s1 -, s2 -, s3 - | - | 310 |" in out, out
    assert "| stock SAC | 1 | s0 150 | 150 (150 to 150) | 200 |" in out, out
    assert ("cpg_sac: at 100,000 frames: greedy mixture 320, SAC alone -, published SAC (TD-MPC2), 100k of its steps = "
            "200k control steps 310 (at twice the control steps of our 100k frames)") in out, out
