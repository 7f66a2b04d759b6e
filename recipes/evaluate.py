"""Every policy of trained runs, greedy and stochastic, from their checkpoints.

    python recipes/evaluate.py runs/calibrated/crail_HalfCheetah-v5_gymnasium_s0 --episodes 10
    python recipes/evaluate.py runs/mixture/* --episodes 10 --csv docs/mixture/final_eval.csv
    python recipes/evaluate.py runs/calibrated/* --episodes 10 --recalibrate 5

For each run folder it restores the checkpoint (as recipes/video.py does) and
evaluates, on a new copy of the run's evaluation env, every module alone and
the mixture, each with its greedy policy and with its stochastic one: the
stochastic mixture is pi_bar, which samples module i with weight w_i and then
acts with module i's stochastic policy, so its counterpart among the modules
is their stochastic policies, not their greedy ones. It also gives the mean
mixing weight over replay states. The recipe's ``evaluate_all`` does the work,
with ``eval.stochastic_modules=true``. ``--recalibrate N`` first measures every
module's offset b_i of Eq. 2 again, on N new episodes of each module
(``calibrate_values``, as ``agent.calibrate`` does during training), so the
mixture acts with those offsets instead of the checkpoint's.
"""
from __future__ import annotations

import argparse
import csv
from pathlib import Path

from omegaconf import open_dict

from crail_torchrl.learner.calibration import calibrate_values
from crail_torchrl.recipe.evaluation import evaluate_all, final_weights
from crail_torchrl.recipe.logs import MIXTURE, MIXTURE_STOCHASTIC
from crail_torchrl.recipe.run_dir import load_run

CSV_COLUMNS = ["run", "label", "task_id", "seed", "frames", "episodes", "policy", "greedy", "stochastic", "weight",
               "offset", "calibration_episodes"]


def evaluate_run(run_dir: Path, episodes: int, recalibrate: int = 0) -> list[dict]:
    """One row per policy (every module, then ``mixture``) of the run in ``run_dir``; with ``recalibrate``,
    the offsets b_i of Eq. 2 are measured again on that many episodes of each module first."""
    run = load_run(run_dir)
    with open_dict(run.cfg):
        run.cfg.eval.episodes, run.cfg.eval.stochastic_modules = episodes, True
    if recalibrate:
        calibrate_values(run.crail, run.eval_env, recalibrate, run.cfg.eval.max_episode_steps, run.cfg.agent.gamma)
    offsets = run.crail.mixture.value_offsets_by_name()
    returns, _ = evaluate_all(run.crail, run.eval_env, run.cfg)
    weights = final_weights(run.crail, run.transitions)
    run.eval_env.close()
    common = {"run": str(run_dir), "label": run.cfg.experiment.name, "task_id": run.cfg.env.task,
              "seed": run.cfg.seed, "frames": run.frames, "episodes": episodes, "calibration_episodes": recalibrate}
    rows = [{**common, "policy": name, "greedy": returns[name], "stochastic": returns[f"{name}/stochastic"],
             "weight": weights.get(name, float("nan")), "offset": offsets[name]} for name in run.crail.modules]
    rows.append({**common, "policy": MIXTURE, "greedy": returns[MIXTURE],
                 "stochastic": returns[MIXTURE_STOCHASTIC], "weight": 1.0, "offset": float("nan")})
    return rows


def print_rows(rows: list[dict]) -> None:
    first = rows[0]
    cal = f"offsets b_i from {first['calibration_episodes']} new episodes" if first["calibration_episodes"] \
        else "the checkpoint's offsets b_i"
    print(f"\n{first['run']}: {first['label']} on {first['task_id']}, seed {first['seed']}, "
          f"{first['frames']} frames, {first['episodes']} episodes per policy, {cal}")
    print(f"{'policy':<22}{'greedy':>12}{'stochastic':>12}{'weight':>10}{'offset':>10}")
    for r in rows:
        print(f"{r['policy']:<22}{r['greedy']:>12.1f}{r['stochastic']:>12.1f}{r['weight']:>10.3f}{r['offset']:>10.1f}")
    best = max(rows[:-1], key=lambda r: r["greedy"]), max(rows[:-1], key=lambda r: r["stochastic"])
    mix = rows[-1]
    print(f"best module greedy {best[0]['policy']} {best[0]['greedy']:.1f} (mixture {mix['greedy']:.1f}), "
          f"stochastic {best[1]['policy']} {best[1]['stochastic']:.1f} (mixture {mix['stochastic']:.1f})")


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run_dirs", type=Path, nargs="+", help="run folders of recipes/train.py, with checkpoint/")
    p.add_argument("--episodes", type=int, default=10, help="episodes per policy and mode (default: 10, the paper's)")
    p.add_argument("--csv", type=Path, default=None, help=f"also write the rows here: {', '.join(CSV_COLUMNS)}")
    p.add_argument("--recalibrate", type=int, default=0, metavar="N",
                   help="measure every module's offset b_i of Eq. 2 again on N new episodes of it first "
                        "(default: 0, the checkpoint's offsets)")
    args = p.parse_args(argv)
    if args.episodes < 1:
        raise SystemExit(f"--episodes must be >= 1, got {args.episodes}.")
    if args.recalibrate < 0:
        raise SystemExit(f"--recalibrate must be >= 0 (0: the checkpoint's offsets), got {args.recalibrate}.")
    missing = [str(d) for d in args.run_dirs if not (d / "checkpoint").is_dir()]
    if missing:
        raise SystemExit(f"no checkpoint/ in {missing}: evaluate.py needs run folders that saved a checkpoint.")
    rows = []
    for run_dir in args.run_dirs:
        run_rows = evaluate_run(run_dir, args.episodes, args.recalibrate)
        print_rows(run_rows)
        rows += run_rows
    if args.csv is not None:
        args.csv.parent.mkdir(parents=True, exist_ok=True)
        with args.csv.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
            writer.writeheader()
            writer.writerows(rows)
        print(f"wrote {args.csv}")
    return rows


if __name__ == "__main__":
    main()
