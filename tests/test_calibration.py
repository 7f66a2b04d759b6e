"""Calibrated mixing values: b_i = mean_t (V_i(x_t) - G_t) on each module's own episodes, and Eq. 2 with V_i - b_i."""
import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from crail_torchrl.envs import make_env
from crail_torchrl.learner import CRAIL, calibrate_values, returns_to_go, tail_horizon


def test_returns_to_go_by_hand():
    g = returns_to_go(torch.tensor([1.0, 2.0, 3.0]), 0.5)
    assert g.tolist() == [1.0 + 0.5 * 2.0 + 0.25 * 3.0, 2.0 + 0.5 * 3.0, 3.0]
    assert returns_to_go(torch.tensor([[-2.0], [4.0]]), 0.99)[0].item() == pytest.approx(-2.0 + 0.99 * 4.0)


def test_tail_horizon_is_the_first_power_of_gamma_below_the_tolerance():
    assert tail_horizon(0.99, 0.01) == 459  # 0.99^458 = 0.01009, 0.99^459 = 0.00999
    assert 0.99**458 > 0.01 >= 0.99**459
    assert tail_horizon(0.5, 0.01) == 7  # 0.5^6 = 0.0156, 0.5^7 = 0.0078
    with pytest.raises(ValueError, match="gamma < 1"):
        tail_horizon(1.0, 0.01)
    with pytest.raises(ValueError, match=r"tolerance must be in \(0, 1\), got 0"):
        tail_horizon(0.9, 0)


@pytest.mark.parametrize("task,max_steps", [("HalfCheetah-v5", 30), ("Hopper-v5", 300)])
def test_calibration_by_hand_on_real_episodes(task, max_steps):
    """Each module acts alone (SAC sampling, DPG greedy); b_i is V_i(x_t) - G_t averaged over the steps whose
    return-to-go the episode holds: all of a terminated episode, the first T - H + 1 of a cut-off one."""
    gamma, episodes = 0.5, 2
    horizon = 7  # 0.5^7 <= 0.01 < 0.5^6
    env = make_env(task)
    crail = CRAIL.build(["sac-rbf", "dpg-nn"], env.observation_spec["observation"].shape[-1],
                        env.full_action_spec["action"], beta=0.05, gamma=gamma)
    torch.manual_seed(3)
    env.set_seed(3)
    out = calibrate_values(crail, env, episodes, max_steps, gamma)

    torch.manual_seed(3)
    env.set_seed(3)
    terminated_any = False
    for name, exploration in (("sac_rbf", ExplorationType.RANDOM), ("dpg_nn", ExplorationType.DETERMINISTIC)):
        module = crail.modules[name]
        diffs = []
        for _ in range(episodes):
            with set_exploration_type(exploration):
                td = env.rollout(max_steps, module.actor, break_when_any_done=True)
            rewards = td["next", "reward"].reshape(-1).tolist()
            terminated = bool(td["next", "terminated"][-1])
            terminated_any |= terminated
            usable = len(rewards) if terminated else len(rewards) - horizon + 1
            net = module.value_network
            with torch.no_grad():
                v = net(td.select(*net.in_keys).clone()).get("state_value").reshape(-1).tolist()
            for t in range(usable):
                g_t = sum(gamma ** (k - t) * rewards[k] for k in range(t, len(rewards)))
                diffs.append(v[t] - g_t)
        assert out[name]["steps"] == len(diffs)
        assert out[name]["bias"] == pytest.approx(sum(diffs) / len(diffs), rel=1e-5, abs=1e-5)
    assert terminated_any == (task == "Hopper-v5")  # Hopper falls within 300 steps; HalfCheetah never terminates
    assert crail.mixture.value_offsets.tolist() == pytest.approx([out["sac_rbf"]["bias"], out["dpg_nn"]["bias"]])
    # the offsets are part of the learner's state
    other = CRAIL.build(["sac-rbf", "dpg-nn"], env.observation_spec["observation"].shape[-1],
                        env.full_action_spec["action"], beta=0.05, gamma=gamma)
    other.load_state_dict(crail.state_dict())
    assert other.mixture.value_offsets.tolist() == crail.mixture.value_offsets.tolist()
    legacy = crail.state_dict()
    del legacy["value_offsets"]  # a checkpoint written before the offsets: the paper's zeros
    other.load_state_dict(legacy)
    assert other.mixture.value_offsets.tolist() == [0.0, 0.0]


def test_episodes_too_short_for_gamma_are_an_error_and_keep_the_offsets():
    env = make_env("HalfCheetah-v5")
    crail = CRAIL.build(["sac-rbf"], env.observation_spec["observation"].shape[-1], env.full_action_spec["action"])
    crail.mixture.set_value_offsets([1.5])
    with pytest.raises(ValueError, match=r"every episode was cut off at max_steps=10, before the 459 steps that "
                                         r"gamma=0.99 needs"):
        calibrate_values(crail, env, 1, 10, 0.99)
    assert crail.mixture.value_offsets.tolist() == [1.5]
    with pytest.raises(ValueError, match="episodes must be an integer >= 1, got 0"):
        calibrate_values(crail, env, 0, 10, 0.99)
