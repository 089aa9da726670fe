"""The centroid-tracking baseline the thesis compares SA-Net with (its Tables 4.5 and 4.6).

No learning beyond three calibrations read off the training shards: the static scene's depth (each
pixel's 90th percentile over the calibration frames, in which the arm moves), the gripper's mean colour
(and a colour-distance threshold that keeps 90% of its pixels), and the median offset from the tracked
3-D point to the tool centre point. Per frame: pixels at least 2 cm in front of the static scene (what
moves: the arm, and what a test set adds) and within the threshold of the gripper colour -> their points
back-projected through the camera -> the per-axis median of those 3-D points -> the grid cell (X, Y, Z).
The foreground is the thesis's blob: its marker's colour stood out from the room, whereas the gripper's
grey is also the table's and the tray's (on colour alone 86% of the matched pixels were scenery, and the
centroid stood still). The action is the axis of the centroid's largest displacement between frames t-2g
and t, the first and the last of the triple (``stop`` below half a step per frame); theta is the
principal axis of the matched pixels' 3-D points, signed away from the robot's base horizontally and
downwards vertically. Anything of the same colour (the look-alike, the cardboard patch hiding it) moves
the centroid: that is the weakness SA-Net's crop and learned features address.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kukapick.envs.camera import Camera
from kukapick.envs.kuka_pick_env import ACTION_DIRECTIONS
from kukapick.envs.robot import ArmConfig
from kukapick.sanet.inputs import Sample
from kukapick.sanet.labels import GRID, HEADING_DIRECTIONS, heading_label
from kukapick.sanet.recording import SANET_CAMERA, RecordingConfig, SANetDataError, load_shard

ROBOT_BASE_M = np.array(ArmConfig().base_position_m)
#: How far in front of the static scene a pixel must be to count as moving (mm): depth is stored in mm.
FOREGROUND_MARGIN_MM = 20.0


@dataclass
class CentroidTracker:
    """Colour-centroid state and action estimates (see the module doc)."""

    gripper_rgb: np.ndarray
    colour_threshold: float
    tcp_offset_m: np.ndarray
    background_depth_mm: np.ndarray  # (H, W): the static scene
    camera: Camera = SANET_CAMERA
    action_step_m: float = RecordingConfig.action_step_m  # the recorded arm's step per action

    @classmethod
    def calibrate(cls, shards: Sequence[Path], camera: Camera = SANET_CAMERA) -> CentroidTracker:
        """Static scene, gripper colour, threshold and centroid-to-TCP offset from training shards (every
        5th frame)."""
        frames = []  # each shard read once; copies, so that the rest of its frames can go
        for path in shards:
            arrays = load_shard(path)
            frames += [{name: arrays[name][t].copy() for name in ("rgb", "depth_mm", "tcp_m", "gripper_mask")}
                       for t in range(0, len(arrays["rgb"]), 5)]
        colours = [frame["rgb"][frame["gripper_mask"]].astype(np.float32) for frame in frames
                   if frame["gripper_mask"].sum() >= 20]
        if not colours:
            raise SANetDataError(f"no frame of the {len(shards)} calibration shard(s) from {Path(shards[0]).parent} "
                                 "shows 20 px of the gripper: the centroid tracker has no colour to learn")
        colours = np.concatenate(colours)
        mean = colours.mean(axis=0)
        threshold = float(np.percentile(np.linalg.norm(colours - mean, axis=1), 90))
        background = np.percentile(np.stack([frame["depth_mm"] for frame in frames]), 90, axis=0)
        tracker = cls(mean, threshold, np.zeros(3), background.astype(np.float32), camera)
        offsets = [frame["tcp_m"] - point for frame in frames
                   if (point := tracker.centroid_m(frame["rgb"], frame["depth_mm"])[0]) is not None]
        if not offsets:
            raise SANetDataError(f"the gripper's colour matches no frame of the {len(shards)} calibration shard(s) "
                                 f"from {Path(shards[0]).parent}: no centroid-to-TCP offset to learn")
        tracker.tcp_offset_m = np.median(np.array(offsets), axis=0)
        return tracker

    def points_m(self, rgb: np.ndarray, depth_mm: np.ndarray) -> np.ndarray:
        """World points (N, 3) of the pixels in front of the static scene that match the gripper's colour."""
        if depth_mm.shape != self.background_depth_mm.shape:
            raise SANetDataError(f"frames of {depth_mm.shape[1]} x {depth_mm.shape[0]} px, the tracker was calibrated"
                                 f" on {self.background_depth_mm.shape[1]} x {self.background_depth_mm.shape[0]}")
        moving = depth_mm < self.background_depth_mm - FOREGROUND_MARGIN_MM
        match = moving & (np.linalg.norm(rgb.astype(np.float32) - self.gripper_rgb, axis=2) <= self.colour_threshold)
        v, u = np.nonzero(match)
        if len(u) == 0:
            return np.zeros((0, 3))
        if len(u) > 400:  # a subsample is plenty for a centroid and an axis
            keep = np.linspace(0, len(u) - 1, 400).astype(int)
            u, v = u[keep], v[keep]
        return self.camera.back_project(u + 0.5, v + 0.5, depth_mm[v, u].astype(float) / 1000.0)

    def centroid_m(self, rgb: np.ndarray, depth_mm: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
        """The matched pixels' 3-D centroid (None when nothing matches) and the points themselves."""
        points = self.points_m(rgb, depth_mm)
        if len(points) < 5:
            return None, points
        return np.median(points, axis=0), points

    def predict(self, rgb: np.ndarray, depth_mm: np.ndarray, frames: Sequence[int]) -> tuple[int, int, int, int, int]:
        """(X, Y, Z, theta, action) for the frame triple ``frames`` of one episode's arrays."""
        first, _, t = frames
        centre, points = self.centroid_m(rgb[t], depth_mm[t])
        earlier, _ = self.centroid_m(rgb[first], depth_mm[first])
        if centre is None:  # nothing of the gripper's colour in view: the grid's middle, "stop", "down"
            x, y, z = (cell // 2 for cell in GRID.cells)
            return x, y, z, len(HEADING_DIRECTIONS) - 1, 0
        x, y, z = GRID.cell(centre + self.tcp_offset_m)
        theta = heading_label(self._signed_axis(points, centre))
        action = 0
        if earlier is not None:
            per_frame = (centre - earlier) / (t - first)
            scores = ACTION_DIRECTIONS[1:] @ per_frame
            if scores.max() >= self.action_step_m / 2:
                action = int(np.argmax(scores)) + 1
        return x, y, z, theta, action

    @staticmethod
    def _signed_axis(points: np.ndarray, centre: np.ndarray) -> np.ndarray:
        _, _, vt = np.linalg.svd(points - centre, full_matrices=False)
        axis = vt[0]
        if abs(axis[2]) > np.linalg.norm(axis[:2]):
            return axis if axis[2] < 0 else -axis
        away = centre[:2] - ROBOT_BASE_M[:2]
        return axis if axis[:2] @ away >= 0 else -axis


def centroid_predictions(tracker: CentroidTracker, shards: Sequence[Path], samples: Sequence[Sample]
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Predicted and true labels ``(N, 5)`` of the baseline over samples."""
    predicted, truth = [], []
    by_shard: dict[int, list[Sample]] = {}
    for sample in samples:
        by_shard.setdefault(sample.shard, []).append(sample)
    for shard, shard_samples in by_shard.items():
        arrays = load_shard(shards[shard])
        for sample in shard_samples:
            predicted.append(tracker.predict(arrays["rgb"], arrays["depth_mm"], sample.frames))
            truth.append(sample.labels)
    return np.array(predicted), np.array(truth)
