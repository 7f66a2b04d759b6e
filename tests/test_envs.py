import pytest
import torch

from crail_torchrl.envs import BACKENDS, TASK_FAMILIES, get_body_mass, make_env, resolve_task, scale_body_mass

ALL = [(family, backend) for family in TASK_FAMILIES for backend in BACKENDS]


@pytest.mark.parametrize("family,backend", ALL)
def test_specs_and_rollout(family, backend):
    env = make_env(family, backend, seed=0)
    obs_spec = env.observation_spec["observation"]
    assert obs_spec.dtype == torch.float32 and obs_spec.ndim == 1
    act = env.full_action_spec["action"]
    assert act.dtype == torch.float32
    assert torch.all(act.space.low == -1) and torch.all(act.space.high == 1)
    td = env.rollout(4, break_when_any_done=False)
    assert td["observation"].dtype == torch.float32
    assert td["observation"].shape == (4, obs_spec.shape[0])
    assert td["is_init"][0].item() and not td["is_init"][1:].any()
    assert td["next", "step_count"][-1].item() == 4
    torch.testing.assert_close(td["next", "episode_reward"][-1], td["next", "reward"].sum(0))
    env.close()


def test_family_mapping_and_raw_ids():
    assert resolve_task("halfcheetah") == "HalfCheetah-v5"
    assert resolve_task("halfcheetah", "dm_control") == "cheetah-run"
    assert resolve_task("ant", "dm_control") == "quadruped-run"
    # a raw id of one backend switches to the other with one argument
    assert resolve_task("cheetah-run", "gymnasium") == "HalfCheetah-v5"
    assert resolve_task("Walker2d-v5", "dm_control") == "walker-walk"
    assert make_env("HalfCheetah-v5", "dm_control").task_id == "cheetah-run"


def test_observation_sizes_match_the_paper_where_they_can():
    # Table 1 (v2); v5 Ant drops the contact forces (105 instead of 111).
    expected = {"hopper": 11, "halfcheetah": 17, "walker2d": 17, "ant": 105}
    for family, dim in expected.items():
        assert make_env(family).observation_spec["observation"].shape == (dim,)


def test_bad_names():
    with pytest.raises(ValueError, match="valid tasks.*halfcheetah"):
        make_env("half_cheetah")
    with pytest.raises(ValueError, match="valid backends.*dm_control"):
        make_env("hopper", backend="mujoco")


def test_seed_reproducible():
    a = make_env("hopper", seed=3).reset()["observation"]
    b = make_env("hopper", seed=3).reset()["observation"]
    torch.testing.assert_close(a, b)


@pytest.mark.parametrize("backend", BACKENDS)
def test_mass_change_changes_next_state(backend):
    env = make_env("halfcheetah", backend, seed=0)
    default = get_body_mass(env, "torso")
    td = env.reset()
    # advance a few steps so the body is moving
    for _ in range(5):
        td = env.step(td.set("action", torch.full((6,), 0.5)))["next"].exclude("reward", "done", "terminated", "truncated")
    # next state from one state and action, with the default mass and the tripled mass
    physics_state = _get_state(env)
    action = td.clone().set("action", torch.full((6,), -0.8))
    nxt_default = env.step(action.clone())["next", "observation"]
    _set_state(env, physics_state)
    nxt_same = env.step(action.clone())["next", "observation"]
    torch.testing.assert_close(nxt_default, nxt_same)  # restoring the state is exact
    _set_state(env, physics_state)
    assert scale_body_mass(env, "torso", 3.0) == pytest.approx(3 * default)
    nxt_heavy = env.step(action.clone())["next", "observation"]
    assert (nxt_heavy - nxt_default).abs().max() > 1e-3
    # scales are relative to the built mass, not compounding; 1.0 restores it
    assert scale_body_mass(env, "torso", 3.0) == pytest.approx(3 * default)
    assert scale_body_mass(env, "torso", 1.0) == pytest.approx(default)


def test_mass_change_errors():
    env = make_env("halfcheetah")
    with pytest.raises(ValueError, match="Unknown body 'tors'.*'torso'"):
        scale_body_mass(env, "tors", 3.0)
    with pytest.raises(ValueError, match="scale must be"):
        scale_body_mass(env, "torso", -1.0)


def _physics(env):
    inner = env.base_env._env
    if hasattr(inner, "physics"):
        return inner.physics.model.ptr, inner.physics.data.ptr
    return inner.unwrapped.model, inner.unwrapped.data


def _get_state(env):
    _, data = _physics(env)
    return data.qpos.copy(), data.qvel.copy(), data.time


def _set_state(env, state):
    import mujoco

    model, data = _physics(env)
    data.qpos[:], data.qvel[:], data.time = state
    mujoco.mj_forward(model, data)
