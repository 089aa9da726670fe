import numpy as np
import pytest

from kukapick.agents.scripted import oracle_action


def run_episode(env, seed, offset_m=(0.0, 0.0)):
    _, info = env.reset(seed=seed)
    done, reward = False, 0.0
    while not done:
        shifted = dict(info, target_position=np.asarray(info["target_position"]) + [*offset_m, 0.0])
        _, reward, terminated, truncated, info = env.step(oracle_action(shifted))
        done = terminated or truncated
    return info, reward, terminated


@pytest.mark.parametrize("target", ["duck", "ball"])
def test_oracle_picks_at_least_19_of_20(make_env, target):
    env = make_env(target=target)
    results = [run_episode(env, seed) for seed in range(100, 120)]
    successes = sum(info["is_success"] for info, _, _ in results)
    assert successes >= 19
    for info, reward, terminated in results:
        assert terminated  # every episode ends with a grasp, well inside 50 steps
        assert reward == (1.0 if info["is_success"] else -0.5)
        if info["is_success"]:
            assert info["target_position"][2] > env.unwrapped.sim.layout.tray_floor_z_m + 0.1


def test_a_misaligned_grasp_fails(make_env):
    env = make_env(target="ball")
    results = [run_episode(env, seed, offset_m=(0.0, 0.05)) for seed in range(100, 105)]
    assert not any(info["is_success"] for info, _, _ in results)


def test_an_oracle_run_that_fails_midway_still_closes_its_pybullet_client(monkeypatch):
    import gymnasium as gym
    import pybullet as p

    import kukapick.envs.demo as demo

    made, make = [], gym.make
    monkeypatch.setattr(demo.gym, "make", lambda *args, **kwargs: made.append(make(*args, **kwargs)) or made[-1])

    def broken_policy(info):
        raise RuntimeError("policy failed")
    monkeypatch.setattr(demo, "oracle_action", broken_policy)
    with pytest.raises(RuntimeError, match="policy failed"):
        demo.run_oracle_episodes(1)
    assert not p.isConnected(physicsClientId=made[0].unwrapped.sim.client_id)
