"""How much one deterministic CPG episode's return moves when its actions move by a float rounding.

The shipped HalfCheetah CPG is open-loop: its actions do not depend on the observation. So a gait that
stumbles does not recover, and two rollouts whose actions differ by 1e-7 can end far apart. This script
plays the CPG alone from ``--episodes`` initial states (``episode_seeds``: the states every policy of a
run's evaluations starts from with ``eval.same_initial_states``) three ways:

- ``alone``: the controller's own action (``FixedPolicy``, deterministic: ``clamp(a, -1 + eps, 1 - eps)``);
- ``tanh(atanh(a))``: the same action after the round trip through the pre-tanh ``loc`` (at most one
  float32 ulp from ``alone``), which a greedy mixture took before it acted with a fixed controller's own
  action (``FixedPolicy.greedy_action``);
- ``+-1e-7 noise``: ``alone`` plus uniform noise in [-1e-7, 1e-7] (a fixed generator per episode).

It prints every episode's return, the mean and the spread of each, and the largest action difference.
A difference between two evaluations of the same gait below that spread is not a difference of policy.

    python bench/cpg_sensitivity.py --episodes 10 --seed 0
"""
from __future__ import annotations

import argparse
import statistics

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from crail_torchrl.envs import make_env
from crail_torchrl.modules.cpg_params import halfcheetah_cpg
from crail_torchrl.recipe.evaluation import episode_seeds


class Perturbed(TensorDictModuleBase):
    """``policy``'s action passed through ``change`` (the CPG state it writes is left as it is)."""

    def __init__(self, policy, change) -> None:
        super().__init__()
        self.policy, self.change = policy, change
        self.in_keys, self.out_keys = policy.in_keys, policy.out_keys

    def forward(self, tensordict):
        tensordict = self.policy(tensordict)
        return tensordict.set("action", self.change(tensordict.get("action")))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0, help="the run seed whose evaluation initial states are used")
    p.add_argument("--steps", type=int, default=1000)
    args = p.parse_args()
    torch.set_num_threads(1)
    cpg = halfcheetah_cpg("gymnasium", exploration_scale=0.1)
    env = make_env("HalfCheetah-v5", "gymnasium", seed=args.seed + 1000, max_episode_steps=args.steps,
                   transform=cpg.controller.make_tensordict_primer())
    noise = torch.Generator().manual_seed(0)
    ways = {
        "alone": cpg,
        "tanh(atanh(a))": Perturbed(cpg, lambda a: torch.tanh(torch.atanh(a))),
        "+-1e-7 noise": Perturbed(cpg, lambda a: a + (torch.rand(a.shape, generator=noise) * 2 - 1) * 1e-7),
    }
    returns: dict[str, list[float]] = {name: [] for name in ways}
    print(f"HalfCheetah-v5, the shipped CPG alone, {args.steps} steps, initial states of seed {args.seed}")
    print(f"{'episode':>7} " + " ".join(f"{name:>15}" for name in ways) + "   max |action diff|")
    for k, s in enumerate(episode_seeds(args.seed, args.episodes)):
        rollouts = {}
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for name, policy in ways.items():
                env.set_seed(s)
                rollouts[name] = env.rollout(args.steps, policy, break_when_any_done=True)
                returns[name].append(rollouts[name]["next", "reward"].sum().item())
        diff = max((rollouts[n]["action"] - rollouts["alone"]["action"]).abs().max().item() for n in ways)
        print(f"{k:>7} " + " ".join(f"{returns[n][-1]:>15,.0f}" for n in ways) + f"   {diff:.1e}")
    print(f"{'mean':>7} " + " ".join(f"{statistics.mean(returns[n]):>15,.0f}" for n in ways))
    print(f"{'min':>7} " + " ".join(f"{min(returns[n]):>15,.0f}" for n in ways))
    print(f"{'max':>7} " + " ".join(f"{max(returns[n]):>15,.0f}" for n in ways))
    gaps = [abs(a - b) for n in ways if n != "alone" for a, b in zip(returns[n], returns["alone"])]
    print(f"per-episode |return - alone's|: median {statistics.median(gaps):,.0f}, max {max(gaps):,.0f}")


if __name__ == "__main__":
    main()
