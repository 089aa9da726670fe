"""The vision pipeline as a :class:`~kukapick.agents.perception.Perception`: camera -> detector -> MLP.

At reset, and again every ``redetect_every`` steps, the detector camera is rendered, the target
class's best box is mapped to table (x, y) by the box-to-XY MLP of that class (or the shared one of
an older run), and the target's height is the tray floor plus the mapping's height estimate from the
box (a run trained on a dataset with ``z_m``), or else plus the class's nominal centre height. When a re-detection finds nothing (the gripper above the tray hides the object, say) the last
estimate stands; when the first one finds nothing the episode is marked ``missed_detection`` and the
policy sees the centre of the task's placement region instead (:func:`placement_centre`).
Per-stage wall-clock times (render, detect, map) accumulate in :attr:`stage_seconds`.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from kukapick.envs.task import OBJECT_CLASSES
from kukapick.mapping.box_to_xy import NOMINAL_CENTRE_HEIGHT_M, MappingSet


def placement_centre(env: gym.Env, class_name: str) -> np.ndarray:
    """Centre (x, y) of the task's placement region at the class's nominal centre height (m, world)."""
    base = env.unwrapped
    config = base.task.config
    return np.array([sum(config.placement_x_m) / 2, sum(config.placement_y_m) / 2,
                     base.sim.layout.tray_floor_z_m + NOMINAL_CENTRE_HEIGHT_M.get(class_name, 0.04)])


class VisionPerception:
    """Target position from the detector camera, a trained detector and a box-to-XY model."""

    name = "detector"

    def __init__(self, detector_path: Path, mapping_path: Path, redetect_every: int = 10,
                 score_threshold: float = 0.5) -> None:
        from kukapick.detection.model import Detector

        if redetect_every <= 0:
            raise ValueError(f"redetect_every must be positive, got {redetect_every}")
        self.detector = Detector.load(Path(detector_path))
        self.mapping = MappingSet.load(Path(mapping_path))
        # The env targets either class: one the detector cannot find or the mapping cannot place would
        # fail, or miss every detection, only in the episodes that target it, deep into an evaluation.
        for run, known, path in (("detector", self.detector.config.classes, detector_path),
                                 ("mapping", self.mapping.classes, mapping_path)):
            missing = [name for name in OBJECT_CLASSES if name not in known]
            if missing:
                raise ValueError(f"{path}: the {run} has no {' or '.join(missing)} class (it has {sorted(known)}),"
                                 f" and the env targets each of {list(OBJECT_CLASSES)}")
        self.redetect_every = redetect_every
        self.score_threshold = score_threshold
        self.stage_seconds = {"render": 0.0, "detect": 0.0, "map": 0.0}
        self.detections = 0
        self._estimate: np.ndarray | None = None
        self._steps = 0
        self.missed_detection = False

    def reset(self, env: gym.Env, info: dict[str, Any]) -> None:
        self._steps = 0
        self._estimate = None
        self.missed_detection = False
        self._detect(env, info)
        if self._estimate is None:
            self.missed_detection = True
            self._estimate = placement_centre(env, info["target_class"])

    def estimate(self, env: gym.Env, info: dict[str, Any]) -> np.ndarray:
        if self._steps and self._steps % self.redetect_every == 0:
            self._detect(env, info)
        self._steps += 1
        return self._estimate

    def _detect(self, env: gym.Env, info: dict[str, Any]) -> None:
        from kukapick.envs import DETECTOR_CAMERA

        base = env.unwrapped
        started = time.perf_counter()
        rgb = base.render_camera_frame(DETECTOR_CAMERA).rgb
        rendered = time.perf_counter()
        box = self.detector.predict(rgb, self.score_threshold).best(info["target_class"])
        detected = time.perf_counter()
        self.detections += 1
        self.stage_seconds["render"] += rendered - started
        self.stage_seconds["detect"] += detected - rendered
        if box is None:
            return
        x, y = self.mapping.predict(box, info["target_class"])
        height = self.mapping.predict_height(box, info["target_class"])
        if height is None:
            height = NOMINAL_CENTRE_HEIGHT_M[info["target_class"]]
        z = base.sim.layout.tray_floor_z_m + height
        self._estimate = np.array([x, y, z])
        self.stage_seconds["map"] += time.perf_counter() - detected
