"""Evaluation videos: real headless MuJoCo rendering on both backends, a few frames each."""
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from crail_torchrl.envs import make_env
from crail_torchrl.modules import UniformRandomPolicy
from crail_torchrl.record import (
    MODULE_COLORS, MujocoRenderer, NoGLBackendError, annotate_modules, record_episode, video_fps, write_video,
)

from scripts import recipe_script
from test_recipes import config, recipe  # the recipe and its tiny budgets

RECIPES = Path(__file__).resolve().parents[1] / "recipes"

BACKENDS = ["gymnasium", "dm_control"]


def _rgb(hex_color):
    return np.array([int(hex_color[i:i + 2], 16) for i in (1, 3, 5)])


@pytest.mark.parametrize("backend", BACKENDS)
def test_record_episode_renders_the_moving_body(backend):
    env = make_env("halfcheetah", backend, seed=0)
    with MujocoRenderer(env, width=64, height=48) as renderer:
        episode = record_episode(env, UniformRandomPolicy(env.full_action_spec["action"]), 7, renderer, frame_skip=3)
    assert episode.steps == [0, 3, 6, 7]  # the initial state, every 3rd, and the last
    assert episode.frames.shape == (4, 48, 64, 3) and episode.frames.dtype == np.uint8
    assert episode.rollout.shape == (7,)
    assert episode.frames.std() > 10  # a scene, not a blank buffer
    assert np.abs(episode.frames[0].astype(int) - episode.frames[-1]).mean() > 0.5  # the body moved


def test_renderer_rejects_bad_sizes_and_cameras():
    env = make_env("halfcheetah", "gymnasium")
    with pytest.raises(ValueError, match="video width must be an even integer >= 2.*got 65"):
        MujocoRenderer(env, width=65)
    with pytest.raises(ValueError, match="exceeds the model's offscreen buffer 640x480"):
        MujocoRenderer(env, width=1024, height=768)
    with pytest.raises(ValueError, match=r"Unknown camera 'top'; valid cameras: \[0\] or \['track'\]"):
        MujocoRenderer(env, camera="top")


def test_disabled_gl_is_a_clear_error(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "disable")
    with pytest.raises(NoGLBackendError, match="MUJOCO_GL='disable' disables rendering"):
        MujocoRenderer(make_env("halfcheetah", "dm_control"))
    monkeypatch.setenv("MUJOCO_GL", "vulkan")
    with pytest.raises(NoGLBackendError, match="Unknown MUJOCO_GL='vulkan'; valid backends"):
        MujocoRenderer(make_env("halfcheetah", "dm_control"))


def _tinted(image, hex_color):
    """How many pixels have the hue of ``hex_color`` (text is antialiased over black: same direction, any brightness)."""
    pixels, color = image.reshape(-1, 3).astype(float), _rgb(hex_color).astype(float)
    norm = np.linalg.norm(pixels, axis=-1)
    cosine = pixels @ color / np.maximum(norm * np.linalg.norm(color), 1e-9)
    return int(((cosine > 0.995) & (norm > 60)).sum())


def test_annotation_colours_the_acting_module():
    frames = np.zeros((3, 96, 120, 3), dtype=np.uint8)
    acting = torch.tensor([0] * 5 + [2] * 5)  # module 0 for 5 steps, then module 2
    out = annotate_modules(frames, [0, 5, 10], ["a", "b", "c"], acting, title="mixture")
    bar = out[0, -4]  # a row of the bar
    assert (bar[10] == _rgb(MODULE_COLORS[0])).all() and (bar[110] == _rgb(MODULE_COLORS[2])).all()
    assert (out[1, -4, 59:61] == 255).all()  # the frame's step marked at the middle
    captions = out[:, :-8]  # the caption's colour follows the module that chose the last action
    assert _tinted(captions[1], MODULE_COLORS[0]) > 10 and _tinted(captions[1], MODULE_COLORS[2]) == 0
    assert _tinted(captions[2], MODULE_COLORS[2]) > 10 and _tinted(captions[2], MODULE_COLORS[0]) == 0
    with pytest.raises(ValueError, match=r"module indices \[3\] are out of range for the 3 modules"):
        annotate_modules(frames, [0, 5, 10], ["a", "b", "c"], [0, 3])
    with pytest.raises(ValueError, match="acting=None is for one module acting alone"):
        annotate_modules(frames, [0, 5, 10], ["a", "b"])


def test_write_video_formats_and_a_1000_step_episode_stays_small(tmp_path):
    env = make_env("halfcheetah", "dm_control", seed=0)
    with MujocoRenderer(env) as renderer:  # the recipe's default size, 256x192
        episode = record_episode(env, UniformRandomPolicy(env.full_action_spec["action"]), 60, renderer, frame_skip=2)
    frames = annotate_modules(episode.frames, episode.steps, ["random"], title="random")
    mp4 = write_video(tmp_path / "v.mp4", frames, video_fps(env, 2))
    gif = write_video(tmp_path / "v.gif", frames, 10)
    for path in (mp4, gif):
        back = iio.imread(path)
        assert back.shape[0] == len(frames) == 31 and back.shape[1:3] == (192, 256)
    assert video_fps(env, 2) == 50.0  # dm_control's cheetah: 0.01 s a step, real time
    # a 1,000-step episode (501 frames) at this rate stays under 3 MB
    assert mp4.stat().st_size / len(frames) * 501 < 3e6
    with pytest.raises(ValueError, match=r"Unknown video format '.avi'.*valid formats: \['mp4', 'gif'\]"):
        write_video(tmp_path / "v.avi", frames, 10)


@pytest.mark.parametrize("backend", BACKENDS)
def test_train_records_the_mixture_and_every_module(tmp_path, backend):
    cfg = config(tmp_path, "experiment=cpg", f"env.backend={backend}", "eval.video=true", "eval.video_modules=true",
                 "eval.video_width=64", "eval.video_height=48")
    result = recipe.run(cfg)
    names = ["reinforce_base", "reinforce_wide", "reinforce_deep", "cpg", "mixture"]
    expected = {str(tmp_path / "videos" / f"{n}_{s}.mp4") for n in names for s in (20, 40)}
    assert set(result["videos"]) == expected
    for path in expected:  # 10 evaluation steps, every 2nd rendered: 6 frames
        assert iio.imread(path).shape == (6, 48, 64, 3)
    # the CSV logger's own video folder holds the same movies
    logged = tmp_path / "logs" / "videos" / "eval" / "mixture" / "video_40.mp4"
    assert logged.read_bytes() == (tmp_path / "videos" / "mixture_40.mp4").read_bytes()


def test_train_without_gl_goes_on_without_videos(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MUJOCO_GL", "disable")
    result = recipe.run(config(tmp_path, "experiment=single", "experiment.module=sac-nn", "eval.video=true"))
    assert result["frames"] == 40 and result["videos"] == [] and result["figures"]
    assert "eval.video=true, but no video can be rendered here" in capsys.readouterr().out
    assert not (tmp_path / "videos").exists()


@pytest.mark.parametrize("override,message", [
    ("eval.video=yes", "eval.video must be true or false, got 'yes'"),
    ("eval.video_width=100.5", "eval.video_width must be an even integer >= 2"),
    ("eval.video_height=47", "eval.video_height must be an even integer >= 2 .*got 47"),
    ("eval.video_frame_skip=0", "eval.video_frame_skip must be a positive integer, got 0"),
    ("eval.video_fps=-1", r"eval.video_fps must be null \(real time\) or a number > 0, got -1"),
])
def test_bad_video_settings_are_named(tmp_path, override, message):
    with pytest.raises(ValueError, match=message):
        recipe.validate(config(tmp_path, override))


def test_video_of_a_trained_run(tmp_path):
    video = recipe_script("video")
    run_dir = tmp_path / "run"
    recipe.run(config(run_dir, "experiment=cpg"))
    out = video.main([str(run_dir), "--out", str(tmp_path / "v.gif"), "--steps", "6", "--width", "64", "--height", "48"])
    assert iio.imread(out).shape == (4, 48, 64, 3)  # steps 0, 2, 4, 6
    with pytest.raises(SystemExit, match=r"Unknown policy 'sac'; valid policies: \['mixture', 'mixture_stochastic', "
                                         r"'reinforce_base'"):
        video.main([str(run_dir), "--out", str(tmp_path / "v.mp4"), "--policy", "sac"])
