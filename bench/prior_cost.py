"""What an update of the prior's mixture costs against the SAC module alone, paired in one process, and where it goes.

``bench/prior_vs_sac.py`` times each side's whole training, beside whatever runs on the other core; this times
one update of each learner. Both are built by the recipe from the configurations of those runs (the mixture:
``experiment=cpg_sac`` with ``KEPT``; alone: ``experiment=single experiment.module=sac2-nn256``), both buffers
hold the same frames (collected once by the mixture: the CPG and the SAC module acting), and their updates are
interleaved, so machine drift hits each alike; the figures are medians. One update is what the recipe's loop
does per frame: sample the batches the learner trains on, then ``CRAIL.update``. The mixture's update is also
timed part by part, in the order ``CRAIL.update`` runs them (each part once per rep, so a rep of parts is one
more update)::

    python bench/prior_cost.py --reps 50
    python bench/prior_cost.py --reps 50 -- agent.arbiter.num_qvalue_nets=1
    python bench/prior_cost.py --reps 50 --variant agent.fixed_values=skip

Overrides after ``--`` apply to the mixture only. ``--variant KEY=VALUE ...`` builds a second mixture with those
overrides on top, trained on the same frames and timed in the same interleaved loop, so the two mixtures' ratio is
paired too.
"""
from __future__ import annotations

import argparse
import platform
import sys
import time
import warnings
from statistics import median

import torch
from hydra import compose, initialize_config_dir

from crail_torchrl.learner import sample_sequences
from crail_torchrl.recipe import CONFIG_DIR
from crail_torchrl.recipe.factories import build, make_collector, set_torch_options, window_buffer
from prior_vs_sac import KEPT  # the mixture's reported configuration (bench/ is on the path of a script run)

warnings.filterwarnings("ignore")


def learner(overrides: list[str]):
    """The recipe's learner and buffers for ``overrides``: ``(cfg, env, crail, transitions, sequences, windows)``."""
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("config", overrides=overrides)
    set_torch_options(cfg)  # threads and denormals, as the recipe
    torch.manual_seed(cfg.seed)
    env, eval_env, crail, transitions, sequences = build(cfg)
    eval_env.close()
    return cfg, env, crail, transitions, sequences, window_buffer(cfg, crail, transitions)


def parts(crail, transitions, sequences, windows) -> dict[str, float]:
    """One update of ``crail``, part by part, in ``CRAIL.update``'s order: seconds per part."""
    out: dict[str, float] = {}

    def timed(name, fn, *a):
        t0 = time.perf_counter()
        result = fn(*a)
        out[name] = out.get(name, 0.0) + time.perf_counter() - t0
        return result

    t = timed("sample transitions", transitions.sample) if crail.needs("transitions") else None
    s = timed("sample sequences", sample_sequences, sequences) if crail.needs("sequences") else None
    w = timed(f"sample windows of {crail.arbiter_window}", sample_sequences, windows) if windows is not None else None
    t, s = timed("BC targets (u ~ pi_bar at the batches' states)", crail.add_bc_targets, [t, s],
                 ["transitions", "sequences"])
    for name, module in crail.modules.items():
        batch = t if module.data == "transitions" else s
        if batch is not None and crail.trains(module):  # as CRAIL.update: fixed_values="skip" leaves fixed controllers out
            timed(f"update {name} ({type(module.loss).__name__})", crail.update_module, name, batch)
    arbiter_batch = crail.arbiter_batch(t, w)
    if arbiter_batch is not None:
        timed("update the arbiter", crail.arbiter.update, arbiter_batch)
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reps", type=int, default=50, help="timed updates of each side, interleaved")
    parser.add_argument("--frames", type=int, default=2000, help="frames collected first (past T and the windows)")
    parser.add_argument("--backend", default="gymnasium", choices=["gymnasium", "dm_control"])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--variant", nargs="+", default=None, metavar="KEY=VALUE",
                        help="a second mixture: these hydra overrides over the mixture's, timed beside it")
    parser.add_argument("overrides", nargs="*", help="hydra overrides of the mixture (after --)")
    args = parser.parse_args(argv)
    if args.reps < 1:
        parser.error(f"--reps must be at least 1, got {args.reps}")
    task = {"gymnasium": "HalfCheetah-v5", "dm_control": "cheetah-run"}[args.backend]
    common = [f"env.task={task}", f"env.backend={args.backend}", f"threads={args.threads}", "seed=0",
              f"buffer.capacity={max(args.frames, 20_000)}", "collector.frames_per_batch=1000"]
    mixture = learner(["experiment=cpg_sac", *KEPT, *common, *args.overrides])
    alone = learner(["experiment=single", "experiment.module=sac2-nn256", *common])
    sides = {"mixture": mixture, "alone": alone}
    if args.variant:
        sides["variant"] = learner(["experiment=cpg_sac", *KEPT, *common, *args.overrides, *args.variant])
    cfg, env, crail, transitions, sequences, windows = mixture
    collector = make_collector(cfg, env, crail.mixture, args.frames)
    for data in collector:  # the same frames into every buffer
        for side in sides.values():
            side[3].extend(data.reshape(-1))
    collector.shutdown()
    for side in sides.values():
        side[1].close()
    for _, _, c, t, s, w in sides.values():  # untimed: first calls allocate
        c.update(*c.sample_batches(t, s, w))
    times: dict[str, list[float]] = {k: [] for k in sides}
    by_part: dict[str, list[float]] = {}
    rep_total: list[float] = []
    for _ in range(args.reps):
        for k, (_, _, c, t, s, w) in sides.items():
            t0 = time.perf_counter()
            c.update(*c.sample_batches(t, s, w))
            times[k].append(time.perf_counter() - t0)
        timed = parts(*mixture[2:])
        rep_total.append(sum(timed.values()))
        for name, sec in timed.items():
            by_part.setdefault(name, []).append(sec)
    ms = {k: median(v) * 1e3 for k, v in times.items()}
    print(f"one update per frame, as the recipe's loop; {task}, batch {cfg.buffer.batch_size}, {args.threads} "
          f"thread(s), {args.reps} interleaved reps, {platform.processor() or platform.machine()}")
    print(f"mixture ({', '.join(crail.modules)}; arbiter: {crail.arbiter is not None}): {ms['mixture']:.1f} ms "
          f"(median); SAC module alone: {ms['alone']:.1f} ms; ratio {ms['mixture'] / ms['alone']:.2f}x")
    if args.variant:
        print(f"variant ({' '.join(args.variant)}): {ms['variant']:.1f} ms (median); {ms['variant'] / ms['alone']:.2f}x "
              f"the SAC module alone, {ms['variant'] / ms['mixture']:.2f}x the mixture")
    total = sum(median(v) for v in by_part.values())
    print("| the mixture's update, part by part | ms (median) | share of the medians' sum |")
    print("|---|---|---|")
    for name, v in by_part.items():
        print(f"| {name} | {median(v) * 1e3:.1f} | {median(v) / total:.0%} |")
    print(f"| sum of the medians | {total * 1e3:.1f} | |")
    print(f"| an update part by part (median of the reps' totals; compare with {ms['mixture']:.1f}) | "
          f"{median(rep_total) * 1e3:.1f} | |")


if __name__ == "__main__":
    main(sys.argv[1:])
