"""bench/protocol_table.py on run folders written by hand: AUC and spread computed from their definition."""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def write_run(root: Path, name: str, curves: dict[str, list[tuple[int, float]]]):
    for policy, rows in curves.items():
        path = root / name / "logs" / "scalars" / "eval" / policy / "return.csv"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("".join(f"{s},{v}\n" for s, v in rows))


def test_auc_is_the_mean_from_5k_to_20k_and_the_spread_is_over_seeds(tmp_path):
    # the evaluation at 0 frames is left out: s0 (10 + 20 + 30 + 40) / 4 = 25, s1 100 / 4 = 25, s2 180 / 4 = 45
    write_run(tmp_path, "crail_arbiter_s0", {"mixture": [(0, -999), (5000, 10), (10000, 20), (15000, 30), (20000, 40)]})
    write_run(tmp_path, "crail_arbiter_s1", {"mixture": [(0, 999), (5000, 0), (10000, 0), (15000, 0), (20000, 100)]})
    write_run(tmp_path, "crail_arbiter_s2", {"mixture": [(5000, 30), (10000, 40), (15000, 50), (20000, 60)]})
    write_run(tmp_path, "crail_own_s0", {"mixture": [(5000, 1), (10000, 1)]})  # not at 20k yet
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "protocol_table.py"), *sorted(map(str, tmp_path.iterdir()))],
                         capture_output=True, text=True, check=True).stdout
    assert "| crail_arbiter | mixture | s0 25, s1 25, s2 45 | 32 (25 to 45) | 67 (40 to 100) |" in out, out
    assert "crail_own" not in out  # a run without its final evaluation has no AUC yet
