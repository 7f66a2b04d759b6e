"""How the self-normalised window weights of REINFORCE's V regression fall on windows of different lengths.

``ISReinforceLoss(value_loss="self_normalized")`` weights window k by
``c^k = K rho(h_k) / sum_j rho(h_j)``, with ``log rho(h)`` summed over the
window's valid steps. A window that an episode's end cuts short has fewer
factors in rho(h) than a full one, so the weights lean to the short
windows: those that start just before a fall, or before the time limit.

This collects ``--frames`` frames with the untrained six-module ``crail``
mixture (as a training run starts; the window sampler, T = ``--seq-len``,
K = ``--num-sequences``), samples ``--batches`` window batches and prints,
per seed, the mean window length, the same mean weighted by c^k, the
shortest window's share of the weight (1/K if length did not matter) and
how often it is the heaviest, and the median ESS ``(sum c)^2 / sum c^2``:

    python bench/window_weights.py --task Hopper-v5             # about 2 minutes a seed, 1 thread
    python bench/window_weights.py --task HalfCheetah-v5        # no falls: the 1,000-step limit cuts windows

Results: docs/losses.md ("Per-step mode: a self-normalised V regression").
"""
from __future__ import annotations

import argparse

import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType

from crail_torchrl.envs import make_env
from crail_torchrl.learner import CRAIL, make_replay_buffers, sample_sequences
from crail_torchrl.objectives.is_reinforce import first_episode_steps, self_normalized_weights


def window_rows(crail: CRAIL, sequences, module: str, batches: int, K: int, T: int) -> torch.Tensor:
    """Per batch: mean length, c-weighted mean length, the shortest window's share, whether it is the heaviest, ESS."""
    actor, rows = crail.modules[module].actor, []
    for _ in range(batches):
        batch = sample_sequences(sequences).reshape(K, T)
        done = batch["next", "done"].reshape(K, T)
        valid = first_episode_steps(done)  # steps past the episode's end are masked, as in the loss
        length = valid.sum(-1).to(torch.float64)
        with torch.no_grad():
            log_pi = actor.log_density(batch, batch["action"]).reshape(K, T)
        log_rho = ((log_pi - batch["action_log_prob"].reshape(K, T)) * valid).sum(-1)
        c = self_normalized_weights(log_rho.to(torch.float64))  # c^k = K rho(h_k) / sum_j rho(h_j)
        shortest = int(length.argmin())
        rows.append([length.mean(), (c * length).sum() / K, c[shortest] / K,
                     float(int(c.argmax()) == shortest), c.sum() ** 2 / (c ** 2).sum()])
    return torch.tensor(rows, dtype=torch.float64)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="Hopper-v5")
    parser.add_argument("--frames", type=int, default=3000)
    parser.add_argument("--seq-len", type=int, default=300)
    parser.add_argument("--num-sequences", type=int, default=4)
    parser.add_argument("--batches", type=int, default=200)
    parser.add_argument("--module", default="reinforce_nn", choices=["reinforce_nn", "reinforce_rbf"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    args = parser.parse_args()
    torch.set_num_threads(1)
    T, K = args.seq_len, args.num_sequences
    print(f"{args.task}, {args.frames} frames of the untrained crail mixture, {args.module}, T = {T}, K = {K}")
    print("| seed | mean length | c-weighted mean length | shortest window's share (1/K: 1/%d) | heaviest | ESS |" % K)
    print("|---|---|---|---|---|---|")
    for seed in args.seeds:
        torch.manual_seed(seed)
        env = make_env(args.task, "gymnasium", seed=seed)
        crail = CRAIL.build(obs_dim=env.observation_spec["observation"].shape[-1],
                            action_spec=env.full_action_spec["action"], bc_coef=0.1, beta=0.05, seq_len=T)
        _, sequences = make_replay_buffers(max(args.frames, 1000), 64, K, T, sequence_sampler="window")
        collector = Collector(env, crail.mixture, frames_per_batch=min(500, args.frames), total_frames=args.frames,
                              exploration_type=ExplorationType.RANDOM)
        for data in collector:
            sequences.extend(data.reshape(-1))
        collector.shutdown()
        r = window_rows(crail, sequences, args.module, args.batches, K, T)
        mean = r.mean(0)
        print(f"| {seed} | {mean[0]:.0f} | {mean[1]:.0f} | {mean[2]:.2f} | {mean[3]:.2f} | {r[:, 4].median():.2f} |")


if __name__ == "__main__":
    main()
