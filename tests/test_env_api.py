import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from kukapick.envs import KukaPickEnv


@pytest.mark.parametrize("obs_mode", ["state", "seed"])
def test_checkers_pass_for_vector_observations(make_env, obs_mode):
    env = make_env(obs_mode=obs_mode)
    gym_check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(env.unwrapped, warn=False)


def test_checkers_pass_for_rgbd_observations(make_env):
    env = make_env(obs_mode="rgbd", image_size=(36, 48))
    gym_check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(env.unwrapped, warn=False)
    obs, _ = env.reset(seed=0)
    assert obs["rgb"].shape == (36, 48, 3) and obs["rgb"].dtype == np.uint8
    assert obs["depth"].shape == (36, 48, 1) and obs["depth"].dtype == np.float32


def test_make_registers_time_limit_of_50(make_env):
    env = make_env()
    assert env.spec.max_episode_steps == 50
    env.reset(seed=3)
    for step in range(50):
        _, _, terminated, truncated, _ = env.step(0)  # "stop" never grasps
        assert not terminated
    assert truncated and step == 49


def test_info_has_documented_fields(make_env):
    env = make_env()
    _, info = env.reset(seed=1)
    assert set(info) >= {"is_success", "distance_m", "ee_position", "target_position", "target_class",
                         "target_scale"}
    assert info["target_class"] in ("duck", "ball")
    assert np.linalg.norm(info["ee_position"] - info["target_position"]) == pytest.approx(info["distance_m"])


def test_state_observation_layout(make_env):
    env = make_env()
    obs, info = env.reset(seed=2)
    np.testing.assert_allclose(obs[:3], info["ee_position"], atol=1e-6)
    np.testing.assert_allclose(obs[4:7], info["target_position"], atol=1e-6)
    np.testing.assert_allclose(obs[7:10], obs[4:7] - obs[:3], atol=1e-6)
    assert 0.1 < obs[3] < 0.14  # fingertips open about 0.12 m


@pytest.mark.parametrize("bad_action", [7, -1, 1.5, float("nan"), np.array([1, 2]), "up"])
def test_bad_action_is_a_value_error(make_env, bad_action):
    env = make_env()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(bad_action)


def test_numpy_integer_actions_are_accepted(make_env):
    env = make_env()
    env.reset(seed=0)
    env.step(np.int64(6))
    env.step(np.array(6))


@pytest.mark.parametrize(
    "kwargs, field",
    [({"obs_mode": "pixels"}, "obs_mode"), ({"target": "cat"}, "target"), ({"render_mode": "x"}, "render_mode"),
     ({"scale_range": (1.2, 0.8)}, "scale_range"), ({"scale_range": (0.8,)}, "scale_range"),
     ({"scale_range": (1.0, float("inf"))}, "scale_range"), ({"ik_step_m": 0.003}, "ik_step_m"),
     ({"action_step_m": float("inf")}, "action_step_m"), ({"action_step_m": "0.02"}, "action_step_m"),
     ({"scale_range": 1.0}, r"scale_range must be \(low, high\).*got 1.0"), ({"image_size": (84,)}, "image_size"),
     ({"render_size": (0, 10)}, r"render_size must be \(height, width\).*got \(0, 10\)")],
)
def test_bad_constructor_option_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        KukaPickEnv(**kwargs)


def test_a_numpy_scale_range_is_taken_as_the_same_floats():
    env = KukaPickEnv(scale_range=np.array([0.8, 1.2]))
    assert env.task.config.scale_range == (0.8, 1.2) and all(type(v) is float for v in env.task.config.scale_range)
    env.close()


@pytest.mark.parametrize("action_step_m", [0.02, 0.03, 0.08])
def test_the_grasp_lifts_the_tcp_by_lift_m_whatever_the_action_step(action_step_m):
    env = KukaPickEnv(action_step_m=action_step_m, ik_step_m=0.001)
    env.reset(seed=0)
    before = env._commanded_tcp[2]
    env._scripted_grasp()
    assert env._commanded_tcp[2] - before == pytest.approx(env.lift_m, abs=1e-9)
    env.close()


def test_objects_too_large_to_place_are_refused_at_construction_not_at_a_random_reset():
    with pytest.raises(ValueError, match=r"scale_range \(0.8, 4.5\): objects scaled by 4.5 cannot be placed"):
        KukaPickEnv(scale_range=(0.8, 4.5))
    env = KukaPickEnv(scale_range=(2.2, 2.2))  # the largest accepted: every seeded reset places both
    try:
        for seed in range(20):
            env.reset(seed=seed)
    finally:
        env.close()


def test_step_before_reset_asks_for_reset():
    env = KukaPickEnv()  # built directly: no OrderEnforcing wrapper
    try:
        with pytest.raises(gym.error.ResetNeeded, match="reset"):
            env.step(0)
    finally:
        env.close()


def test_the_gui_without_a_display_is_an_exception_not_an_exit(monkeypatch):
    import sys

    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(RuntimeError, match="needs a display and DISPLAY is unset"):
        KukaPickEnv(render_mode="human")


def test_bad_reset_option_names_it(make_env):
    env = make_env()
    with pytest.raises(ValueError, match="target"):
        env.reset(seed=0, options={"target": "cat"})
    with pytest.raises(ValueError, match="colour"):
        env.reset(seed=0, options={"colour": "red"})


def test_fixed_target_by_option(make_env):
    env = make_env()
    for seed in range(4):
        assert env.reset(seed=seed, options={"target": "ball"})[1]["target_class"] == "ball"
    env = make_env(target="duck")
    assert all(env.reset(seed=s)[1]["target_class"] == "duck" for s in range(4))


def test_render_rgb_array(make_env):
    env = make_env(render_mode="rgb_array", render_size=(60, 80))
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (60, 80, 3) and frame.dtype == np.uint8 and frame.std() > 0


def test_close_frees_the_client():
    import pybullet as p

    env = gym.make("KukaPick-v0")
    client = env.unwrapped.sim.client_id
    env.close()
    assert not p.isConnected(client)
    env.close()  # twice is harmless


def test_an_env_dropped_without_close_frees_its_client():
    import gc

    import pybullet as p

    env = gym.make("KukaPick-v0")
    client = env.unwrapped.sim.client_id
    del env
    gc.collect()
    assert not p.isConnected(client)


def test_an_env_cannot_be_copied_into_a_second_owner_of_its_client():
    import copy

    env = KukaPickEnv()
    try:
        for duplicate in (copy.copy, copy.deepcopy):
            with pytest.raises(TypeError, match="owns a PyBullet client and cannot be copied"):
                duplicate(env.sim)
        with pytest.raises(TypeError, match="owns a PyBullet client"):
            copy.deepcopy(env)
    finally:
        env.close()


@pytest.mark.parametrize(("options", "message"), [({"scale_range": (0.8, 3.0)}, "cannot be placed"),
                                                  ({"scale_range": (0, 1)}, "scale_range must be")])
def test_a_rejected_argument_leaves_no_client_connected(options, message):
    import pybullet as p

    def connected() -> set[int]:
        return {client for client in range(64) if p.isConnected(client)}

    before = connected()
    with pytest.raises(ValueError, match=message) as refused:
        KukaPickEnv(**options)
    # The traceback holds the half-built env: while it lives, its finalizer has not run, so only the
    # constructor's own clean-up can have disconnected the client.
    assert connected() == before and refused.tb is not None
