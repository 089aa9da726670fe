"""Env speed: KukaPick-v0 against pybullet's KukaGymEnv and panda-gym's PandaPickAndPlace-v3, same run.

    python benchmarks/env_speed.py [--steps 2000] [--resets 50] [--json runs/bench/env_speed.json]

Prints median reset and step times (ms) for each env and our ratios against each peer, plus the cost of
one camera frame; needs the ``[bench]`` extra (panda-gym, and gym 0.26 for the old pybullet_envs).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import types
from collections.abc import Callable
from pathlib import Path

import gymnasium
import numpy as np

import kukapick  # noqa: F401  (registers KukaPick-v0)
from kukapick.envs import DETECTOR_CAMERA
from kukapick.io import write_json_atomic
from kukapick.machine import cpu_and_cores


def time_env(reset: Callable[[int], None], step: Callable[[], bool], n_steps: int, n_resets: int) -> dict:
    """Median ms of ``reset(seed)`` and of ``step()`` (which returns True when the episode ended)."""
    reset_ms, step_ms = [], []
    for seed in range(n_resets):
        started = time.perf_counter()
        reset(seed)
        reset_ms.append(1000 * (time.perf_counter() - started))
    reset(0)
    for _ in range(n_steps):
        started = time.perf_counter()
        done = step()
        step_ms.append(1000 * (time.perf_counter() - started))
        if done:
            reset(0)
    return {"reset_ms": statistics.median(reset_ms), "step_ms": statistics.median(step_ms),
            "step_ms_mean": statistics.fmean(step_ms)}


def gymnasium_timer(env: gymnasium.Env, rng: np.random.Generator) -> tuple[Callable, Callable]:
    env.action_space.seed(int(rng.integers(1 << 31)))

    def reset(seed: int) -> None:
        env.reset(seed=seed)

    def step() -> bool:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        return terminated or truncated

    return reset, step


def kuka_gym_env_timer(rng: np.random.Generator) -> tuple[Callable, Callable]:
    import gym.envs.registration as old_registration  # gym 0.26, which pybullet_envs was written for

    class RegistryWithEnvSpecs(dict):
        """gym 0.26 made the registry a plain dict; pybullet_envs still reads ``registry.env_specs``."""

        @property
        def env_specs(self) -> dict:
            return self

    if not hasattr(old_registration.registry, "env_specs"):
        old_registration.registry = RegistryWithEnvSpecs(old_registration.registry)
    if "pkg_resources" not in sys.modules:  # gone from today's setuptools; pybullet_envs imports one function
        try:
            import pkg_resources  # noqa: F401
        except ImportError:
            import packaging.version

            sys.modules["pkg_resources"] = types.SimpleNamespace(parse_version=packaging.version.parse)
    from pybullet_envs.bullet.kukaGymEnv import KukaGymEnv

    env = KukaGymEnv(renders=False, isDiscrete=True)

    def reset(seed: int) -> None:
        env.seed(seed)
        env.reset()

    def step() -> bool:
        return bool(env.step(int(rng.integers(7)))[2])

    return reset, step


def camera_frame_ms(width: int, height: int, repeats: int = 5) -> float:
    env = gymnasium.make("KukaPick-v0")
    env.reset(seed=0)
    camera = DETECTOR_CAMERA.resized(width, height)
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        env.unwrapped.render_camera_frame(camera)
        times.append(1000 * (time.perf_counter() - started))
    env.close()
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--resets", type=int, default=50)
    # Outside docs/ by default: the committed figures change only when asked (then `kukapick report`).
    parser.add_argument("--json", default="runs/bench/env_speed.json")
    args = parser.parse_args()
    rng = np.random.default_rng(0)

    results: dict[str, dict] = {}
    ours = gymnasium.make("KukaPick-v0")
    results["KukaPick-v0"] = time_env(*gymnasium_timer(ours, rng), args.steps, args.resets)
    ours.close()
    fast = gymnasium.make("KukaPick-v0", ik_step_m=0.002)
    results["KukaPick-v0 (ik_step_m=0.002)"] = time_env(*gymnasium_timer(fast, rng), args.steps, args.resets)
    fast.close()
    results["pybullet KukaGymEnv"] = time_env(*kuka_gym_env_timer(rng), args.steps, args.resets)
    import panda_gym  # noqa: F401  (registers the Panda envs)

    panda = gymnasium.make("PandaPickAndPlace-v3")
    results["panda-gym PandaPickAndPlace-v3"] = time_env(*gymnasium_timer(panda, rng), args.steps, args.resets)
    panda.close()

    print(f"{'env':34s} {'reset ms':>9s} {'step ms':>8s}")
    for name, row in results.items():
        print(f"{name:34s} {row['reset_ms']:9.3f} {row['step_ms']:8.3f}")
    our_row = results["KukaPick-v0"]
    ratios = {}
    for peer in ("pybullet KukaGymEnv", "panda-gym PandaPickAndPlace-v3"):
        ratios[peer] = {"step": our_row["step_ms"] / results[peer]["step_ms"],
                        "reset": our_row["reset_ms"] / results[peer]["reset_ms"]}
        print(f"KukaPick-v0 / {peer}: step x{ratios[peer]['step']:.2f}, reset x{ratios[peer]['reset']:.3f}")
    frames = {f"{w}x{h}": camera_frame_ms(w, h) for w, h in ((224, 224), (640, 480))}
    for size, ms in frames.items():
        print(f"camera frame {size} (TinyRenderer): {ms:.1f} ms")
    write_json_atomic(Path(args.json), {
        "machine": cpu_and_cores(),
        "steps": args.steps, "resets": args.resets, "envs": results, "ratios": ratios,
        "camera_frame_ms": frames,
    })
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
