import numpy as np

from kukapick.envs.task import OBJECT_CLASSES, OBJECT_SPECS


def rollout(env, seed, n_steps=30, action_seed=0):
    actions = np.random.default_rng(action_seed).integers(0, 7, size=n_steps)
    obs, info = env.reset(seed=seed)
    observations, rewards = [obs], []
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        rewards.append(reward)
        if terminated or truncated:
            break
    return np.array(observations), np.array(rewards)


def test_same_seed_same_episode_bit_for_bit_whatever_came_before(make_env):
    env = make_env()
    first_obs, first_rewards = rollout(env, seed=11)
    rollout(env, seed=5, action_seed=3)  # a different episode in between
    second_obs, second_rewards = rollout(env, seed=11)
    fresh_obs, fresh_rewards = rollout(make_env(), seed=11)
    for obs, rewards in ((second_obs, second_rewards), (fresh_obs, fresh_rewards)):
        assert np.array_equal(obs, first_obs)
        assert np.array_equal(rewards, first_rewards)


def test_different_seeds_differ(make_env):
    env = make_env()
    starts = {env.reset(seed=seed)[0].tobytes() for seed in range(5)}
    assert len(starts) == 5


def test_randomised_quantities_stay_in_their_ranges(make_env):
    env = make_env(scale_range=(0.8, 1.3))
    base = env.unwrapped
    config = base.task.config
    floor = base.sim.layout.tray_floor_z_m
    targets = set()
    for seed in range(30):
        _, info = env.reset(seed=seed)
        targets.add(info["target_class"])
        positions = {}
        for name in OBJECT_CLASSES:
            assert 0.8 <= base.task.scales[name] <= 1.3
            position = base.sim.body_pose(base.task.body_ids[name])[0]
            assert config.placement_x_m[0] - 0.005 <= position[0] <= config.placement_x_m[1] + 0.005
            assert config.placement_y_m[0] - 0.005 <= position[1] <= config.placement_y_m[1] + 0.005
            assert floor < position[2] < floor + 0.1  # resting on the tray floor
            positions[name] = position[:2]
        min_gap = sum(OBJECT_SPECS[n].radius_m * base.task.scales[n] for n in OBJECT_CLASSES)
        assert np.linalg.norm(positions["duck"] - positions["ball"]) >= min_gap
        start_offset = info["ee_position"] - (base.home_tcp_m + [0, 0, floor])
        assert np.all(np.abs(start_offset) <= base.start_jitter_m + 0.003)
    assert targets == {"duck", "ball"}


def test_two_envs_in_one_process_do_not_interfere(make_env):
    alone_a = rollout(make_env(), seed=1)
    alone_b = rollout(make_env(), seed=2, action_seed=9)
    env_a, env_b = make_env(), make_env()
    actions_a = np.random.default_rng(0).integers(0, 7, size=30)
    actions_b = np.random.default_rng(9).integers(0, 7, size=30)
    obs_a, _ = env_a.reset(seed=1)
    obs_b, _ = env_b.reset(seed=2)
    seen_a, seen_b = [obs_a], [obs_b]
    done_a = done_b = False
    for action_a, action_b in zip(actions_a, actions_b):
        if not done_a:
            obs_a, _, term, trunc, _ = env_a.step(action_a)
            seen_a.append(obs_a)
            done_a = term or trunc
        if not done_b:
            obs_b, _, term, trunc, _ = env_b.step(action_b)
            seen_b.append(obs_b)
            done_b = term or trunc
    assert np.array_equal(np.array(seen_a), alone_a[0])
    assert np.array_equal(np.array(seen_b), alone_b[0])


def _rgbd_rollout(envs_and_seeds, n_steps=8):
    """Each env's camera frames over one episode, the envs stepped in turns: a list of (rgb, depth)
    stacks, one per env."""
    frames = []
    for env, seed in envs_and_seeds:
        obs, _ = env.reset(seed=seed)
        frames.append([obs])
    actions = np.random.default_rng(0).integers(0, 7, size=n_steps)
    for action in actions:
        for (env, _), seen in zip(envs_and_seeds, frames):
            seen.append(env.step(action)[0])
    return [{key: np.stack([obs[key] for obs in seen]) for key in seen[0]} for seen in frames]


def test_camera_observations_repeat_with_the_seed_and_each_env_renders_its_own_scene(make_env):
    def rgbd_env():
        return make_env(obs_mode="rgbd", image_size=(32, 32))
    (alone_a,), (alone_b,) = _rgbd_rollout([(rgbd_env(), 1)]), _rgbd_rollout([(rgbd_env(), 2)])
    together_a, together_b = _rgbd_rollout([(rgbd_env(), 1), (rgbd_env(), 2)])
    assert set(alone_a) >= {"rgb", "depth"}
    for key in alone_a:
        assert np.array_equal(together_a[key], alone_a[key]), key
        assert np.array_equal(together_b[key], alone_b[key]), key
    assert not np.array_equal(alone_a["rgb"], alone_b["rgb"])  # two scenes, not one rendered twice


def test_a_reset_after_a_grasp_lets_the_object_go(make_env):
    from kukapick.agents.scripted import oracle_action

    env = make_env(scale_range=(1.0, 1.0))
    _, info = env.reset(seed=0)
    terminated = truncated = False
    while not (terminated or truncated):  # the scripted oracle picks it up: the object hangs in the gripper
        _, _, terminated, truncated, info = env.step(oracle_action(info))
    assert info["is_success"]
    after_grasp, _ = rollout(env, seed=7, n_steps=4)
    fresh, _ = rollout(make_env(scale_range=(1.0, 1.0)), seed=7, n_steps=4)
    assert np.array_equal(after_grasp, fresh)
