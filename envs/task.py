"""The task layer: the duck and the ball in the tray, which one is the target, reward and success.

Reward (per action; ``d`` is the TCP-to-target distance in metres after the action, ``d_prev``
before it):

    r = 0.005 + 0.008 * exp(-d / 0.05)   if d < d_prev - 1e-4     (moved closer: more the closer it is)
    r = -0.015                           otherwise                 (moved away, or did not move)
    r = +1.0                             on the step whose scripted grasp lifts the target (success)
    r = -0.5                             on the step whose scripted grasp fails

The constant plus exponential follows the seed design ("0.01 + exp(-d)/1000"), with a distance scale
that makes the exponential matter over this scene's 0-0.5 m. A move closer always earns less than a
move away costs (at most 0.013 against 0.015), so stepping back and forth near the target loses
reward: with a larger closeness bonus a DQN learns to hover and farm it instead of grasping.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, replace

import numpy as np
import pybullet as p

from kukapick.envs.sim import Simulation

OBJECT_CLASSES = ("duck", "ball")


@dataclass(frozen=True)
class ObjectSpec:
    """A pickable object from ``pybullet_data``: its file, horizontal radius at scale 1 (m) and the
    roll (rad) that stands it upright (the duck's mesh is modelled Y-up)."""

    name: str
    urdf: str
    radius_m: float
    upright_roll_rad: float = 0.0


OBJECT_SPECS = {
    "duck": ObjectSpec("duck", "duck_vhacd.urdf", radius_m=0.055, upright_roll_rad=math.pi / 2),
    "ball": ObjectSpec("ball", "sphere_small.urdf", radius_m=0.03),
}


@dataclass(frozen=True)
class TaskConfig:
    """Randomisation ranges and success thresholds (metres unless named otherwise)."""

    #: Region of the tray floor where object centres are placed (x range, y range), world frame.
    placement_x_m: tuple[float, float] = (0.52, 0.74)
    placement_y_m: tuple[float, float] = (-0.06, 0.21)
    scale_range: tuple[float, float] = (0.8, 1.2)
    #: Free space kept between the two objects' outlines.
    clearance_m: float = 0.03
    #: The grasp is a success when the target's centre ends this far above the tray floor.
    lift_success_height_m: float = 0.10
    closer_bonus: float = 0.005
    closeness_gain: float = 0.008
    closeness_scale_m: float = 0.05
    away_penalty: float = -0.015
    success_reward: float = 1.0
    failed_grasp_reward: float = -0.5


class PickTask:
    """Places the duck and the ball, names the target, and scores the arm's progress towards it."""

    def __init__(self, sim: Simulation, config: TaskConfig = TaskConfig()) -> None:
        scale_range = tuple(np.atleast_1d(config.scale_range))  # a bare number too gets the message below
        if len(scale_range) != 2 or not all(isinstance(v, numbers.Real) and math.isfinite(v) for v in scale_range) \
                or not 0.0 < scale_range[0] <= scale_range[1]:
            raise ValueError(f"scale_range must be (low, high) with 0 < low <= high, finite, got {config.scale_range}")
        # Placement draws pairs until one is far enough apart: up to the region's short side 8% or more of
        # the draws are (0.22 m here); past it they grow rare and a reset would fail at random mid-training.
        region_side_m = min(config.placement_x_m[1] - config.placement_x_m[0],
                            config.placement_y_m[1] - config.placement_y_m[0])
        if _min_gap_m(config, {name: scale_range[1] for name in OBJECT_CLASSES}) > region_side_m:
            raise ValueError(f"scale_range {config.scale_range}: objects scaled by {scale_range[1]} cannot be placed"
                             f" {config.clearance_m} m apart in the {region_side_m:.2f} m placement region")
        self.sim = sim
        self.config = replace(config, scale_range=(float(scale_range[0]), float(scale_range[1])))
        self.body_ids: dict[str, int] = {}
        self.scales: dict[str, float] = {}
        self._rest_offset_m: dict[str, float] = {}
        self.target_class = OBJECT_CLASSES[0]

    @property
    def target_id(self) -> int:
        return self.body_ids[self.target_class]

    @property
    def target_scale(self) -> float:
        return self.scales[self.target_class]

    def reset(self, rng: np.random.Generator, target_class: str | None) -> None:
        """Resize (by reloading only what changed size), place and yaw both objects; pick the target."""
        cfg = self.config
        scales = {name: float(rng.uniform(*cfg.scale_range)) for name in OBJECT_CLASSES}
        positions = self._sample_positions(rng, scales)
        for name in OBJECT_CLASSES:
            if self.scales.get(name) != scales[name]:
                self._load(name, scales[name])
            yaw = float(rng.uniform(-math.pi, math.pi))
            xy = positions[name]
            z = self.sim.layout.tray_floor_z_m + self._rest_offset_m[name]
            orientation = p.getQuaternionFromEuler((OBJECT_SPECS[name].upright_roll_rad, 0.0, yaw))
            self.sim.set_body_pose(self.body_ids[name], np.array([xy[0], xy[1], z]), orientation)
        choice = OBJECT_CLASSES[int(rng.integers(len(OBJECT_CLASSES)))]
        self.target_class = target_class or choice

    def _load(self, name: str, scale: float) -> None:
        if name in self.body_ids:
            self.sim.remove_body(self.body_ids[name])
        spec = OBJECT_SPECS[name]
        upright = p.getQuaternionFromEuler((spec.upright_roll_rad, 0.0, 0.0))
        body = self.sim.load_urdf(spec.urdf, (0.0, 0.0, 1.0), upright, scale=scale)
        # PyBullet poses are those of the centre of mass: keep its height above the lowest point.
        aabb_min_z = p.getAABB(body, physicsClientId=self.sim.client_id)[0][2]
        self._rest_offset_m[name] = self.sim.body_pose(body)[0][2] - aabb_min_z
        self.body_ids[name] = body
        self.scales[name] = scale

    def _sample_positions(self, rng: np.random.Generator, scales: dict[str, float]) -> dict[str, np.ndarray]:
        """Object centres (x, y) in the placement region whose outlines keep ``clearance_m`` apart."""
        cfg = self.config
        low = np.array([cfg.placement_x_m[0], cfg.placement_y_m[0]])
        high = np.array([cfg.placement_x_m[1], cfg.placement_y_m[1]])
        min_gap = _min_gap_m(cfg, scales)
        for _ in range(1000):
            positions = {name: rng.uniform(low, high) for name in OBJECT_CLASSES}
            if np.linalg.norm(positions["duck"] - positions["ball"]) >= min_gap:
                return positions
        raise ValueError(f"cannot place both objects {min_gap:.3f} m apart in the placement region")

    def target_position(self) -> np.ndarray:
        return self.sim.body_pose(self.target_id)[0]

    def lifted(self) -> bool:
        """Whether the target's centre is ``lift_success_height_m`` above the tray floor."""
        floor = self.sim.layout.tray_floor_z_m
        return bool(self.target_position()[2] - floor >= self.config.lift_success_height_m)

    def shaped_reward(self, distance_m: float, previous_distance_m: float) -> float:
        """Distance-shaped reward of one reaching action (formula in the module docstring)."""
        cfg = self.config
        if distance_m < previous_distance_m - 1e-4:
            return cfg.closer_bonus + cfg.closeness_gain * math.exp(-distance_m / cfg.closeness_scale_m)
        return cfg.away_penalty


def _min_gap_m(config: TaskConfig, scales: dict[str, float]) -> float:
    """Distance (m) the two objects' centres must keep: their scaled radii plus the clearance."""
    return sum(OBJECT_SPECS[name].radius_m * scales[name] for name in OBJECT_CLASSES) + config.clearance_m
