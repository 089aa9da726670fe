"""``SANetObserver``: a trained SA-Net turning an episode's observer frames into (state, action) per step.

This is SA-Net's purpose: a camera's view of a robot becomes a state-action trajectory, the input of
inverse reinforcement learning. At step t the observer looks at frames t-2g, t-g and t with a fixed
gap ``g``, so the first ``2g`` steps get no estimate. The default, 2, is the thesis's smallest: a frame's
action is what the arm did since the previous frame, and at the steps after a change the three frames
show both actions, so the estimate lags the change by up to ``2g`` steps. Over the 40 episodes of the
``test_normal`` set the action agreed with the simulator at 82.6% of the steps at gap 2 and 66.6% at gap
4, and at 98.2% and 99.0% of the steps whose frames show one action (``docs/RESULTS.md``).
"""

from __future__ import annotations

import csv
import io
import resource
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from kukapick.envs.camera import Camera
from kukapick.envs.kuka_pick_env import ACTION_NAMES
from kukapick.io import read_json, write_bytes_atomic
from kukapick.sanet.inputs import make_inputs
from kukapick.sanet.labels import HEAD_NAMES, HEADING_NAMES
from kukapick.sanet.recording import episode_seeds
from kukapick.sanet.train import checkpoint_camera, load_model


@dataclass(frozen=True)
class StepEstimate:
    """SA-Net's estimate at one step: grid cell, heading, action (class indices)."""

    step: int
    x: int
    y: int
    z: int
    theta: int
    action: int


def training_episode_seeds(model_path: Path, checkpoint: dict) -> range | None:
    """The episode seeds (:func:`kukapick.sanet.recording.episode_seed`) of a model's training data: as its
    checkpoint records them, or for one saved before it did, its run's data folder's (``RUN/settings.json``
    beside ``RUN/fold_k/model.pt``) where that folder is here; else None."""
    if "episode_seeds" in checkpoint:
        return range(*checkpoint["episode_seeds"])
    settings_path = model_path.parent.parent / "settings.json"
    data = Path(read_json(settings_path).get("data", "")) if settings_path.is_file() else None
    return episode_seeds(data) if data and (data / "dataset.json").is_file() else None


class SANetObserver:
    """Wraps a trained SA-Net checkpoint (``fold_k/model.pt``) for whole episodes."""

    def __init__(self, model_path: Path, gap: int = 2, device: str = "cpu", camera: Camera | None = None) -> None:
        """``camera``: the one that renders the frames it is given (phase I back-projects the box with it);
        by default the one that rendered the model's training data. Its image size must be the
        training data's: the crops would show the gripper at another scale."""
        if not 2 <= gap <= 6:
            raise ValueError(f"gap must be in 2..6 (the thesis's range), got {gap}")
        self.model, checkpoint = load_model(model_path, device)
        trained_on = checkpoint_camera(checkpoint)
        self.camera = trained_on if camera is None else camera
        if self.camera.size_px != trained_on.size_px:
            raise ValueError(f"{model_path} was trained on {trained_on.width} x {trained_on.height} frames; "
                             f"the camera renders {self.camera.width} x {self.camera.height}")
        self.gap = gap
        self.device = device
        self.training_episode_seeds = training_episode_seeds(Path(model_path), checkpoint)

    def estimate(self, rgb: np.ndarray, depth_mm: np.ndarray, boxes_xyxy: np.ndarray, step: int) -> StepEstimate:
        """The estimate at ``step`` from an episode's frames ``rgb (T, H, W, 3)``, ``depth_mm (T, H, W)``
        and phase I's gripper boxes ``(T, 4)``."""
        if step < 2 * self.gap or step >= len(rgb):
            raise ValueError(f"step {step} needs frames {step - 2 * self.gap}..{step} of {len(rgb)}")
        frames = (step - 2 * self.gap, step - self.gap, step)
        config = self.model.config
        inputs = make_inputs(rgb, depth_mm, frames, boxes_xyxy[step], config.frame_hw, config.crop_hw,
                             self.camera, config.use_depth, config.detection)
        with torch.no_grad():
            outputs = self.model(*(torch.from_numpy(array)[None].to(self.device) for array in inputs))
        return StepEstimate(step, *(int(outputs[name].argmax(1)) for name in HEAD_NAMES))

    def observe(self, arrays: dict[str, np.ndarray], episode: str = "") -> tuple[list[dict], dict]:
        """Rows (estimate beside the simulator's truth, per step) and a summary for one episode's shard
        arrays: agreement per head, ms per observation and the process's peak memory."""
        return self.observe_episodes([(episode, arrays)])

    def observe_episodes(self, episodes: Iterable[tuple[str, dict[str, np.ndarray]]]) -> tuple[list[dict], dict]:
        """:meth:`observe` over several ``(name, shard arrays)`` episodes: one row per step, each with its
        episode's name, and one summary over all of them.

        The summary's ``action_agreement_steady`` counts only the steps whose frames t-2g..t all show the
        same action, as every training sample does: at the other steps the frames show the previous
        action too, and the estimate lags the change by up to ``2g`` steps."""
        rows, seconds, steady = [], [], []
        for episode, arrays in episodes:
            actions = arrays["action"]
            for step in range(2 * self.gap, len(arrays["rgb"])):
                started = time.perf_counter()
                estimate = self.estimate(arrays["rgb"], arrays["depth_mm"], arrays["gripper_box_xyxy"], step)
                seconds.append(time.perf_counter() - started)
                truth = dict(zip(("x", "y", "z"), (int(v) for v in arrays["cell_xyz"][step])))
                truth |= {"theta": int(arrays["theta"][step]), "action": int(actions[step])}
                row = {"episode": episode, "step": step}
                for name in HEAD_NAMES:
                    row[f"{name}_estimated"] = getattr(estimate, name)
                    row[f"{name}_true"] = truth[name]
                row["theta_name"] = HEADING_NAMES[estimate.theta]
                row["action_name"] = ACTION_NAMES[estimate.action]
                rows.append(row)
                steady.append(truth["action"] >= 0 and bool(np.all(actions[step - 2 * self.gap + 1:step + 1] == truth["action"])))
        agreement = {name: _agreement([row for row in rows if row[f"{name}_true"] >= 0],  # action -1: no visible action
                                      lambda row, name=name: row[f"{name}_estimated"] == row[f"{name}_true"])
                     for name in HEAD_NAMES}
        both = [row for row in rows if row["action_true"] >= 0]
        summary = {
            "episodes": len({row["episode"] for row in rows}), "steps": len(rows), "gap": self.gap,
            "agreement": agreement,
            "action_agreement_steady": _agreement([row for row, calm in zip(rows, steady) if calm],
                                                  lambda row: row["action_estimated"] == row["action_true"]),
            "steady_steps": int(sum(steady)),
            "state_action_agreement": _agreement(both, lambda row: all(row[f"{n}_estimated"] == row[f"{n}_true"]
                                                                        for n in HEAD_NAMES)),
            "mean_ms_per_observation": float(1000 * np.mean(seconds[1:] or seconds)) if seconds else None,
            "peak_memory_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,  # Linux: KiB
        }
        return rows, summary


def _agreement(rows: list[dict], agrees: Callable[[dict], bool]) -> float | None:
    """The share of ``rows`` for which ``agrees`` holds; None without rows."""
    return float(np.mean([agrees(row) for row in rows])) if rows else None


def rows_to_csv(rows: list[dict], path: Path) -> None:
    """Write the observer's rows as CSV, atomically."""
    if not rows:
        raise ValueError("no rows to write: the episode is shorter than the observer's frame span")
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    write_bytes_atomic(path, buffer.getvalue().encode())
