"""kukapick: learning robotic pick-and-place in PyBullet.

Importing the package registers ``KukaPick-v0`` with gymnasium.
"""

from gymnasium.envs.registration import register, registry

__version__ = "0.1.0"

if "KukaPick-v0" not in registry:
    register(id="KukaPick-v0", entry_point="kukapick.envs.kuka_pick_env:KukaPickEnv", max_episode_steps=50)
