"""recipes/evaluate.py and eval.stochastic_modules: every policy of a trained run, greedy and stochastic."""
import csv
import math

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from scripts import recipe_script
from test_recipes import config, recipe, scalar_rows  # the recipe and its tiny budgets

evaluate = recipe_script("evaluate")

CPG = ["reinforce_base", "reinforce_wide", "reinforce_deep", "cpg"]  # the cpg experiment's modules


def test_the_recipe_logs_every_module_stochastic_beside_greedy(tmp_path):
    result = recipe.run(config(tmp_path, "experiment=cpg", "eval.stochastic_modules=true"))
    assert set(result["eval"]) == {*CPG, *(f"{n}/stochastic" for n in CPG), "mixture", "mixture_stochastic"}
    for name in CPG:
        assert [s for s, _ in scalar_rows(tmp_path, f"eval/{name}/return")] == [20, 40]
        rows = scalar_rows(tmp_path, f"eval/{name}/return_stochastic")
        assert [s for s, _ in rows] == [20, 40] and all(math.isfinite(v) for _, v in rows)
        assert rows[-1][1] == pytest.approx(result["eval"][f"{name}/stochastic"])


def test_evaluate_restores_the_run_and_scores_every_policy_both_ways(tmp_path):
    run_dir = tmp_path / "run"
    recipe.run(config(run_dir, "experiment=cpg"))
    rows = evaluate.main([str(run_dir), "--episodes", "2", "--csv", str(tmp_path / "eval.csv")])
    assert [r["policy"] for r in rows] == [*CPG, "mixture"]
    assert all(r["frames"] == 40 and r["episodes"] == 2 and r["seed"] == 0 for r in rows)
    assert sum(r["weight"] for r in rows[:-1]) == pytest.approx(1.0, abs=1e-5)
    # the first policy evaluated, by hand: the restored module acting greedily on a new copy of the run's
    # evaluation env, two episodes of at most eval.max_episode_steps = 10 steps, rewards summed and averaged
    run = recipe.load_run(run_dir)
    actor, returns = run.crail.modules[CPG[0]].actor, []
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(2):
            td, total = run.eval_env.reset(), 0.0
            for _ in range(10):
                td = run.eval_env.step(actor(td))
                total += td["next", "reward"].item()
                if td["next", "done"].item():
                    break
                td = td["next"]
            returns.append(total)
    assert rows[0]["greedy"] == pytest.approx(sum(returns) / 2, rel=1e-5)
    # a REINFORCE module's stochastic policy samples around its mean: another return
    assert rows[0]["stochastic"] != pytest.approx(rows[0]["greedy"], rel=1e-6)
    with open(tmp_path / "eval.csv", newline="") as f:
        written = list(csv.DictReader(f))
    assert [w["policy"] for w in written] == [r["policy"] for r in rows]
    assert float(written[-1]["stochastic"]) == pytest.approx(rows[-1]["stochastic"])


def test_evaluate_recalibrates_the_offsets_on_new_episodes(tmp_path):
    # DPG x RBF alone: its calibration episode is its greedy policy, so a by-hand rollout repeats it
    run_dir = tmp_path / "run"
    with pytest.warns(UserWarning, match="at least one stochastic module"):
        recipe.run(config(run_dir, "experiment=single", "experiment.module=dpg-rbf", "agent.gamma=0.5"))
    with pytest.warns(UserWarning, match="at least one stochastic module"):
        kept = evaluate.main([str(run_dir), "--episodes", "1"])
    assert kept[0]["offset"] == 0.0 and kept[0]["calibration_episodes"] == 0  # trained without calibration
    with pytest.warns(UserWarning, match="at least one stochastic module"):
        rows = evaluate.main([str(run_dir), "--episodes", "1", "--recalibrate", "1"])
    assert rows[0]["calibration_episodes"] == 1
    # by hand: b = mean over t of V(x_t) - G_t, G_t = sum_k 0.5^k r_{t+k}, over the 10 - 7 + 1 = 4 steps
    # whose return-to-go the 10-step episode holds (0.5^7 <= 0.01)
    with pytest.warns(UserWarning, match="at least one stochastic module"):
        run = recipe.load_run(run_dir)
    actor = run.crail.modules["dpg_rbf"].actor
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        episode = run.eval_env.rollout(10, actor, break_when_any_done=True)
        values = run.crail.mixture.state_values(episode.select("observation"))[..., 0].tolist()
    rewards = episode["next", "reward"].reshape(-1).tolist()
    assert len(rewards) == 10
    diffs = [values[t] - sum(0.5 ** k * rewards[t + k] for k in range(10 - t)) for t in range(4)]
    assert rows[0]["offset"] == pytest.approx(sum(diffs) / 4, rel=1e-4, abs=1e-5)
    with pytest.raises(SystemExit, match="--recalibrate must be >= 0"):
        evaluate.main([str(run_dir), "--recalibrate", "-1"])


def test_evaluate_refuses_folders_without_a_checkpoint_and_bad_episode_counts(tmp_path):
    with pytest.raises(SystemExit, match=r"no checkpoint/ in \['.*nowhere'\]"):
        evaluate.main([str(tmp_path / "nowhere")])
    with pytest.raises(SystemExit, match="--episodes must be >= 1, got 0"):
        evaluate.main([str(tmp_path), "--episodes", "0"])
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.yaml").write_text("experiment:\n  name: nope\n")
    with pytest.raises(ValueError, match=r"experiment 'nope' is none of recipes/config/experiment/ \(\['clis', "):
        recipe.load_run(bad)
