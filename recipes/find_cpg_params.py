"""Finds HalfCheetah CPG parameters by the cross-entropy method (CEM).

A single-file, CleanRL-style script. It searches the parameters of an
open-loop :class:`~crail_torchrl.modules.cpg.HopfCPG` (frequency, and per
joint an amplitude, a phase and an offset: 19 numbers for 6 joints) on the
real env ``crail_torchrl.envs.make_env("halfcheetah", backend)``, acting
deterministically through :class:`~crail_torchrl.modules.fixed.FixedPolicy`
(the object the library ships). Each candidate is scored by the mean
return of ``--search-episodes`` short episodes. The best few candidates and
the final CEM mean are then re-scored over ``--rescore-episodes``
full-length episodes, and the one with the best worst-episode return wins
(an open-loop gait that is fast on average can flip the cheetah onto its
back in some episodes). The winner is evaluated over ``--eval-episodes``
full-length episodes on a separately seeded env, next to a zero-action
policy and uniform random actions on the same env.

Usage (the commands that produced the shipped parameters; about 5 minutes
each on 2 shared CPU cores; run from the repository root with the package
installed, ``make install``, or with ``PYTHONPATH=.``)::

    python recipes/find_cpg_params.py --backend gymnasium --seed 0
    python recipes/find_cpg_params.py --backend dm_control --seed 0 --search-steps 400 --search-episodes 1

The printed JSON is what ``crail_torchrl/modules/cpg_params.py`` ships
(``HALFCHEETAH_CPG_PARAMS``); the measured returns are in ``docs/cpg.md``.
"""
from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from crail_torchrl.envs import make_env
from crail_torchrl.modules.cpg_params import cpg_policy_from_params, env_control_dt

# search box: (low, high) of each parameter group; phases wrap, the rest are clipped
FREQ_RANGE = (0.5, 5.0)  # Hz
AMP_RANGE = (0.0, 1.5)  # outputs are clipped to [-1, 1], so A > 1 allows bang-bang
PHASE_RANGE = (-math.pi, math.pi)
OFFSET_RANGE = (-0.6, 0.6)


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--backend", default="gymnasium", choices=["gymnasium", "dm_control"], help="env backend")
    p.add_argument("--seed", type=int, default=0, help="seeds torch, numpy and the search env; the eval env gets seed + 1000")
    p.add_argument("--iterations", type=int, default=25, help="CEM iterations")
    p.add_argument("--population", type=int, default=20, help="candidates drawn per CEM iteration")
    p.add_argument("--elites", type=int, default=6, help="best candidates the CEM distribution is refit to")
    p.add_argument("--init-std-frac", type=float, default=0.25, help="initial CEM std as a fraction of each parameter's range")
    p.add_argument("--min-std-frac", type=float, default=0.02, help="floor of the CEM std (fraction of range), keeps it exploring")
    p.add_argument("--search-steps", type=int, default=250, help="episode length used to score a candidate during the search")
    p.add_argument("--search-episodes", type=int, default=2, help="episodes whose mean return scores a candidate during the search")
    p.add_argument("--rescore", type=int, default=6,
                   help="best candidates (plus the final CEM mean) re-scored over full-length episodes at the end")
    p.add_argument("--rescore-episodes", type=int, default=3,
                   help="full-length episodes per finalist; the finalist with the best worst-episode return wins "
                        "(an open-loop gait can flip the cheetah)")
    p.add_argument("--eval-steps", type=int, default=1000, help="episode length of the final evaluation")
    p.add_argument("--eval-episodes", type=int, default=10, help="episodes of the final evaluation")
    p.add_argument("--gamma", type=float, default=5.0, help="Hopf radial convergence rate (1/s), fixed during the search")
    p.add_argument("--mu", type=float, default=1.0, help="Hopf squared limit-cycle radius, fixed during the search")
    p.add_argument("--out", default=None, help="optional path of a JSON file to write the parameters and returns to")
    return p.parse_args()


def ranges(action_dim):
    low = np.array([FREQ_RANGE[0]] + [AMP_RANGE[0]] * action_dim + [PHASE_RANGE[0]] * action_dim + [OFFSET_RANGE[0]] * action_dim)
    high = np.array([FREQ_RANGE[1]] + [AMP_RANGE[1]] * action_dim + [PHASE_RANGE[1]] * action_dim + [OFFSET_RANGE[1]] * action_dim)
    return low, high


def to_params(v, action_dim, dt, gamma, mu):
    d = action_dim
    phase = (v[1 + d : 1 + 2 * d] + math.pi) % (2 * math.pi) - math.pi
    return {
        "frequency": round(float(v[0]), 4),
        "amplitude": [round(float(x), 4) for x in v[1 : 1 + d]],
        "phase": [round(float(x), 4) for x in phase],
        "offset": [round(float(x), 4) for x in v[1 + 2 * d :]],
        "dt": dt,
        "gamma": gamma,
        "mu": mu,
    }


def episode_returns(env, policy, steps, episodes):
    """Returns of ``episodes`` deterministic episodes of at most ``steps`` steps (``policy=None``: uniform random)."""
    out = []
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(episodes):
            td = env.rollout(steps, policy, break_when_any_done=True)
            out.append(td["next", "reward"].sum().item())
    return np.array(out)


def main():
    args = parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)

    env = make_env("halfcheetah", args.backend, seed=args.seed)
    dt = env_control_dt(env)
    action_dim = env.full_action_spec["action"].shape[-1]

    def returns(v, steps, episodes):
        policy = cpg_policy_from_params(to_params(v, action_dim, dt, args.gamma, args.mu))
        return episode_returns(env, policy, steps, episodes)

    low, high = ranges(action_dim)
    width = high - low
    mean = (low + high) / 2
    std = width * args.init_std_frac
    is_phase = np.zeros_like(mean, dtype=bool)
    is_phase[1 + action_dim : 1 + 2 * action_dim] = True
    # the oscillator state must be carried across steps by the env
    env.append_transform(cpg_policy_from_params(to_params(mean, action_dim, dt, args.gamma, args.mu)).controller.make_tensordict_primer())
    archive = []  # (score, vector) of every candidate
    t0 = time.time()
    for it in range(args.iterations):
        cand = mean + std * rng.standard_normal((args.population, mean.size))
        cand = np.where(is_phase, cand, np.clip(cand, low, high))
        scores = np.array([returns(v, args.search_steps, args.search_episodes).mean() for v in cand])
        archive += list(zip(scores, cand))
        elite = cand[np.argsort(scores)[-args.elites :]]
        # phases are angles: refit the mean on the circle
        new_mean = elite.mean(0)
        new_mean[is_phase] = np.arctan2(np.sin(elite[:, is_phase]).mean(0), np.cos(elite[:, is_phase]).mean(0))
        diff = elite - new_mean
        diff[:, is_phase] = (diff[:, is_phase] + math.pi) % (2 * math.pi) - math.pi
        mean = new_mean
        std = np.maximum(np.sqrt((diff**2).mean(0)), width * args.min_std_frac)
        print(
            f"iter {it:3d}  best {scores.max():9.2f}  mean {scores.mean():9.2f}  elite-min {np.sort(scores)[-args.elites]:9.2f}  "
            f"freq {mean[0]:.2f} Hz  ({time.time() - t0:.0f} s)",
            flush=True,
        )

    # re-score the best candidates and the final mean over full-length episodes
    archive.sort(key=lambda sv: sv[0], reverse=True)
    finalists = [mean] + [v for _, v in archive[: args.rescore]]
    full = [returns(v, args.eval_steps, args.rescore_episodes) for v in finalists]
    best = finalists[int(np.argmax([f.min() for f in full]))]
    print("finalists (full-length returns):", [[round(float(x)) for x in f] for f in full])
    params = to_params(best, action_dim, dt, args.gamma, args.mu)

    eval_env = make_env("halfcheetah", args.backend, seed=args.seed + 1000)
    eval_env.append_transform(cpg_policy_from_params(params).controller.make_tensordict_primer())
    cpg = episode_returns(eval_env, cpg_policy_from_params(params), args.eval_steps, args.eval_episodes)
    zero_policy = lambda td: td.set("action", torch.zeros(action_dim))  # noqa: E731
    zero = episode_returns(eval_env, zero_policy, args.eval_steps, args.eval_episodes)
    torch.manual_seed(args.seed + 1000)
    rand = episode_returns(eval_env, None, args.eval_steps, args.eval_episodes)
    result = {
        "backend": args.backend,
        "task_id": env.task_id,
        "seed": args.seed,
        "params": params,
        "eval_episodes": args.eval_episodes,
        "eval_steps": args.eval_steps,
        "cpg_return": [round(float(cpg.mean()), 2), round(float(cpg.std()), 2)],
        "zero_return": [round(float(zero.mean()), 2), round(float(zero.std()), 2)],
        "random_return": [round(float(rand.mean()), 2), round(float(rand.std()), 2)],
        "search_seconds": round(time.time() - t0, 1),
    }
    print(f"CPG    return over {args.eval_episodes} x {args.eval_steps} steps: {cpg.mean():.2f} +- {cpg.std():.2f}")
    print(f"zero   return over {args.eval_episodes} x {args.eval_steps} steps: {zero.mean():.2f} +- {zero.std():.2f}")
    print(f"random return over {args.eval_episodes} x {args.eval_steps} steps: {rand.mean():.2f} +- {rand.std():.2f}")
    print(json.dumps(result))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
