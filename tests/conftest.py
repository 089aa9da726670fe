import gymnasium as gym
import pytest

import kukapick  # noqa: F401  (registers KukaPick-v0)


@pytest.fixture
def make_env():
    """Factory for KukaPick-v0 envs that are closed after the test."""
    envs = []

    def factory(**kwargs):
        env = gym.make("KukaPick-v0", **kwargs)
        envs.append(env)
        return env

    yield factory
    for env in envs:
        env.close()
