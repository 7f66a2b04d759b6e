"""The recipe end to end, with tiny budgets, on both backends."""
import json
import math
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

import crail_torchrl.recipe as recipe
from crail_torchrl.modules import FixedPolicy, UniformRandomPolicy
from crail_torchrl.recipe import loop

RECIPES = Path(__file__).resolve().parents[1] / "recipes"

TINY = [
    "collector.total_frames=40",
    "collector.frames_per_batch=20",
    "collector.updates_per_frame=0.1",
    "agent.rbf_fit_frames=20",
    "buffer.batch_size=16",
    "agent.seq_len=10",
    "agent.num_sequences=2",
    "eval.every_frames=20",
    "eval.episodes=1",
    "eval.max_episode_steps=10",
    "checkpoint.every_frames=20",
    "buffer.capacity=1000",
    "logger.progress=false",
]


def config(run_dir, *overrides):
    with initialize_config_dir(config_dir=str(RECIPES / "config"), version_base="1.3"):
        return compose("config", overrides=[f"run_dir={run_dir}", *TINY, *overrides])


def scalar_rows(run_dir, name):
    path = Path(run_dir) / "logs" / "scalars" / f"{name}.csv"
    return [tuple(float(x) for x in line.split(",")) for line in path.read_text().splitlines()]


EXPERIMENTS = ["crail", "clis", "clis_original", "single", "mass_change", "cpg", "sac2_rbf", "cpg_sac"]


@pytest.mark.parametrize("backend", ["gymnasium", "dm_control"])
@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_every_configuration_runs_end_to_end(tmp_path, experiment, backend):
    extra = ["experiment.module=dpg-rbf"] if experiment == "single" else []
    cfg = config(tmp_path, f"experiment={experiment}", f"env.backend={backend}", *extra)
    if experiment == "single":  # DPG alone: no stochastic module to explore
        with pytest.warns(UserWarning, match="at least one stochastic module"):
            result = recipe.run(cfg)
    else:
        result = recipe.run(cfg)
    meta = json.loads((tmp_path / "run.json").read_text())
    assert meta["backend"] == backend and meta["experiment"] == cfg.experiment.name
    assert result["frames"] == 40
    names = meta["modules"]
    assert set(result["eval"]) == set(names) | {"mixture", "mixture_stochastic"}
    assert all(torch.isfinite(torch.tensor(v)) for v in result["eval"].values())
    for name in names:
        steps = [s for s, _ in scalar_rows(tmp_path, f"weights/{name}")]
        assert steps == [20, 40]
        assert [s for s, _ in scalar_rows(tmp_path, f"mixing_value/{name}")] == [20, 40]
        for key in ("value", "discounted_return"):  # at the first batch (20) and at 40
            rows = scalar_rows(tmp_path, f"eval/{name}/{key}")
            assert [s for s, _ in rows] == [20, 40] and all(math.isfinite(v) for _, v in rows)
    assert (tmp_path / "checkpoint" / "state.pt").exists()
    pngs = [Path(f) for f in result["figures"] if f.endswith(".png")]
    assert pngs and all(f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for f in pngs)
    if experiment == "mass_change":
        assert scalar_rows(tmp_path, "train/mass_scale") == [(20.0, 3.0)]  # at half of 40 frames
    if experiment == "cpg":
        assert "cpg" in names


def test_value_calibration_compares_each_module_value_with_its_own_return(tmp_path):
    cfg = config(tmp_path, "experiment=crail")
    _, eval_env, crail, _, _ = recipe.build(cfg)
    names = list(crail.modules)
    rollouts = {name: recipe.eval_rollouts(m.actor, eval_env, 2, 7) for name, m in crail.modules.items()}
    out = recipe.value_calibration(crail, rollouts, 0.9)
    assert list(out) == names
    for name in names:
        net = crail.modules[name].value_network
        by_hand_v, by_hand_g = [], []
        for td in rollouts[name]:
            with torch.no_grad():  # the module's own V_i at the episode's first state
                by_hand_v.append(net(td[:1].select(*net.in_keys).clone()).get("state_value").item())
            rewards = td["next", "reward"].reshape(-1).tolist()
            by_hand_g.append(sum(0.9**t * r for t, r in enumerate(rewards)))
        assert out[name]["value"] == pytest.approx(sum(by_hand_v) / 2, rel=1e-5, abs=1e-6)
        assert out[name]["discounted_return"] == pytest.approx(sum(by_hand_g) / 2, rel=1e-6)


def test_value_calibration_discounts_the_arbiters_return_at_its_own_gamma(tmp_path):
    """agent.arbiter.gamma=0.5 beside agent.gamma=0.9: the arbiter's G_0 is discounted at 0.5, each
    module's at 0.9, and the arbiter's score is its Q at (x_0, the module's mean action)."""
    cfg = config(tmp_path, "experiment=crail", "experiment.modules=[sac-rbf,dpg-nn]", "agent.mixing_source=arbiter",
                 "agent.arbiter.preset=BASE", "agent.gamma=0.9", "agent.arbiter.gamma=0.5")
    _, eval_env, crail, _, _ = recipe.build(cfg)
    assert crail.arbiter.loss.gamma == 0.5
    rollouts = {name: recipe.eval_rollouts(m.actor, eval_env, 2, 7) for name, m in crail.modules.items()}
    out = recipe.value_calibration(crail, rollouts, 0.9)
    for i, name in enumerate(crail.modules):
        rewards = [td["next", "reward"].reshape(-1).tolist() for td in rollouts[name]]
        by_hand = {g: sum(sum(g**t * r for t, r in enumerate(rs)) for rs in rewards) / 2 for g in (0.9, 0.5)}
        assert out[name]["discounted_return"] == pytest.approx(by_hand[0.9], rel=1e-6)
        assert out[name]["arbiter_discounted_return"] == pytest.approx(by_hand[0.5], rel=1e-6)
        assert by_hand[0.9] != pytest.approx(by_hand[0.5])
        first = torch.stack([td[0] for td in rollouts[name]])
        mean_action = torch.tanh(crail.modules[name].actor.dist_params(first)[0])
        q = crail.arbiter.loss.qvalue_network(first.select("observation").set("action", mean_action))
        assert out[name]["arbiter_value"] == pytest.approx(q.get("state_action_value")[..., i].mean().item(), rel=1e-5)
    # one discount for both: no second return
    cfg = config(tmp_path / "same", "experiment=crail", "experiment.modules=[sac-rbf,dpg-nn]",
                 "agent.mixing_source=arbiter", "agent.arbiter.preset=BASE", "agent.gamma=0.9")
    _, eval_env, crail, _, _ = recipe.build(cfg)
    assert crail.arbiter.loss.gamma == 0.9
    rollouts = {name: recipe.eval_rollouts(m.actor, eval_env, 1, 5) for name, m in crail.modules.items()}
    assert all("arbiter_discounted_return" not in v for v in recipe.value_calibration(crail, rollouts, 0.9).values())


@pytest.mark.parametrize("backend", ["gymnasium", "dm_control"])
def test_every_family_runs(tmp_path, backend):
    for task in ["hopper", "walker2d", "ant"]:
        for experiment in ["crail", "cpg"]:
            run_dir = tmp_path / f"{task}_{experiment}"
            overrides = [f"env.task={task}", f"env.backend={backend}", f"experiment={experiment}", "collector.total_frames=20"]
            result = recipe.run(config(run_dir, *overrides))
            assert result["frames"] == 20
            assert json.loads((run_dir / "run.json").read_text())["task"] == task


def test_tensorboard_logger(tmp_path):
    """The TensorBoard events hold every scalar of the CSV copy, at the same steps, with the same values."""
    from tensorboard.backend.event_processing.event_accumulator import SCALARS, EventAccumulator

    recipe.run(config(tmp_path, "experiment=single", "experiment.module=sac-rbf", "logger.backend=tensorboard"))
    events = list((tmp_path / "logs").rglob("events.out.tfevents*"))
    assert len(events) == 1
    board = EventAccumulator(str(events[0]), size_guidance={SCALARS: 0})  # 0: every event, none sampled away
    board.Reload()
    scalars = tmp_path / "logs" / "scalars"
    csv_tags = {str(p.relative_to(scalars).with_suffix("")) for p in scalars.rglob("*.csv")}
    assert set(board.Tags()["scalars"]) == csv_tags
    assert {"eval/sac_rbf/return", "eval/mixture/return", "weights/sac_rbf", "loss/sac_rbf/loss_actor"} <= csv_tags
    for tag in csv_tags:
        logged = [(e.step, e.value) for e in board.Scalars(tag)]
        rows = scalar_rows(tmp_path, tag)
        assert [s for s, _ in logged] == [int(s) for s, _ in rows], tag
        # TensorBoard keeps float32
        assert [v for _, v in logged] == pytest.approx([v for _, v in rows], rel=1e-6, abs=1e-6), tag


def test_resume_after_interruption_continues_where_it_stopped(tmp_path, monkeypatch):
    cfg = config(tmp_path, "experiment=crail", "collector.total_frames=60", "checkpoint.every_frames=40")
    real = recipe.evaluate_all
    calls = []

    def interrupted(*args, **kwargs):  # the third evaluation (frame 60) is interrupted
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(loop, "evaluate_all", interrupted)
    with pytest.raises(KeyboardInterrupt):
        recipe.run(cfg)
    # the checkpoint was taken at frame 40; frame 60 was logged before the interruption
    state = torch.load(tmp_path / "checkpoint" / "state.pt", weights_only=False)
    assert state["counters"]["frames"] == 40
    assert [s for s, _ in scalar_rows(tmp_path, "weights/sac_nn")] == [20, 40, 60]
    monkeypatch.setattr(loop, "evaluate_all", real)
    result = recipe.run(cfg)  # the same command resumes
    assert result["frames"] == 60
    # every frame is logged once, in order: the resumed run did not restart at 0
    assert [s for s, _ in scalar_rows(tmp_path, "weights/sac_nn")] == [20, 40, 60]
    assert [s for s, _ in scalar_rows(tmp_path, "eval/mixture/return")] == [20, 40, 60]
    state = torch.load(tmp_path / "checkpoint" / "state.pt", weights_only=False)
    assert state["counters"]["frames"] == 60
    assert state["learner"]["modules"]["sac_nn"]["num_updates"] == 6


def test_corrupt_or_mismatched_checkpoint_is_a_clear_error_and_keeps_files(tmp_path):
    cfg = config(tmp_path, "experiment=single", "experiment.module=sac-rbf", "collector.total_frames=60")
    recipe.run(config(tmp_path, "experiment=single", "experiment.module=sac-rbf", "collector.total_frames=20"))
    state = tmp_path / "checkpoint" / "state.pt"
    state.write_bytes(b"not a checkpoint")
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    with pytest.raises(RuntimeError, match=r"cannot resume from .*checkpoint/state.pt: it holds 16 bytes, \d+ were "
                       r"written: truncated or overwritten. Nothing was changed or deleted"):
        recipe.run(cfg)
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before
    assert state.read_bytes() == b"not a checkpoint"
    with pytest.raises(ValueError, match="holds a run made with other hyperparameters"):
        recipe.run(config(tmp_path, "experiment=crail"))


@pytest.mark.parametrize(
    "override,message",
    [
        ("env.task=halfcheeta", "Unknown task 'halfcheeta'; valid tasks"),
        ("env.backend=mjx", "Unknown backend 'mjx'; valid backends"),
        ("experiment.module=sac-mlp", "Unknown module 'sac-mlp'; valid modules"),
        ("collector.total_frames=-5", "collector.total_frames must be a positive integer, got -5"),
        ("logger.backend=mlflow", "Unknown logger 'mlflow'"),
        ("compile=maybe", "compile must be true or false, got 'maybe'"),
        ("agent.bc_states=0", r"agent.bc_states must be null \(every state\) or a positive integer, got 0"),
        ("agent.sequence_sampler=episodes", "Unknown agent.sequence_sampler 'episodes'; valid samplers"),
        ("device=gpu", "Unknown device 'gpu'; valid devices: 'cpu', 'cuda'"),
        ("eval.stochastic_modules=yes", "eval.stochastic_modules must be true or false, got 'yes'"),
        ("agent.calibrate.every_frames=-1", "agent.calibrate.every_frames must be an integer >= 0, got -1"),
        ("agent.calibrate.episodes=0", "agent.calibrate.episodes must be an integer >= 1, got 0"),
        ("agent.calibrate.every_frames=20", r"needs eval.max_episode_steps >= 459, got 10: a calibration episode"),
        ("device=mps", "Unsupported device 'mps'; valid devices"),
        ("agent.mixing_source=theirs", r"Unknown agent.mixing_source 'theirs'; valid: \['own', 'arbiter'\]"),
        ("agent.arbiter.bootstrap=td", r"Unknown agent.arbiter.bootstrap 'td'; valid: \['mixture', 'max', 'module'\]"),
        ("agent.arbiter.samples=-2", "agent.arbiter.samples must be an integer >= 0, got -2"),
        ("agent.arbiter.gap_decay=1.5", r"agent.arbiter.gap_decay must be in \[0, 1\), got 1.5"),
        pytest.param("device=cuda", "device='cuda' but torch.cuda.is_available\\(\\) is False",
                     marks=pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is present")),
    ],
)
def test_bad_overrides_fail_at_start_up(tmp_path, override, message):
    run_dir = tmp_path / "run"
    with pytest.raises(ValueError, match=message):
        recipe.run(config(run_dir, "experiment=single", override))
    assert not run_dir.exists()


@pytest.mark.parametrize("experiment", ["crail", "cpg"])
def test_calibrated_mixing_values_end_to_end(tmp_path, experiment):
    """agent.calibrate: each module's bias logged at every calibration, kept as b_i of Eq. 2 in the checkpoint;
    also in episodic mode with a stateful fixed controller (the CPG)."""
    modules = ["experiment.modules=[sac-rbf,dpg-nn]"] if experiment == "crail" else []
    cfg = config(tmp_path, f"experiment={experiment}", *modules, "agent.calibrate.every_frames=20", "agent.gamma=0.5",
                 "collector.total_frames=100")
    result = recipe.run(cfg)
    names = json.loads((tmp_path / "run.json").read_text())["modules"]
    # the calibration's episodes are frames: each calibration runs every module for one 10-step episode
    spent = scalar_rows(tmp_path, "train/calibration_frames")
    calibrations = [s for s, _ in scalar_rows(tmp_path, f"calibration/{names[0]}/bias")]
    assert [v for _, v in spent] == [10.0 * len(names) * (k + 1) for k in range(len(calibrations))]
    assert [s for s, _ in spent] == [s + 10 * len(names) for s in calibrations]  # the axis moves on by them
    if experiment == "crail":  # 2 modules, 20 env steps a calibration: 20 collected -> 40, 60 -> 80, 100
        assert calibrations == [20, 60] and result["frames"] == 100  # none after the last batch
    last = {}
    for name in names:
        rows = scalar_rows(tmp_path, f"calibration/{name}/bias")
        assert [s for s, _ in rows] == calibrations and all(math.isfinite(v) for _, v in rows)
        assert {v for _, v in scalar_rows(tmp_path, f"calibration/{name}/steps")} == {4.0}  # 10 - 7 + 1
        assert {v for _, v in scalar_rows(tmp_path, f"calibration/{name}/env_steps")} == {10.0}
        last[name] = rows[-1][1]
    _, _, crail, transitions, _ = recipe.build(cfg)
    recipe.load_checkpoint(tmp_path, crail, transitions)
    # the buffer holds what the collector collected; calibration steps only count
    assert len(transitions) + spent[-1][1] == result["frames"]
    assert crail.mixture.value_offsets.tolist() == pytest.approx([last[n] for n in names], rel=1e-6)
    with pytest.raises(ValueError, match="agent.calibrate.every_frames > 0 needs learner.mode=sync"):
        recipe.run(config(tmp_path / "async", "experiment=crail", "agent.calibrate.every_frames=20", "agent.gamma=0.5",
                         "learner.mode=async"))


def test_warns_when_sequence_modules_never_train(tmp_path, capsys):
    # 40 frames cannot hold a trajectory of 100 steps: REINFORCE never updates, and the run says so
    cfg = config(tmp_path / "run", "experiment=crail", "experiment.modules=[sac-rbf,reinforce-rbf]", "agent.seq_len=100",
                 "agent.sequence_sampler=slice")
    with pytest.warns(UserWarning, match=r"\['reinforce_rbf'\] were never updated.*agent.seq_len=100"):
        recipe.run(cfg)
    table = capsys.readouterr().out
    assert "updates" in table
    rows = {line.split()[0]: line.split() for line in table.splitlines() if line.startswith(("sac_rbf", "reinforce_rbf"))}
    assert rows["reinforce_rbf"][-1] == "0" and int(rows["sac_rbf"][-1]) > 0
    # the window sampler: episodes shorter than T count, and REINFORCE trains from the first T steps
    cfg = config(tmp_path / "run2", "experiment=crail", "experiment.modules=[sac-rbf,reinforce-rbf]", "agent.seq_len=100",
                 "agent.sequence_sampler=window", "collector.total_frames=160", "collector.frames_per_batch=40")
    recipe.run(cfg)
    rows = {line.split()[0]: line.split() for line in capsys.readouterr().out.splitlines() if line.startswith("reinforce_rbf")}
    assert int(rows["reinforce_rbf"][-1]) > 0


def test_random_warm_up_frames_store_their_true_density(tmp_path):
    """init_random_frames: uniform actions with log pi = -d log 2 in the buffer, then the mixture; the
    trajectory ids of the two collectors never collide."""
    import math

    cfg = config(tmp_path, "experiment=crail", "collector.init_random_frames=20", "experiment.modules=[sac-rbf,dpg-rbf]")
    recipe.run(cfg)
    env, _, crail, transitions, _ = recipe.build(cfg)
    recipe.load_checkpoint(tmp_path, crail, transitions)
    data = transitions.storage[: len(transitions)]
    assert len(data) == 40
    warm, rest = data[:20], data[20:]
    torch.testing.assert_close(warm["action_log_prob"], torch.full((20,), -6 * math.log(2.0)))
    assert not torch.allclose(rest["action_log_prob"], torch.full((20,), -6 * math.log(2.0)))
    assert set(warm["collector", "traj_ids"].tolist()).isdisjoint(rest["collector", "traj_ids"].tolist())


def test_rbf_inputs_are_fitted_once_and_restored_on_resume(tmp_path):
    from crail_torchrl.networks import NormalizedRBF

    cfg = config(tmp_path, "experiment=crail", "experiment.modules=[sac-rbf,dpg-nn]", "agent.rbf_fit_frames=20")
    recipe.run(cfg)
    _, _, fresh, transitions, _ = recipe.build(cfg)
    rbfs = [m for m in fresh.modules["sac_rbf"].actor.modules() if isinstance(m, NormalizedRBF)]
    assert rbfs and all(torch.equal(m.input_scale, torch.ones_like(m.input_scale)) for m in rbfs)  # not fitted yet
    counters = recipe.load_checkpoint(tmp_path, fresh, transitions)
    assert counters["rbf_fitted"]
    # the checkpoint restores the statistics fitted on the first 20 frames, not unit scales
    assert all(not torch.equal(m.input_scale, torch.ones_like(m.input_scale)) for m in rbfs)


def test_recipe_step_sizes_are_the_library_defaults(tmp_path):
    from crail_torchrl.learner import DEFAULT_LR

    cfg = config(tmp_path)
    assert {k.replace("_", "-"): v for k, v in cfg.agent.lr.items()} == DEFAULT_LR


def test_a_rerun_of_a_finished_run_keeps_its_baselines(tmp_path):
    # the rerun's evaluation env has seen other episodes than the first end's: it would score other baselines
    recipe.run(config(tmp_path, "experiment=cpg"))
    first = (tmp_path / "baselines.json").read_text()
    result = recipe.run(config(tmp_path, "experiment=cpg"))
    assert (tmp_path / "baselines.json").read_text() == first
    saved = json.loads(first)
    assert saved.pop("episodes") == 3  # TINY's eval.episodes is below the minimum of 3
    assert result["baselines"] == saved
    (tmp_path / "baselines.json").write_text("{not json")  # a damaged file is evaluated and written again
    again = recipe.run(config(tmp_path, "experiment=cpg"))["baselines"]
    assert set(again) == {"zero action", "uniform random"}
    assert json.loads((tmp_path / "baselines.json").read_text()) == {**again, "episodes": 3}


def test_a_rerun_with_more_evaluation_episodes_scores_its_baselines_again(tmp_path, capsys):
    recipe.run(config(tmp_path, "experiment=cpg"))
    before = json.loads((tmp_path / "baselines.json").read_text())
    after = recipe.run(config(tmp_path, "experiment=cpg", "eval.episodes=4"))["baselines"]
    assert "scored 3 episodes and eval.episodes asks 4" in capsys.readouterr().out
    assert json.loads((tmp_path / "baselines.json").read_text()) == {**after, "episodes": 4}
    assert after["uniform random"] != before["uniform random"]  # four other random episodes


def test_baselines_zero_action_by_hand():
    # the zero action's return is the sum of the env's rewards under u = 0, episode by episode
    from omegaconf import OmegaConf
    from torchrl.envs.utils import step_mdp

    from crail_torchrl.envs import make_env

    cfg = OmegaConf.create({"eval": {"episodes": 3, "max_episode_steps": 40}})
    got = recipe.evaluate_baselines(make_env("halfcheetah", seed=7, max_episode_steps=40), cfg)
    env = make_env("halfcheetah", seed=7, max_episode_steps=40)
    zero = torch.zeros(env.full_action_spec["action"].shape)
    by_hand = []
    for _ in range(3):
        td = env.reset()
        total = 0.0
        for _ in range(40):
            td = env.step(td.set("action", zero))
            total += td["next", "reward"].item()
            td = step_mdp(td)
        by_hand.append(total)
    assert got["zero action"] == pytest.approx(sum(by_hand) / 3, rel=1e-5)
    assert math.isfinite(got["uniform random"]) and got["uniform random"] != got["zero action"]


def test_window_sampler_warning_names_the_missing_steps(tmp_path):
    # 40 frames, T = 100: the window sampler has fewer than T stored steps, and the warning says so
    cfg = config(tmp_path / "run", "experiment=crail", "experiment.modules=[sac-rbf,reinforce-rbf]", "agent.seq_len=100",
                 "agent.sequence_sampler=window")
    with pytest.warns(UserWarning, match=r"never updated: the window sampler needs agent.seq_len=100 stored steps and the run stored 40"):
        recipe.run(cfg)


def test_arbiter_end_to_end_trains_logs_checkpoints_and_resumes(tmp_path):
    """agent.mixing_source=arbiter: the arbiter trains in the loop, Eq. 2 reads its scores, every evaluation logs its
    value beside the module's own; its state is in the checkpoint, a resumed run goes on from it; calibration and
    the async learner are refused before anything is written."""
    common = ["experiment=crail", "experiment.modules=[sac-rbf,dpg-nn]", "agent.mixing_source=arbiter",
              "agent.arbiter.preset=BASE", "eval.same_initial_states=true"]
    recipe.run(config(tmp_path, *common))
    losses = scalar_rows(tmp_path, "loss/arbiter/loss_arbiter")
    assert losses and all(math.isfinite(v) for _, v in losses)
    names = json.loads((tmp_path / "run.json").read_text())["modules"]
    for name in names:
        assert [s for s, _ in scalar_rows(tmp_path, f"eval/{name}/arbiter_value")] == [20, 40]
    cfg = config(tmp_path, *common, "collector.total_frames=60")
    _, _, crail, transitions, _ = recipe.build(cfg)
    recipe.load_checkpoint(tmp_path, crail, transitions)
    saved = {k: v.clone() for k, v in crail.arbiter.loss.state_dict().items()}
    updates = crail.arbiter.num_updates
    assert updates > 0
    # the mixture's weights are the softmax of the arbiter's scores, not of the modules' own V_i
    states = transitions.sample(8)
    torch.testing.assert_close(crail.mixture.log_weights(states).exp(),
                               torch.softmax(crail.mixture.beta * crail.arbiter.loss.module_values(states), -1))
    recipe.run(cfg)  # resumed: 40 more frames
    _, _, resumed, transitions, _ = recipe.build(cfg)
    recipe.load_checkpoint(tmp_path, resumed, transitions)
    assert resumed.arbiter.num_updates > updates
    assert any(not torch.equal(saved[k], v) for k, v in resumed.arbiter.loss.state_dict().items() if k in saved)
    for override, message in (("agent.calibrate.every_frames=20", "agent.calibrate.every_frames > 0 corrects each "
                               "module's own V_i, but agent.mixing_source=arbiter"),
                              ("learner.mode=async", "agent.mixing_source=arbiter needs learner.mode=sync")):
        run_dir = tmp_path / override.split("=")[0]
        with pytest.raises(ValueError, match=message):
            recipe.run(config(run_dir, *common, override, "eval.max_episode_steps=500"))
        assert not run_dir.exists()


def test_same_initial_states_start_every_policy_of_an_evaluation_alike(tmp_path):
    cfg = config(tmp_path, "experiment=crail", "eval.same_initial_states=true", "eval.episodes=3")
    _, env, _, _, _ = recipe.build(cfg)  # the evaluation env
    seeds = recipe.eval_seeds(cfg, 3)
    assert seeds is not None and len(set(seeds)) == 3
    spec = env.full_action_spec["action"]
    zero = FixedPolicy(lambda obs: torch.zeros(*obs.shape[:-1], spec.shape[-1]), spec)
    first = [td["observation"][0] for td in recipe.eval_rollouts(zero, env, 3, 5, seeds=seeds)]
    again = [td["observation"][0] for td in recipe.eval_rollouts(UniformRandomPolicy(spec), env, 3, 5, seeds=seeds)]
    assert all(torch.equal(a, b) for a, b in zip(first, again))  # the same three initial states, in order
    assert not torch.equal(first[0], first[1])
    unseeded = [td["observation"][0] for td in recipe.eval_rollouts(zero, env, 3, 5)]
    assert not all(torch.equal(a, b) for a, b in zip(first, unseeded))
    assert recipe.eval_seeds(config(tmp_path, "experiment=crail"), 3) is None
