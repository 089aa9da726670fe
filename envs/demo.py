"""The scripted-oracle demo and camera snapshots behind ``kukapick env demo`` / ``env render``."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import cv2
import gymnasium as gym
import numpy as np
from tqdm import tqdm

from kukapick.agents.scripted import oracle_action
from kukapick.envs.camera import DETECTOR_CAMERA, OBSERVER_CAMERA
from kukapick.envs.task import OBJECT_CLASSES
from kukapick.io import write_bytes_atomic


def run_oracle_episodes(
    episodes: int, first_seed: int = 0, target: str | None = None, progress: bool = False
) -> dict[str, Any]:
    """Run the scripted oracle on seeds ``first_seed .. first_seed + episodes - 1``.

    Returns the success count overall and per class, mean steps and mean wall-clock ms per env step.
    """
    if episodes <= 0:
        raise ValueError(f"episodes must be positive, got {episodes}")
    env = gym.make("KukaPick-v0", target=target)
    try:
        per_class = {name: {"episodes": 0, "successes": 0} for name in OBJECT_CLASSES}
        steps_per_episode: list[int] = []
        step_seconds = 0.0
        for seed in tqdm(range(first_seed, first_seed + episodes), desc="oracle picks", disable=not progress):
            _, info = env.reset(seed=seed)
            done, steps = False, 0
            while not done:
                started = time.perf_counter()
                _, _, terminated, truncated, info = env.step(oracle_action(info))
                step_seconds += time.perf_counter() - started
                steps += 1
                done = terminated or truncated
            per_class[info["target_class"]]["episodes"] += 1
            per_class[info["target_class"]]["successes"] += int(info["is_success"])
            steps_per_episode.append(steps)
    finally:
        env.close()
    successes = sum(c["successes"] for c in per_class.values())
    return {
        "episodes": episodes,
        "first_seed": first_seed,
        "successes": successes,
        "success_rate": successes / episodes,
        "per_class": per_class,
        "mean_steps": float(np.mean(steps_per_episode)),
        "mean_step_ms": 1000.0 * step_seconds / sum(steps_per_episode),
    }


def save_camera_views(out_dir: Path, seed: int = 0) -> list[Path]:
    """Write RGB, depth (millimetres, 16-bit PNG) and segmentation PNGs of both cameras."""
    env = gym.make("KukaPick-v0")
    env.reset(seed=seed)
    written = []
    for name, camera in (("detector", DETECTOR_CAMERA), ("observer", OBSERVER_CAMERA)):
        frame = env.unwrapped.render_camera_frame(camera)
        depth_mm = np.clip(frame.depth_m * 1000.0, 0, 65535).astype(np.uint16)
        segmentation = ((frame.segmentation + 1) * 40 % 256).astype(np.uint8)
        for kind, image in (("rgb", cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR)), ("depth", depth_mm),
                            ("segmentation", cv2.applyColorMap(segmentation, cv2.COLORMAP_JET))):
            path = Path(out_dir) / f"{name}_{kind}.png"
            ok, encoded = cv2.imencode(".png", image)
            if not ok:
                raise RuntimeError(f"could not encode {path}")
            write_bytes_atomic(path, encoded.tobytes())
            written.append(path)
    env.close()
    return written
