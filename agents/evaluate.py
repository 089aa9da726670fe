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

from kukapick.agents.policy_file import LoadedPolicy, read_dqn_policy

EVAL_FIRST_SEED = 1_000_000
SIZE_BINS = (0.8, 0.9, 1.0, 1.1, 1.2, 1.3)
OBS_MODE_BY_SHAPE = {(10,): "state", (3,): "seed"}
#: How many of an evaluation's first episodes ``video_dir`` gets as GIFs, unless told.
VIDEO_EPISODES = 3


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval for a binomial proportion."""
    if trials <= 0:
        raise ValueError(f"trials must be positive, got {trials}")
    p_hat = successes / trials
    denominator = 1 + z * z / trials
    centre = (p_hat + z * z / (2 * trials)) / denominator
    half_width = z * math.sqrt(p_hat * (1 - p_hat) / trials + z * z / (4 * trials * trials)) / denominator
    return max(0.0, centre - half_width), min(1.0, centre + half_width)


def load_policy(model_path: Path) -> tuple[LoadedPolicy, str]:
    """A DQN zip's Q-network, read without SB3's loader and without unpickling
    (:func:`~kukapick.agents.policy_file.read_dqn_policy`), and the observation mode it was trained on;
    clear errors otherwise."""
    model_path = Path(model_path)
    model = read_dqn_policy(model_path)
    shape = tuple(model.observation_space.shape or ())
    if shape not in OBS_MODE_BY_SHAPE or model.action_space.n != 7:
        raise ValueError(
            f"{model_path} expects observations of shape {shape} and {model.action_space.n} actions; "
            f"KukaPick-v0 offers 'state' (10,) or 'seed' (3,) observations and 7 actions"
        )
    return model, OBS_MODE_BY_SHAPE[shape]


def run_episodes(model_path: str, seeds: list[int], perception: str, perception_options: dict | None = None,
                 video_dir: str | None = None, video_episodes: int = 0, progress: str | None = None
                 ) -> list[dict[str, Any]]:
    """One row per seeded episode: outcome, its cause, target, steps and per-stage wall-clock times.

    With ``video_dir``, the first ``video_episodes`` seeds are also saved as ``seed_<seed>.gif``
    (observer camera); rendering the video is left out of the timings. With ``progress``, a progress
    bar of that name counts the episodes.
    """
    from tqdm import tqdm

    from kukapick.agents.train_dqn import make_env

    model, obs_mode = load_policy(Path(model_path))
    env = make_env(obs_mode, perception, perception_options, render_mode="rgb_array" if video_dir else None)
    try:
        seer = env.perception
        rows = []
        for index, seed in enumerate(tqdm(seeds, desc=progress, unit="episode", disable=progress is None)):
            stages_before = dict(getattr(seer, "stage_seconds", {}))
            physics_before = env.physics_seconds
            obs, info = env.reset(seed=seed)
            mapping_error_m = float(np.linalg.norm(info["perceived_target_position"][:2] - info["target_position"][:2]))
            recording = video_dir is not None and index < video_episodes
            frames = [env.render()] if recording else []
            done, steps, step_seconds, policy_seconds, video_seconds = False, 0, 0.0, 0.0, 0.0
            episode_started = time.perf_counter()
            while not done:
                started = time.perf_counter()
                action, _ = model.predict(obs, deterministic=True)
                acted = time.perf_counter()
                obs, _, terminated, truncated, info = env.step(int(action))
                step_seconds += time.perf_counter() - acted
                policy_seconds += acted - started
                steps += 1
                done = terminated or truncated
                if recording:
                    render_started = time.perf_counter()
                    frames.append(env.render())
                    video_seconds += time.perf_counter() - render_started
            if recording:  # encoding the GIF is video time too, left out of the episode's
                render_started = time.perf_counter()
                save_gif(Path(video_dir) / f"seed_{seed}.gif", frames)
                video_seconds += time.perf_counter() - render_started
            stage_ms = {name: 1000 * (value - stages_before.get(name, 0.0))
                        for name, value in getattr(seer, "stage_seconds", {}).items()}
            stage_ms.update(policy=1000 * policy_seconds, physics=1000 * (env.physics_seconds - physics_before))
            rows.append({"seed": seed, "success": bool(info["is_success"]),
                         "failure_cause": failure_cause(info, terminated, getattr(seer, "missed_detection", False),
                                                        mapping_error_m),
                         "steps": steps, "target_class": info["target_class"],
                         "target_scale": round(float(info["target_scale"]), 4),
                         "final_distance_m": round(float(info["distance_m"]), 5),
                         "mapping_error_m": round(mapping_error_m, 5),
                         "step_ms": 1000 * step_seconds / steps,
                         "episode_ms": 1000 * (time.perf_counter() - episode_started - video_seconds),
                         **{f"{name}_ms": round(ms, 3) for name, ms in stage_ms.items()}})
    finally:
        env.close()
    return rows


#: A perceived target further than this from the truth (xy, m) counts as a mapping failure.
MAPPING_FAILURE_M = 0.02


def failure_cause(info: dict[str, Any], terminated: bool, missed_detection: bool, mapping_error_m: float) -> str:
    """"" for a success; else missed_detection, mapping_error, failed_grasp or timeout."""
    if info["is_success"]:
        return ""
    if missed_detection:
        return "missed_detection"
    if mapping_error_m > MAPPING_FAILURE_M:
        return "mapping_error"
    return "failed_grasp" if terminated else "timeout"


def save_gif(path: Path, frames: list[np.ndarray], fps: int = 12) -> None:
    """Write RGB frames as an animated GIF, atomically."""
    import imageio.v3 as iio

    from kukapick.io import write_bytes_atomic

    write_bytes_atomic(path, iio.imwrite("<bytes>", np.stack(frames), extension=".gif", duration=1000 / fps, loop=0))


def evaluate(model_path: Path, episodes: int = 100, perception: str = "oracle",
             first_seed: int = EVAL_FIRST_SEED, workers: int = 1, video_dir: Path | None = None,
             video_episodes: int = VIDEO_EPISODES, perception_options: dict | None = None, progress: bool = False,
             ) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Run the episodes and summarise them; returns (report, per-episode rows). With ``progress``, a
    progress bar counts the episodes (with ``workers``, the first worker's share of them)."""
    if episodes <= 0:
        raise ValueError(f"episodes must be positive, got {episodes}")
    if workers <= 0:
        raise ValueError(f"workers must be positive, got {workers}")
    load_policy(model_path)  # fail early, before any worker starts
    seeds = list(range(first_seed, first_seed + episodes))
    video = str(video_dir) if video_dir else None
    if workers == 1:
        rows = run_episodes(str(model_path), seeds, perception, perception_options, video, video_episodes,
                            "evaluating" if progress else None)
    else:
        # Round-robin chunks: the first video_episodes seeds open the chunks, so each worker records
        # as many of its first episodes as it holds of them.
        chunks = [seeds[i::workers] for i in range(workers)]
        episodes_to_record = [len(range(i, video_episodes, workers)) for i in range(workers)]
        videos = [video if count else None for count in episodes_to_record]
        with ProcessPoolExecutor(workers) as pool:
            bars = [f"evaluating (worker 1 of {workers}: {len(chunks[0])} episodes)" if progress else None]
            parts = pool.map(run_episodes, [str(model_path)] * workers, chunks, [perception] * workers,
                             [perception_options] * workers, videos, episodes_to_record, bars + [None] * (workers - 1))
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
        "stage_ms_per_step": {name.removesuffix("_ms"): sum(row[name] for row in rows) / total_steps
                              for name in rows[0] if name.endswith("_ms") and name not in ("step_ms", "episode_ms")},
        "failures": {cause: sum(row["failure_cause"] == cause for row in rows)
                     for cause in ("missed_detection", "mapping_error", "failed_grasp", "timeout")},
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
