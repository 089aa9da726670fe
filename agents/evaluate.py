"""Pick-success evaluation of a trained DQN (``kukapick evaluate``).

Episodes use seeds ``first_seed .. first_seed + episodes - 1`` (default first seed 1_000_000, far from
the small seeds training starts from). ``workers > 1`` splits the seeds over processes; every episode
depends only on its seed, so the per-episode results equal the serial run's (timings aside).
"""

from __future__ import annotations

import csv
import io
import math
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

EVAL_FIRST_SEED = 1_000_000
SIZE_BINS = (0.8, 0.9, 1.0, 1.1, 1.2, 1.3)
OBS_MODE_BY_SHAPE = {(10,): "state", (3,): "seed"}


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval for a binomial proportion."""
    if trials <= 0:
        raise ValueError(f"trials must be positive, got {trials}")
    p_hat = successes / trials
    denominator = 1 + z * z / trials
    centre = (p_hat + z * z / (2 * trials)) / denominator
    half_width = z * math.sqrt(p_hat * (1 - p_hat) / trials + z * z / (4 * trials * trials)) / denominator
    return max(0.0, centre - half_width), min(1.0, centre + half_width)


def load_policy(model_path: Path):
    """Load a DQN zip and find the observation mode it was trained on; clear errors otherwise."""
    from stable_baselines3 import DQN

    model_path = Path(model_path)
    if not model_path.is_file():
        raise FileNotFoundError(f"model not found: {model_path}")
    try:
        model = DQN.load(model_path, device="cpu")
    except Exception as error:  # SB3 raises a variety of zip / pickle errors
        raise ValueError(f"{model_path} is not a stable-baselines3 DQN model: {error}") from error
    shape = tuple(model.observation_space.shape or ())
    if shape not in OBS_MODE_BY_SHAPE or model.action_space.n != 7:
        raise ValueError(
            f"{model_path} expects observations of shape {shape} and {getattr(model.action_space, 'n', '?')} actions; "
            f"KukaPick-v0 offers 'state' (10,) or 'seed' (3,) observations and 7 actions"
        )
    return model, OBS_MODE_BY_SHAPE[shape]


def run_episodes(model_path: str, seeds: list[int], perception: str,
                 video_dir: str | None = None, video_episodes: int = 0) -> list[dict[str, Any]]:
    """One row per seeded episode: outcome, target, steps and wall-clock timings.

    With ``video_dir``, the first ``video_episodes`` seeds are also saved as ``seed_<seed>.gif``
    (observer camera); rendering is left out of the timings.
    """
    from kukapick.agents.train_dqn import make_env

    model, obs_mode = load_policy(Path(model_path))
    env = make_env(obs_mode, perception, render_mode="rgb_array" if video_dir else None)
    rows = []
    for index, seed in enumerate(seeds):
        obs, info = env.reset(seed=seed)
        recording = video_dir is not None and index < video_episodes
        frames = [env.render()] if recording else []
        done, steps, step_seconds = False, 0, 0.0
        episode_started = time.perf_counter()
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            started = time.perf_counter()
            obs, _, terminated, truncated, info = env.step(int(action))
            step_seconds += time.perf_counter() - started
            steps += 1
            done = terminated or truncated
            if recording:
                render_started = time.perf_counter()
                frames.append(env.render())
                episode_started += time.perf_counter() - render_started
        if recording:
            save_gif(Path(video_dir) / f"seed_{seed}.gif", frames)
        rows.append({"seed": seed, "success": bool(info["is_success"]), "steps": steps,
                     "target_class": info["target_class"], "target_scale": round(float(info["target_scale"]), 4),
                     "final_distance_m": round(float(info["distance_m"]), 5),
                     "step_ms": 1000 * step_seconds / steps,
                     "episode_ms": 1000 * (time.perf_counter() - episode_started)})
    env.close()
    return rows


def save_gif(path: Path, frames: list[np.ndarray], fps: int = 12) -> None:
    """Write RGB frames as an animated GIF, atomically."""
    import imageio.v3 as iio

    from kukapick.io import write_bytes_atomic

    write_bytes_atomic(path, iio.imwrite("<bytes>", np.stack(frames), extension=".gif", duration=1000 / fps, loop=0))


def evaluate(model_path: Path, episodes: int = 100, perception: str = "oracle",
             first_seed: int = EVAL_FIRST_SEED, workers: int = 1, video_dir: Path | None = None,
             video_episodes: int = 3) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Run the episodes and summarise them; returns (report, per-episode rows)."""
    if episodes <= 0:
        raise ValueError(f"episodes must be positive, got {episodes}")
    if workers <= 0:
        raise ValueError(f"workers must be positive, got {workers}")
    load_policy(model_path)  # fail early, before any worker starts
    seeds = list(range(first_seed, first_seed + episodes))
    video = str(video_dir) if video_dir else None
    if workers == 1:
        rows = run_episodes(str(model_path), seeds, perception, video, video_episodes)
    else:
        # Round-robin chunks: worker 0 holds the first seeds, so it records the videos.
        chunks = [seeds[i::workers] for i in range(workers)]
        videos = [video] + [None] * (workers - 1)
        episodes_to_record = [-(-video_episodes // workers)] * workers
        with ProcessPoolExecutor(workers) as pool:
            parts = pool.map(run_episodes, [str(model_path)] * workers, chunks, [perception] * workers,
                             videos, episodes_to_record)
        rows = sorted((row for part in parts for row in part), key=lambda row: row["seed"])
    return summarise(rows, model_path, perception), rows


def summarise(rows: list[dict[str, Any]], model_path: Path, perception: str) -> dict[str, Any]:
    successes = sum(row["success"] for row in rows)
    low, high = wilson_interval(successes, len(rows))
    per_class = {}
    for name in sorted({row["target_class"] for row in rows}):
        chosen = [row for row in rows if row["target_class"] == name]
        per_class[name] = _rate(chosen)
    per_size = {}
    for low_edge, high_edge in zip(SIZE_BINS[:-1], SIZE_BINS[1:]):
        chosen = [row for row in rows if low_edge <= row["target_scale"] < high_edge]
        if chosen:
            per_size[f"{low_edge:.1f}-{high_edge:.1f}"] = _rate(chosen)
    succeeded = [row["steps"] for row in rows if row["success"]]
    total_steps = sum(row["steps"] for row in rows)
    return {
        "model": str(model_path), "perception": perception, "episodes": len(rows),
        "first_seed": rows[0]["seed"], "successes": successes, "success_rate": successes / len(rows),
        "ci95": [low, high], "per_class": per_class, "per_size": per_size,
        "mean_steps_to_success": float(np.mean(succeeded)) if succeeded else None,
        "mean_step_ms": sum(row["step_ms"] * row["steps"] for row in rows) / total_steps,
        "mean_episode_ms": float(np.mean([row["episode_ms"] for row in rows])),
    }


def _rate(rows: list[dict[str, Any]]) -> dict[str, Any]:
    successes = sum(row["success"] for row in rows)
    return {"episodes": len(rows), "successes": successes, "success_rate": successes / len(rows)}


def rows_to_csv(rows: list[dict[str, Any]]) -> bytes:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue().encode()
