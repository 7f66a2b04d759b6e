"""bench/rank_agreement.py on a run folder written by hand: Spearman's rho from the formula."""
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def write(path: Path, rows):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{s},{v}\n" for s, v in rows))


def test_rho_is_spearmans_over_the_window_before_each_evaluation(tmp_path):
    run = tmp_path / "run"
    modules = ["a", "b", "c"]
    (run).mkdir()
    (run / "run.json").write_text(json.dumps({"modules": modules}))
    scalars = run / "logs" / "scalars"
    # weights over the window (5000, 10000]: a 0.5, b 0.3, c 0.2 (the batch before the window is left out)
    for m, (early, w1, w2) in zip(modules, [(0.0, 0.4, 0.6), (0.9, 0.3, 0.3), (0.1, 0.3, 0.1)]):
        write(scalars / "weights" / f"{m}.csv", [(5000, early), (7500, w1), (10000, w2)])
    # returns at 10k: a 10, b 30, c 20 -> rank differences (2, -1, -1): rho = 1 - 6 * 6 / (3 * 8) = -0.5
    for m, r in zip(modules, [10.0, 30.0, 20.0]):
        write(scalars / "eval" / m / "return.csv", [(0, 0.0), (10000, r)])
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "rank_agreement.py"), str(run), "--from", "10000"],
                         capture_output=True, text=True, check=True).stdout
    assert "rho -0.50" in out, out
    assert "a 0.50/10, b 0.30/30, c 0.20/20" in out, out


def test_a_folder_without_weights_is_named(tmp_path):
    (tmp_path / "run.json").write_text(json.dumps({"modules": ["a"]}))
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "rank_agreement.py"), str(tmp_path)],
                          capture_output=True, text=True)
    assert proc.returncode != 0 and "not a mixture run folder (no logs/scalars/weights)" in proc.stderr
