import numpy as np
import pytest

from kukapick.envs.kuka_pick_env import ACTION_DIRECTIONS, ACTION_NAMES


@pytest.mark.parametrize("action", range(1, 7))
def test_each_action_moves_the_tcp_by_one_step_in_its_direction(make_env, action):
    env = make_env()
    base = env.unwrapped
    env.reset(seed=4)
    env.step(0)  # let the start pose settle
    before = base.arm.tcp_position()
    env.step(action)
    for _ in range(3):  # stop actions let the motors finish tracking
        env.step(0)
    moved = base.arm.tcp_position() - before
    np.testing.assert_allclose(moved, ACTION_DIRECTIONS[action] * base.action_step_m, atol=0.002,
                               err_msg=ACTION_NAMES[action])


def test_stop_does_not_move(make_env):
    env = make_env()
    base = env.unwrapped
    env.reset(seed=4)
    env.step(0)
    before = base.arm.tcp_position()
    for _ in range(5):
        env.step(0)
    np.testing.assert_allclose(base.arm.tcp_position(), before, atol=5e-4)


@pytest.mark.parametrize("action", [1, 2, 4, 5, 6])
def test_workspace_clamp_holds(make_env, action):
    env = make_env()
    base = env.unwrapped
    env.reset(seed=0)
    for _ in range(30):
        env.step(action)
    low = base.workspace_low_m + base._floor
    high = base.workspace_high_m + base._floor
    tcp = base.arm.tcp_position()
    assert np.all(tcp >= low - 0.01) and np.all(tcp <= high + 0.01)
    axis = int(np.flatnonzero(ACTION_DIRECTIONS[action])[0])
    bound = high[axis] if ACTION_DIRECTIONS[action][axis] > 0 else low[axis]
    assert tcp[axis] == pytest.approx(bound, abs=0.01)


def test_reward_is_shaped_by_distance(make_env):
    env = make_env()
    base = env.unwrapped
    task = base.task
    assert task.shaped_reward(0.01, 0.05) > task.shaped_reward(0.2, 0.3) > 0
    assert task.shaped_reward(0.3, 0.2) == task.config.away_penalty < 0
    env.reset(seed=0)
    _, reward, *_ = env.step(0)
    assert reward == task.config.away_penalty  # standing still earns nothing
