"""Perception: where the policy believes the target is.

The DQN never reads the simulator's target position directly: :class:`PerceivedTargetWrapper`
rewrites the target part of ``KukaPick-v0``'s vector observation with a :class:`Perception`'s
estimate. ``oracle`` passes the true position through; the vision pipeline (camera -> detector ->
box-to-XY mapping) plugs in as another ``Perception`` with the same two methods.
"""

from __future__ import annotations

import time
from typing import Any, Protocol

import gymnasium as gym
import numpy as np


class Perception(Protocol):
    """Estimates the target's world position (m) from what the env exposes."""

    name: str

    def reset(self, env: gym.Env, info: dict[str, Any]) -> None:
        """Called after every ``env.reset``."""

    def estimate(self, env: gym.Env, info: dict[str, Any]) -> np.ndarray:
        """Target position estimate (x, y, z) in metres, world frame, after each reset and step."""


class OraclePerception:
    """The simulator's true target position."""

    name = "oracle"

    def reset(self, env: gym.Env, info: dict[str, Any]) -> None:
        pass

    def estimate(self, env: gym.Env, info: dict[str, Any]) -> np.ndarray:
        return np.asarray(info["target_position"], dtype=float)


PERCEPTIONS = ("oracle", "detector")


def make_perception(name: str, options: dict[str, Any] | None = None) -> Perception:
    """``oracle``, or ``detector`` with options ``detector`` and ``mapping`` (run folders) and
    optionally ``redetect_every`` (steps)."""
    options = dict(options or {})
    if name == "oracle":
        return OraclePerception()
    if name == "detector":
        from kukapick.mapping.pipeline import VisionPerception

        missing = {"detector", "mapping"} - set(options)
        if missing:
            raise ValueError(f"--perception detector needs {' and '.join('--' + m for m in sorted(missing))}")
        return VisionPerception(options.pop("detector"), options.pop("mapping"), **options)
    raise ValueError(f"unknown perception {name!r}; choose from {PERCEPTIONS}")


class PerceivedTargetWrapper(gym.Wrapper):
    """Replaces the target position in ``state``/``seed`` observations by ``perception``'s estimate.

    ``info["perceived_target_position"]`` carries the estimate beside the truth.
    """

    def __init__(self, env: gym.Env, perception: Perception) -> None:
        super().__init__(env)
        self.perception = perception
        self.physics_seconds = 0.0  # time inside the wrapped env.step, i.e. IK and physics
        self.obs_mode = env.unwrapped.obs_mode
        if self.obs_mode not in ("state", "seed"):
            raise ValueError(f"perception needs a vector observation (state or seed), got {self.obs_mode!r}")

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.perception.reset(self.env, info)
        return self._rewrite(obs, info), info

    def step(self, action):
        started = time.perf_counter()
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.physics_seconds += time.perf_counter() - started
        return self._rewrite(obs, info), reward, terminated, truncated, info

    def _rewrite(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        target = self.perception.estimate(self.env, info)
        info["perceived_target_position"] = target
        tcp = np.asarray(info["ee_position"])
        if self.obs_mode == "seed":
            rewritten = target - tcp
        else:
            rewritten = np.concatenate([obs[:4], target, target - tcp])
        space = self.observation_space
        return np.clip(rewritten, space.low, space.high).astype(np.float32)
