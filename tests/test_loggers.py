"""The same run with each logger: the same figures and summary, and the videos reach each logger."""
import io

import imageio.v3 as iio
import pytest

from test_recipes import config, recipe, scalar_rows  # the recipe and its tiny budgets

# under pytest-xdist (make test) this file's tests share one worker, which builds the module's fixture once
pytestmark = pytest.mark.xdist_group("loggers")

LOGGERS = ["csv", "tensorboard", "wandb"]
VIDEO = ["eval.video=true", "eval.video_width=64", "eval.video_height=48"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """One tiny cpg run per logger, same seed; W&B offline (no network)."""
    mp = pytest.MonkeyPatch()
    mp.setenv("WANDB_MODE", "offline")
    mp.setenv("WANDB_SILENT", "true")
    out = {}
    try:
        for backend in LOGGERS:
            run_dir = tmp_path_factory.mktemp(backend)
            out[backend] = run_dir, recipe.run(config(run_dir, "experiment=cpg", f"logger.backend={backend}", *VIDEO))
    finally:
        mp.undo()
    return out


@pytest.mark.parametrize("backend", LOGGERS)
def test_every_logger_makes_the_figures_and_summary(runs, backend):
    run_dir, result = runs[backend]
    names = sorted(p.name for p in (run_dir / "figures").iterdir())
    assert names == ["learning_curves_HalfCheetah-v5.png", "modules_cpg_HalfCheetah-v5.png",
                     "summary_HalfCheetah-v5.csv", "weights_cpg_HalfCheetah-v5.png"]
    assert sorted(result["figures"]) == sorted(str(run_dir / "figures" / n) for n in names)
    # the CSV copy of the scalars, whatever the logger: each step once
    assert [s for s, _ in scalar_rows(run_dir, "eval/mixture/return")] == [20, 40]
    csv_dir, _ = runs["csv"]
    assert (run_dir / "figures" / "summary_HalfCheetah-v5.csv").read_text() == \
        (csv_dir / "figures" / "summary_HalfCheetah-v5.csv").read_text()
    assert [r for _, r in scalar_rows(run_dir, "eval/mixture/return")] == \
        [r for _, r in scalar_rows(csv_dir, "eval/mixture/return")]


def test_tensorboard_holds_the_scalars_and_the_video(runs):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run_dir, _ = runs["tensorboard"]
    (events,) = {p.parent for p in (run_dir / "logs").rglob("events.out.tfevents*")}
    acc = EventAccumulator(str(events), size_guidance={"images": 0, "scalars": 0})
    acc.Reload()
    assert [e.step for e in acc.Scalars("eval/mixture/return")] == [20, 40]
    images = acc.Images("eval/mixture/video")
    assert [e.step for e in images] == [20, 40]
    gif = images[-1].encoded_image_string
    assert gif[:6] == b"GIF89a" and iio.imread(io.BytesIO(gif), extension=".gif").shape == (6, 48, 64, 3)


def test_wandb_offline_holds_the_scalars_and_the_video(runs):
    run_dir, result = runs["wandb"]
    (offline,) = (run_dir / "wandb").glob("offline-run-*")
    videos = sorted((offline / "files" / "media" / "videos" / "eval" / "mixture").glob("video_*.mp4"))
    assert len(videos) == 2  # the evaluations at frames 20 and 40
    assert {v.read_bytes() for v in videos} == {(run_dir / "videos" / f"mixture_{s}.mp4").read_bytes() for s in (20, 40)}
    assert iio.imread(videos[0]).shape == (6, 48, 64, 3)
    (record,) = offline.glob("run-*.wandb")
    data = record.read_bytes()
    assert b"eval/mixture/return" in data and b"weights/cpg" in data and b"eval/mixture/step" in data
