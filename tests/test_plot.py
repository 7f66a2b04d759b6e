"""recipes/plot.py on fake run folders laid out as recipes/train.py writes them."""
import csv
import doctest
import json
from pathlib import Path

import numpy as np
import pytest

# under pytest-xdist (make test) this file's tests share one worker, which builds the module's fixture once
pytestmark = pytest.mark.xdist_group("plot")

PLOT_PY = Path(__file__).resolve().parents[1] / "recipes" / "plot.py"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TASK = "HalfCheetah-v5"


@pytest.fixture(scope="module")
def plot():
    from crail_torchrl.recipe import plots

    return plots


def write_csv(path: Path, rows, tail: str = "") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{s},{v}\n" for s, v in rows) + tail)


def make_run(root: Path, name: str, label: str, seed: int, modules: list[str], evals: dict, weights: dict,
             task_id: str = TASK, tails: dict | None = None) -> Path:
    """A run folder: run.json and ``step,value`` CSVs; ``tails`` appends raw text to an eval file."""
    run_dir = root / name
    run_dir.mkdir(parents=True)
    (run_dir / "run.json").write_text(json.dumps({
        "label": label, "experiment": label, "task": "halfcheetah", "task_id": task_id,
        "backend": "gymnasium", "seed": seed, "modules": modules}))
    (run_dir / "config.yaml").write_text("seed: 0\neval:\n  every_frames: 1000\n  episodes: 10\n")
    scalars = run_dir / "logs" / "scalars"
    for module, rows in evals.items():
        write_csv(scalars / "eval" / module / "return.csv", rows, (tails or {}).get(module, ""))
    for module, rows in weights.items():
        write_csv(scalars / "weights" / f"{module}.csv", rows)
    write_csv(scalars / "train" / "episode_return.csv", [(1000, -3.0), (2000, 1.0)])
    write_csv(scalars / "loss" / "sac_nn" / "loss_actor.csv", [(1000, 0.5)])
    return run_dir


@pytest.fixture
def runs(tmp_path):
    """Two seeds of "crail" (different eval frames) and one seed of "single:sac_rbf"."""
    root = tmp_path / "runs"
    modules = ["sac_nn", "sac_rbf"]
    w = [(s, 0.2 + 0.6 * s / 10000) for s in range(100, 10001, 100)]
    weights = {"sac_nn": w, "sac_rbf": [(s, 1 - v) for s, v in w]}
    # seed 0: mixture return = frames / 100 on 0..10000, then a line cut off mid-write
    s0 = {"mixture": [(s, s / 100) for s in range(0, 10001, 1000)],
          "sac_nn": [(s, s / 200) for s in range(0, 10001, 1000)],
          "sac_rbf": [(s, 30.0) for s in range(0, 10001, 1000)]}
    make_run(root, "crail_s0", "crail", 0, modules, s0, weights, tails={"mixture": "11000,99", "sac_nn": "110"})
    # seed 1: return = frames / 100 + 10 on 0..12000 every 500 frames; the common range is 0..10000
    s1 = {"mixture": [(s, s / 100 + 10) for s in range(0, 12001, 500)],
          "sac_nn": [(s, s / 200) for s in range(0, 12001, 500)]}  # sac_rbf eval missing in this seed
    make_run(root, "crail_s1", "crail", 1, modules, s1, weights)
    # a module trained alone: its own eval curve counts, not the mixture's
    single = {"sac_rbf": [(2000, 0.0), (4000, 20.0), (6000, 20.0)], "mixture": [(2000, -1.0), (6000, -1.0)]}
    make_run(root, "single_s0", "single:sac_rbf", 0, ["sac_rbf"], single, {"sac_rbf": [(2000, 1.0)]})
    return root


def assert_png(path: Path) -> None:
    assert path.is_file(), path
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, path
    assert len(data) > 5000, (path, len(data))


def read_summary(path: Path) -> dict:
    with path.open() as f:
        return {row["label"]: row for row in csv.DictReader(f)}


def test_doctests(plot):
    result = doctest.testmod(plot, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0


def test_read_scalar_csv_skips_partial_and_bad_lines(plot, tmp_path):
    path = tmp_path / "r.csv"
    path.write_text("step,value\n0,1.5\nnot a line\n100,nan\n200,2.5\n300,4")  # last line unterminated
    steps, values = plot.read_scalar_csv(path)
    np.testing.assert_array_equal(steps, [0, 200])
    np.testing.assert_array_equal(values, [1.5, 2.5])
    path.write_text("5,1\n")
    assert plot.read_scalar_csv(path)[0].tolist() == [5.0]  # a single row; the cache sees the rewrite
    assert plot.read_scalar_csv(tmp_path / "missing.csv")[0].size == 0


def test_main_writes_figures_and_summary(plot, runs, tmp_path, capsys):
    out = tmp_path / "figs"
    written = plot.main([str(runs), "--out", str(out)])  # a parent folder: run.json found below it
    names = sorted(p.name for p in written)
    assert names == sorted([
        f"learning_curves_{TASK}.png", f"modules_crail_{TASK}.png", f"weights_crail_{TASK}.png",
        f"summary_{TASK}.csv"])
    printed = capsys.readouterr().out.split()
    assert printed == [str(p) for p in written]
    for path in written:
        if path.suffix == ".png":
            assert_png(path)

    rows = read_summary(out / f"summary_{TASK}.csv")
    assert list(rows["crail"]) == plot.SUMMARY_COLUMNS
    crail, single = rows["crail"], rows["single:sac_rbf"]
    # mean of s/100 and s/100 + 10 over the shared 0..10000: final (100 + 110) / 2, mean over training 50 + 5
    assert (crail["curve"], crail["seeds"], crail["seed_ids"]) == ("mixture", "2", "0;1")
    assert float(crail["frame_start"]) == 0 and float(crail["frame_end"]) == 10000
    assert float(crail["final_return"]) == pytest.approx(105.0)
    assert float(crail["final_return_std"]) == pytest.approx(5.0)
    assert float(crail["auc_mean_return"]) == pytest.approx(55.0)
    # 0 -> 20 over 2000..4000, then 20 until 6000: area (10 + 20) * 2000 over a span of 4000
    assert (single["curve"], single["seeds"]) == ("sac_rbf", "1")
    assert float(single["frame_start"]) == 2000 and float(single["frame_end"]) == 6000
    assert float(single["final_return"]) == pytest.approx(20.0)
    assert float(single["auc_mean_return"]) == pytest.approx(15.0)


def test_options_and_several_tasks(plot, runs, tmp_path):
    make_run(runs, "hopper_s0", "crail", 0, ["sac_nn", "sac_rbf"], {"mixture": [(0, 1.0), (1000, 3.0)]},
             {"sac_nn": [(1000, 0.5)], "sac_rbf": [(1000, 0.5)]}, task_id="Hopper-v5")
    write_csv(runs / "crail_s1" / "logs" / "scalars" / "train" / "mass_scale.csv", [(5000, 3.0)])  # Sec. 4.2 marker
    out = tmp_path / "figs"
    written = plot.main([str(runs / "crail_s0"), str(runs / "crail_s1"), str(runs / "hopper_s0"), str(runs / "crail_s0"),
                         "--out", str(out), "--smooth", "3", "--band", "std", "--weights-style", "stack",
                         "--max-frames", "8000"])
    names = {p.name for p in written}
    assert {"learning_curves.png", f"learning_curves_{TASK}.png", "learning_curves_Hopper-v5.png",
            "weights_crail_Hopper-v5.png", "summary_Hopper-v5.csv"} <= names
    for path in written:
        if path.suffix == ".png":
            assert_png(path)
    crail = read_summary(out / f"summary_{TASK}.csv")["crail"]
    assert crail["seeds"] == "2"  # crail_s0 given twice is one run
    assert float(crail["frame_end"]) == 8000
    assert float(crail["final_return"]) == pytest.approx(85.0)  # summary ignores --smooth
    assert float(crail["auc_mean_return"]) == pytest.approx(45.0)


def test_pool_seeds_interpolates_on_shared_range(plot):
    a = (np.array([0.0, 10.0, 20.0]), np.array([0.0, 10.0, 20.0]))
    b = (np.array([5.0, 15.0, 30.0]), np.array([0.0, 0.0, 0.0]))
    pooled = plot.pool_seeds([a, b, (np.empty(0), np.empty(0))])
    np.testing.assert_array_equal(pooled.frames, [5, 10, 15, 20])
    np.testing.assert_allclose(pooled.mean, [2.5, 5, 7.5, 10])
    low, high = pooled.low_high
    np.testing.assert_allclose(low, 0)
    np.testing.assert_allclose(high, [5, 10, 15, 20])
    with pytest.raises(ValueError, match="share no frame range"):
        plot.pool_seeds([(np.array([0.0, 1.0]), np.zeros(2)), (np.array([2.0, 3.0]), np.zeros(2))])


def test_folder_without_run_json_is_named(plot, tmp_path):
    empty = tmp_path / "not_a_run"
    (empty / "sub").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="not_a_run"):
        plot.find_runs([empty])
    with pytest.raises(SystemExit, match=r"no run\.json in .*not_a_run"):
        plot.main([str(empty), "--out", str(tmp_path / "out")])


def test_empty_scalars_folder_is_explained(plot, tmp_path):
    run_dir = tmp_path / "fresh_run"
    (run_dir / "logs" / "scalars").mkdir(parents=True)
    (run_dir / "run.json").write_text(json.dumps({"label": "crail", "task_id": TASK, "seed": 0,
                                                  "modules": ["sac_nn"]}))
    with pytest.raises(SystemExit, match=r"no scalars to plot.*fresh_run"):
        plot.main([str(run_dir), "--out", str(tmp_path / "out")])


def test_baselines_are_drawn_at_their_mean_over_seeds(plot, runs, monkeypatch):
    (runs / "crail_s0" / "baselines.json").write_text(json.dumps({"zero action": -1.0, "uniform random": -300.0}))
    # the episode count the recipe writes beside them is no baseline
    (runs / "crail_s1" / "baselines.json").write_text(
        json.dumps({"zero action": 3.0, "uniform random": -200.0, "episodes": 10}))
    lines = []
    monkeypatch.setattr(plot.plt.Axes, "axhline", lambda ax, y, **kw: lines.append((kw["label"], y)))
    crail = [r for r in plot.find_runs([runs]) if r.label == "crail"]
    (runs / "figures").mkdir()
    plot.plot_modules(crail, runs / "figures")
    assert sorted(lines) == [("uniform random (-250)", -250.0), ("zero action (1)", 1.0)]


def test_summary_gives_the_return_at_fixed_frames_over_seeds(plot, runs, tmp_path):
    out = tmp_path / "figs"
    plot.main([str(runs), "--out", str(out), "--at", "2500", "20000"])
    row = read_summary(out / f"summary_{TASK}.csv")["crail"]
    # seed 0: 25, seed 1: 35 at frame 2500 -> mean 30, population std 5; 20000 is past the shared range
    assert float(row["return_at_2500"]) == pytest.approx(30.0)
    assert float(row["return_at_2500_std"]) == pytest.approx(5.0)
    assert row["return_at_20000"] == "" and row["return_at_20000_std"] == ""
