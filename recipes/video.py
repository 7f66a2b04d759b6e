"""A video of a trained run: one evaluation episode of its checkpoint, as MP4 or GIF.

    python recipes/video.py runs/cpg_halfcheetah_gymnasium_s1 --out cheetah.mp4
    python recipes/video.py runs/cpg_halfcheetah_gymnasium_s1 --policy cpg --steps 300 --out cpg.gif

It rebuilds the run from its ``config.yaml`` (keys added to recipes/config/ since
then take their defaults), loads ``checkpoint/``, and records one episode of the
chosen policy on a new copy of the run's evaluation env (its seed, so the
video is the same episode on every call). The frames carry the module acting
at each step, as ``eval.video=true`` draws them.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from torchrl.envs.utils import ExplorationType

from crail_torchrl.recipe.run_dir import load_run
from crail_torchrl.record import MujocoRenderer, annotate_modules, record_episode, video_fps, write_video


def main(argv=None) -> Path:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run_dir", type=Path, help="a run folder of recipes/train.py, with checkpoint/")
    p.add_argument("--out", type=Path, required=True, help="the video file: .mp4 or .gif")
    p.add_argument("--policy", default="mixture",
                   help="mixture (greedy), mixture_stochastic, or a module's name (default: mixture)")
    p.add_argument("--steps", type=int, default=1000, help="episode length (default: 1000)")
    p.add_argument("--frame-skip", type=int, default=2, help="render every k-th step (default: 2)")
    p.add_argument("--width", type=int, default=256, help="frame width, even (default: 256)")
    p.add_argument("--height", type=int, default=192, help="frame height, even (default: 192)")
    p.add_argument("--fps", type=float, default=None, help="frames per second (default: real time)")
    args = p.parse_args(argv)
    run = load_run(args.run_dir)
    cfg, crail, env = run.cfg, run.crail, run.eval_env
    modules = list(crail.modules)
    policies = ["mixture", "mixture_stochastic", *modules]
    if args.policy not in policies:
        raise SystemExit(f"Unknown policy {args.policy!r}; valid policies: {policies}.")
    if args.policy.startswith("mixture"):
        policy, acting_key = crail.mixture, "mixture_component"
    else:
        policy, acting_key = crail.modules[args.policy].actor, None
    exploration = ExplorationType.RANDOM if args.policy == "mixture_stochastic" else ExplorationType.DETERMINISTIC
    with MujocoRenderer(env, args.width, args.height) as renderer:
        episode = record_episode(env, policy, args.steps, renderer, args.frame_skip, exploration)
    td = episode.rollout
    acting = td[acting_key] if acting_key else [modules.index(args.policy)] * td.shape[0]
    label = {"mixture": "mixture (greedy)", "mixture_stochastic": "mixture (stochastic)"}.get(args.policy, args.policy)
    frames = annotate_modules(episode.frames, episode.steps, modules, acting,
                              title=f"{label}: return {episode.episode_return:.0f}")
    path = write_video(args.out, frames, video_fps(env, args.frame_skip, args.fps))
    print(f"{path}: {len(frames)} frames, {path.stat().st_size / 1e6:.2f} MB, {td.shape[0]} steps of {cfg.env.task} "
          f"({env.task_id}), return {episode.episode_return:.1f}")
    return path


if __name__ == "__main__":
    main()
