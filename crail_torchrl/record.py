"""Videos of evaluation episodes, headless, on both backends, for any torchrl logger.

:class:`MujocoRenderer` renders a :func:`~crail_torchrl.envs.make_env` env
(Gymnasium MuJoCo or dm_control) offscreen, from the model's first camera (a
camera that tracks the body on the paper's tasks), at a fixed resolution.
:func:`record_episode` runs one episode and renders every ``frame_skip``-th
state; :func:`annotate_modules` draws which module acted at each step (a
caption in the module's colour and a bar of the whole episode);
:func:`write_video` writes an MP4 (H.264) or a GIF; :func:`log_video` sends
the file to a torchrl logger.

>>> import tempfile
>>> from pathlib import Path
>>> from crail_torchrl.envs import make_env
>>> from crail_torchrl.modules import UniformRandomPolicy
>>> env = make_env("halfcheetah", backend="dm_control", seed=0)
>>> with MujocoRenderer(env, width=64, height=48) as renderer:
...     episode = record_episode(env, UniformRandomPolicy(env.full_action_spec["action"]), 10, renderer, frame_skip=5)
>>> episode.steps, episode.frames.shape
([0, 5, 10], (3, 48, 64, 3))
>>> frames = annotate_modules(episode.frames, episode.steps, ["random"], title="uniform random")
>>> write_video(Path(tempfile.mkdtemp()) / "random.mp4", frames, fps=video_fps(env, frame_skip=5)).suffix
'.mp4'

Rendering needs an OpenGL backend: ``MUJOCO_GL=egl`` (EGL, headless, the
default tried first) or ``MUJOCO_GL=osmesa`` (software), or ``glfw`` with a
display. Without one, :class:`MujocoRenderer` raises :class:`NoGLBackendError`
saying so.
"""
from __future__ import annotations

import importlib
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from crail_torchrl.envs.dynamics import _mj_model_data

__all__ = [
    "GL_BACKENDS",
    "MODULE_COLORS",
    "VIDEO_FORMATS",
    "Episode",
    "MujocoRenderer",
    "NoGLBackendError",
    "annotate_modules",
    "log_video",
    "record_episode",
    "video_fps",
    "write_video",
]

GL_BACKENDS = ("egl", "osmesa", "glfw")
_GL_DISABLED = ("disable", "disabled", "off", "false", "0")
VIDEO_FORMATS = ("mp4", "gif")
# matplotlib's tab10, so that module i has the colour it has in recipes/plot.py's figures
MODULE_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd",
                 "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf")


class NoGLBackendError(RuntimeError):
    """No OpenGL backend could make an offscreen context for MuJoCo rendering."""


def _gl_context(width: int, height: int) -> Any:
    """An OpenGL context made current: ``MUJOCO_GL``'s backend if set, else EGL, then OSMesa."""
    asked = os.environ.get("MUJOCO_GL", "").lower().strip()
    if asked in _GL_DISABLED:
        raise NoGLBackendError(f"MUJOCO_GL={os.environ['MUJOCO_GL']!r} disables rendering; set MUJOCO_GL to one of "
                               f"{list(GL_BACKENDS)} to record videos.")
    if asked and asked not in GL_BACKENDS:
        raise NoGLBackendError(f"Unknown MUJOCO_GL={os.environ['MUJOCO_GL']!r}; valid backends: {list(GL_BACKENDS)}.")
    errors = []
    for name in [asked] if asked else ["egl", "osmesa"]:
        try:
            context = importlib.import_module(f"mujoco.{name}").GLContext(width, height)
            context.make_current()
            return context
        except Exception as err:  # a missing library, no device, no display: each backend fails its own way
            errors.append(f"{name}: {type(err).__name__}: {err}")
    raise NoGLBackendError(
        "no OpenGL backend could render MuJoCo offscreen (" + "; ".join(errors) + "). On a headless Linux machine "
        "install EGL (Debian: libegl1) or OSMesa (libosmesa6) and set MUJOCO_GL=egl or MUJOCO_GL=osmesa; with a "
        "display, MUJOCO_GL=glfw."
    )


class MujocoRenderer:
    """Offscreen RGB frames of a MuJoCo env of either backend, at a fixed resolution.

    Args:
        env: an env of :func:`~crail_torchrl.envs.make_env` (any transforms on top).
        width (int): frame width in pixels, even (H.264 needs even sizes). Defaults to 256.
        height (int): frame height in pixels, even. Defaults to 192.
        camera (int or str): the model's camera, by index or name. Defaults to 0, which
            tracks the body on every task of :data:`~crail_torchrl.envs.TASK_FAMILIES`.
        shadows (bool): draw shadows and reflections. Defaults to ``False``: software
            rendering (OSMesa, or EGL without a GPU) is then about 5x faster.

    Raises:
        ValueError: for an odd or non-positive size, a size over the model's offscreen
            buffer, or an unknown camera (the message lists the model's cameras).
        NoGLBackendError: when no OpenGL backend works here.
    """

    def __init__(self, env: EnvBase, width: int = 256, height: int = 192, camera: int | str = 0,
                 shadows: bool = False) -> None:
        import mujoco

        for key, value in (("width", width), ("height", height)):
            if not isinstance(value, int) or value < 2 or value % 2:
                raise ValueError(f"video {key} must be an even integer >= 2 (H.264 needs even sizes), got {value!r}.")
        self.model, self.data = _mj_model_data(env)
        limit = (self.model.vis.global_.offwidth, self.model.vis.global_.offheight)
        if width > limit[0] or height > limit[1]:
            raise ValueError(f"video size {width}x{height} exceeds the model's offscreen buffer "
                             f"{limit[0]}x{limit[1]}; choose a smaller width and height.")
        cameras = [mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(self.model.ncam)]
        index = cameras.index(camera) if camera in cameras else camera
        if not isinstance(index, int) or not 0 <= index < len(cameras):
            raise ValueError(f"Unknown camera {camera!r}; valid cameras: {list(range(len(cameras)))} or {cameras}.")
        self.width, self.height = width, height
        self._context = _gl_context(width, height)
        self._mjr = mujoco.MjrContext(self.model, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._mjr)
        self._scene = mujoco.MjvScene(self.model, maxgeom=1000)
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
            self._scene.flags[flag] = shadows
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = index
        self._option = mujoco.MjvOption()
        self._viewport = mujoco.MjrRect(0, 0, width, height)

    def render(self) -> np.ndarray:
        """The current state as a ``[height, width, 3]`` uint8 array."""
        import mujoco

        self._context.make_current()
        mujoco.mjv_updateScene(self.model, self.data, self._option, None, self._camera,
                               mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        mujoco.mjr_render(self._viewport, self._scene, self._mjr)
        rgb = np.empty((self.height, self.width, 3), dtype=np.uint8)
        mujoco.mjr_readPixels(rgb, None, self._viewport, self._mjr)
        return np.flipud(rgb)  # OpenGL's first row is the bottom one

    def close(self) -> None:
        """Frees the GL resources; the renderer cannot render afterwards."""
        if getattr(self, "_context", None) is not None:
            self._mjr.free()
            self._context.free()
            self._context = None

    def __enter__(self) -> MujocoRenderer:
        return self

    def __exit__(self, kind: type[BaseException] | None, err: BaseException | None, tb: TracebackType | None) -> None:
        self.close()


@dataclass
class Episode:
    """One rendered episode: the rollout, its frames and the step each frame shows.

    ``frames[i]`` shows the state after ``steps[i]`` steps (``steps[0] == 0``: the
    initial state); ``rollout`` is the episode's tensordict, ``[T]``.
    """

    rollout: TensorDictBase
    frames: np.ndarray
    steps: list[int]

    @property
    def episode_return(self) -> float:
        return float(self.rollout["next", "reward"].sum())


@torch.no_grad()
def record_episode(
    env: EnvBase,
    policy: Any,
    max_steps: int,
    renderer: MujocoRenderer,
    frame_skip: int = 2,
    exploration: ExplorationType = ExplorationType.DETERMINISTIC,
) -> Episode:
    """Runs one episode of ``policy`` (``env.rollout``, stopping at done) and renders the initial
    state and then every ``frame_skip``-th state.

    A 1,000-step episode at ``frame_skip=2`` makes 501 frames. ``renderer`` must render
    ``env`` (the same simulator).

    Raises:
        ValueError: for ``frame_skip`` or ``max_steps`` below 1.
    """
    if not isinstance(frame_skip, int) or frame_skip < 1:
        raise ValueError(f"frame_skip must be a positive integer, got {frame_skip!r}.")
    if not isinstance(max_steps, int) or max_steps < 1:
        raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}.")
    frames, steps = [], []
    count = 0

    def capture(_env: EnvBase, _td: TensorDictBase) -> None:
        nonlocal count
        count += 1
        if count % frame_skip == 0:
            frames.append(renderer.render())
            steps.append(count)

    with set_exploration_type(exploration):
        start = env.reset()
        frames.append(renderer.render())
        steps.append(0)
        rollout = env.rollout(max_steps, policy, tensordict=start, auto_reset=False, break_when_any_done=True,
                              auto_cast_to_device=True, callback=capture)
    if steps[-1] != rollout.shape[0]:  # the last state, whatever frame_skip
        frames.append(renderer.render())
        steps.append(rollout.shape[0])
    return Episode(rollout=rollout, frames=np.stack(frames), steps=steps)


def _rgb(color: str) -> tuple[int, int, int]:
    color = color.lstrip("#")
    return int(color[0:2], 16), int(color[2:4], 16), int(color[4:6], 16)


def annotate_modules(
    frames: np.ndarray,
    steps: Sequence[int],
    names: Sequence[str],
    acting: Sequence[int] | torch.Tensor | None = None,
    title: str | None = None,
    bar_height: int = 8,
) -> np.ndarray:
    """Draws which module acted: a caption and a timeline bar, in each module's colour.

    Args:
        frames: ``[N, H, W, 3]`` uint8 frames (:attr:`Episode.frames`).
        steps: the step each frame shows (:attr:`Episode.steps`).
        names: the modules' names, in the mixture's order; module ``i`` is drawn in
            ``MODULE_COLORS[i]``.
        acting: the index of the module that acted at each step (``[T]``: the
            mixture's ``"mixture_component"`` of the rollout), or ``None`` for one
            module acting alone (``names`` then holds that module).
        title: a first caption line (e.g. the policy and the return).
        bar_height: the bar's height in pixels, at the bottom of the frame; 0: no bar.

    Returns:
        new frames of the same shape. The caption names the module that chose the action
        leading to the frame's state (the first frame: the module about to act); the bar
        spans the episode, coloured by the module acting at each step, and a white tick
        marks the frame's step.
    """
    from PIL import Image, ImageDraw, ImageFont

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be a [N, H, W, 3] uint8 array, got {frames.shape} {frames.dtype}.")
    if len(steps) != len(frames):
        raise ValueError(f"{len(frames)} frames but {len(steps)} steps.")
    if acting is None:
        if len(names) != 1:
            raise ValueError(f"acting=None is for one module acting alone, got names={list(names)}.")
        acting_list = [0] * max(steps[-1], 1)
    else:
        acting_list = [int(a) for a in (acting.reshape(-1).tolist() if isinstance(acting, torch.Tensor) else acting)]
    bad = sorted({a for a in acting_list if not 0 <= a < len(names)})
    if bad:
        raise ValueError(f"module indices {bad} are out of range for the {len(names)} modules {list(names)}.")
    colors = [_rgb(MODULE_COLORS[i % len(MODULE_COLORS)]) for i in range(len(names))]
    n, height, width, _ = frames.shape
    total = max(len(acting_list), 1)
    font_size = max(10, height // 12)
    font = ImageFont.load_default(size=font_size)
    bar = np.zeros((max(bar_height, 0), width, 3), dtype=np.uint8)
    for x in range(width):  # each column: the module acting at that fraction of the episode
        bar[:, x] = colors[acting_list[min(x * total // width, total - 1)]] if acting_list else 0
    out = np.empty_like(frames)
    for i, (frame, step) in enumerate(zip(frames, steps)):
        module = acting_list[min(max(step - 1, 0), total - 1)] if acting_list else 0
        image = Image.fromarray(frame)
        draw = ImageDraw.Draw(image)
        lines = ([title] if title else []) + [f"step {step}: {names[module]}"]
        y = 2
        for k, line in enumerate(lines):
            color = colors[module] if k == len(lines) - 1 else (255, 255, 255)
            draw.text((4, y), line, fill=color, font=font, stroke_width=2, stroke_fill=(0, 0, 0))
            y += font_size + 4
        pixels = np.asarray(image).copy()
        if bar_height > 0:
            pixels[height - bar_height:] = bar
            tick = min(step * width // total, width - 1)
            pixels[height - bar_height:, max(tick - 1, 0):tick + 1] = 255
        out[i] = pixels
    return out


def write_video(path: str | Path, frames: np.ndarray, fps: float) -> Path:
    """Writes ``[N, H, W, 3]`` uint8 frames to ``path``: ``.mp4`` (H.264, through imageio's
    ffmpeg) or ``.gif`` (looping, through Pillow). Returns the path.

    Raises:
        ValueError: for another extension, a non-positive ``fps`` or no frames.
    """
    import imageio.v2 as imageio

    path = Path(path)
    kind = path.suffix.lower().lstrip(".")
    if kind not in VIDEO_FORMATS:
        raise ValueError(f"Unknown video format {path.suffix!r} of {path}; valid formats: {list(VIDEO_FORMATS)}.")
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps!r}.")
    frames = np.asarray(frames)
    if frames.ndim != 4 or len(frames) == 0:
        raise ValueError(f"frames must be a non-empty [N, H, W, 3] array, got shape {frames.shape}.")
    path.parent.mkdir(parents=True, exist_ok=True)
    if kind == "mp4":
        # yuv420p: playable everywhere (browsers, W&B); crf 28 keeps a 1,000-step episode near 1 MB
        writer: Any = imageio.get_writer(path, format="FFMPEG", mode="I", fps=fps, codec="libx264", quality=None,
                                         pixelformat="yuv420p", macro_block_size=2,
                                         output_params=["-crf", "28", "-preset", "veryfast"])
        with writer:
            for frame in frames:
                writer.append_data(frame)
    else:
        imageio.mimwrite(path, list(frames), format="GIF", duration=1000.0 / fps, loop=0)
    return path


def video_fps(env: EnvBase, frame_skip: int, fps: float | None = None) -> float:
    """``fps`` if given, else the real-time rate: one frame per ``frame_skip`` control steps."""
    if fps is not None:
        return float(fps)
    from crail_torchrl.modules.cpg_params import env_control_dt

    return 1.0 / (env_control_dt(env) * frame_skip)


def log_video(logger: Any, tag: str, path: str | Path, step: int, frames: np.ndarray | None = None,
              fps: float = 10.0, gif_max_frames: int = 200) -> str:
    """Sends the video file ``path`` to a torchrl logger; returns where it went.

    - ``CSVLogger``: the file is linked (or copied) into the logger's ``videos/``
      folder as ``<tag>_<step>.mp4``: a movie, where the logger's own ``log_video``
      writes a tensor file by default and needs torchcodec for MP4.
    - ``TensorboardLogger``: an animated GIF image summary of ``frames`` at ``step``
      (TensorBoard's "Images" tab), every k-th frame so that at most ``gif_max_frames``
      remain, at ``fps / k`` (GIFs are several times larger than H.264: a few MB).
      TensorBoard's ``add_video`` is not used: it needs ``moviepy.editor``, which
      moviepy 2 removed, and then prints a line and logs nothing.
    - ``WandbLogger``: a ``wandb.Video`` of the file at ``step`` (no moviepy needed
      for a file).

    Raises:
        TypeError: for another logger (the message names the supported ones).
        ValueError: for the TensorBoard logger without ``frames``.
    """
    from torchrl.record.loggers import CSVLogger, TensorboardLogger, WandbLogger

    path = Path(path)
    if isinstance(logger, CSVLogger):
        target = Path(logger.experiment.log_dir) / "videos" / f"{tag}_{step}{path.suffix}"
        target.parent.mkdir(parents=True, exist_ok=True)
        if target.exists():
            target.unlink()
        try:
            os.link(path, target)
        except OSError:  # another file system: a copy
            target.write_bytes(path.read_bytes())
        return str(target)
    if isinstance(logger, TensorboardLogger):
        if frames is None:
            raise ValueError("the TensorBoard logger needs the frames of the video (frames=...).")
        import io

        import imageio.v2 as imageio
        from tensorboard.compat.proto.summary_pb2 import Summary

        frames = np.asarray(frames)
        k = max(1, -(-len(frames) // max(gif_max_frames, 1)))
        buffer = io.BytesIO()
        imageio.mimwrite(buffer, list(frames[::k]), format="GIF", duration=1000.0 * k / fps, loop=0)
        _, height, width, channels = frames.shape
        image = Summary.Image(height=height, width=width, colorspace=channels, encoded_image_string=buffer.getvalue())
        writer = logger.experiment._get_file_writer()  # what SummaryWriter.add_video writes through
        writer.add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), step)
        writer.flush()
        return f"{writer.get_logdir()} ({tag}, step {step})"
    if isinstance(logger, WandbLogger):
        import wandb

        video = wandb.Video(str(path), format="gif") if path.suffix.lower() == ".gif" else wandb.Video(str(path), format="mp4")
        logger.log_metrics({tag: video}, step=step)
        return f"W&B run {logger.experiment.id} ({tag}, step {step})"
    raise TypeError(f"log_video supports torchrl's CSVLogger, TensorboardLogger and WandbLogger, got "
                    f"{type(logger).__name__}.")

