"""``KukaPick-v0``: reach the duck or the ball with the Kuka iiwa, then a scripted grasp and lift.

Composes the layers: :class:`~kukapick.envs.sim.Simulation` (client and furniture),
:class:`~kukapick.envs.robot.KukaArm` (IK and gripper) and :class:`~kukapick.envs.task.PickTask`
(objects, reward, success).

Actions, ``Discrete(7)``: 0 stop, 1 left (+y), 2 right (-y), 3 down (-z), 4 forward (+x),
5 backward (-x), 6 up (+z). Each moves the commanded TCP target ``action_step_m`` (default 0.02 m)
along its axis, clamped to the workspace, in ``action_step_m / ik_step_m`` physics sub-steps of
1/240 s (default 20; see :mod:`kukapick.envs.robot` for the motion scheme). With the start pose
0.28 m above the tray floor and the objects placed in ``TaskConfig``'s placement region, the scripted
oracle's episodes take 21 actions on average (``docs/RESULTS.md``), well inside the 50-step limit.

Grasp: the action that brings the commanded TCP down to ``grasp_height_m`` above the tray floor (the
floor of the workspace) closes the fingers, lifts the TCP by ``lift_m`` and holds; the episode then
terminates, a success if the target's centre is at least ``TaskConfig.lift_success_height_m``
(0.10 m) above the tray floor. The reward is documented in :mod:`kukapick.envs.task`.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from kukapick.envs.camera import DETECTOR_CAMERA, OBSERVER_CAMERA, Camera, CameraFrame, Lighting
from kukapick.envs.robot import KukaArm
from kukapick.envs.sim import TIME_STEP_S, Simulation
from kukapick.envs.task import OBJECT_CLASSES, PickTask, TaskConfig

ACTION_NAMES = ("stop", "left", "right", "down", "forward", "backward", "up")
ACTION_DIRECTIONS = np.array(
    [[0, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, -1], [1, 0, 0], [-1, 0, 0], [0, 0, 1]], dtype=float
)
DOWN_ACTION = 3
OBS_MODES = ("state", "seed", "rgbd")


class KukaPickEnv(gym.Env):
    """Gymnasium environment of the kukapick pick task.

    Args:
        obs_mode: ``"state"`` (10 floats: TCP xyz, fingertip gap, target xyz, target minus TCP; metres),
            ``"seed"`` (the original work's 3 floats: target minus TCP) or ``"rgbd"`` (dict of the
            detector camera's ``rgb`` uint8 (H, W, 3) and ``depth`` float32 (H, W, 1) in metres).
        render_mode: ``"rgb_array"`` (observer camera frames) or ``"human"`` (PyBullet GUI window).
        target: ``"duck"``, ``"ball"`` or ``None`` (drawn each episode); ``reset(options={"target": ...})``
            overrides it for one episode.
        scale_range: object size factors drawn uniformly per episode.
        action_step_m: TCP displacement of one action.
        ik_step_m: TCP target advance per physics sub-step; must divide ``action_step_m``.
        image_size: (height, width) of ``"rgbd"`` observations.
        render_size: (height, width) of ``render()`` frames.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 12}

    #: TCP workspace relative to the tray floor (x, y world; z above the floor), metres.
    workspace_low_m = np.array([0.44, -0.14, 0.05])
    workspace_high_m = np.array([0.82, 0.30, 0.40])
    home_tcp_m = np.array([0.55, 0.075, 0.28])
    #: Half-widths of the box around ``home_tcp_m`` in which each episode's start TCP is drawn.
    start_jitter_m = np.array([0.03, 0.03, 0.02])
    lift_m = 0.2
    close_substeps = 60
    hold_substeps = 30

    def __init__(
        self,
        obs_mode: str = "state",
        render_mode: str | None = None,
        target: str | None = None,
        scale_range: tuple[float, float] = (0.8, 1.2),
        action_step_m: float = 0.02,
        ik_step_m: float = 0.001,
        image_size: tuple[int, int] = (84, 84),
        render_size: tuple[int, int] = (240, 320),
    ) -> None:
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode must be one of {OBS_MODES}, got {obs_mode!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        _check_target(target, "target")
        image_size, render_size = _check_size(image_size, "image_size"), _check_size(render_size, "render_size")
        if not all(isinstance(v, numbers.Real) for v in (action_step_m, ik_step_m)) \
                or not (math.isfinite(action_step_m) and 0 < ik_step_m <= action_step_m):
            raise ValueError(f"need 0 < ik_step_m <= action_step_m, got {ik_step_m} and {action_step_m}")
        n_substeps = action_step_m / ik_step_m
        if abs(n_substeps - round(n_substeps)) > 1e-6:
            raise ValueError(f"ik_step_m={ik_step_m} must divide action_step_m={action_step_m}")
        self.obs_mode = obs_mode
        self.render_mode = render_mode
        self.target = target
        self.action_step_m = float(action_step_m)
        self.ik_step_m = float(ik_step_m)
        self.n_substeps = int(round(n_substeps))
        self.metadata = {**self.metadata, "render_fps": int(round(1.0 / (self.n_substeps * TIME_STEP_S)))}

        self.sim = Simulation(gui=render_mode == "human")
        try:  # the task and the cameras check their own arguments: a bad one must not leave the client connected
            self.arm = KukaArm(self.sim)
            self.task = PickTask(self.sim, TaskConfig(scale_range=scale_range))
            floor_z = self.sim.layout.tray_floor_z_m
            self._floor = np.array([0.0, 0.0, floor_z])
            self.grasp_height_m = float(self.workspace_low_m[2])
            self.detector_camera = DETECTOR_CAMERA.resized(image_size[1], image_size[0])
            self.render_camera = OBSERVER_CAMERA.resized(render_size[1], render_size[0])
            self.action_space = spaces.Discrete(len(ACTION_NAMES))
            self.observation_space = self._make_observation_space(image_size)
        except BaseException:
            self.sim.close()
            raise
        self._commanded_tcp = self.home_tcp_m + self._floor
        self._distance_m = 0.0

    # --- spaces ------------------------------------------------------------------------------
    def _make_observation_space(self, image_size: tuple[int, int]) -> spaces.Space:
        # The TCP lags or overshoots its commanded, clamped target: by millimetres mostly, by centimetres
        # at the far x edge, which is partly out of reach (benchmarks/tcp_tracking.py).
        margin = 0.05
        tcp_low = self.workspace_low_m + self._floor - margin
        tcp_high = self.workspace_high_m + self._floor + np.array([margin, margin, self.lift_m])
        # Target: anywhere over the tray's outline, from its floor to lifted above the workspace.
        target_low = np.array([0.34, -0.23, self._floor[2] - 0.05])
        target_high = np.array([0.94, 0.40, tcp_high[2]])
        if self.obs_mode == "rgbd":
            height, width = image_size
            return spaces.Dict({
                "rgb": spaces.Box(0, 255, (height, width, 3), np.uint8),
                "depth": spaces.Box(0.0, self.detector_camera.far_m, (height, width, 1), np.float32),
            })
        relative_low, relative_high = target_low - tcp_high, target_high - tcp_low
        if self.obs_mode == "seed":
            low, high = relative_low, relative_high
        else:
            low = np.concatenate([tcp_low, [0.0], target_low, relative_low])
            high = np.concatenate([tcp_high, [0.25], target_high, relative_high])
        return spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)

    # --- gymnasium API -----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        target = options.pop("target", self.target)
        if options:
            raise ValueError(f"unknown reset option(s) {sorted(options)}; the only one is 'target'")
        _check_target(target, "options['target']")
        rng = self.np_random
        start = self.home_tcp_m + rng.uniform(-self.start_jitter_m, self.start_jitter_m)
        self._commanded_tcp = start + self._floor
        self.arm.reset_to(self._commanded_tcp)
        self.task.reset(rng, target)
        self.sim.step(self.n_substeps)  # let contacts settle before the first observation
        self._distance_m = self._current_distance()
        return self._observation(), self._info(is_success=False)

    def step(self, action):
        if not self.task.body_ids:  # gym.make's OrderEnforcing says so too, but not for an env built directly
            raise gym.error.ResetNeeded("call reset() before step()")
        action = self._check_action(action)
        grasp = self.starts_grasp(action)
        previous_distance = self._distance_m
        low, high = self.workspace_low_m + self._floor, self.workspace_high_m + self._floor
        self._commanded_tcp = np.clip(self._commanded_tcp + ACTION_DIRECTIONS[action] * self.action_step_m, low, high)
        self.arm.move_tcp(self._commanded_tcp, self.n_substeps)
        self._distance_m = self._current_distance()
        reward = self.task.shaped_reward(self._distance_m, previous_distance)
        terminated = is_success = False
        if grasp:
            is_success = self._scripted_grasp()
            reward = self.task.config.success_reward if is_success else self.task.config.failed_grasp_reward
            terminated = True
            self._distance_m = self._current_distance()
        return self._observation(), float(reward), terminated, False, self._info(is_success)

    def starts_grasp(self, action: int) -> bool:
        """Whether ``action`` would bring the commanded TCP to the grasp height (the step grasps)."""
        floor_z = self._floor[2] + self.workspace_low_m[2]
        return action == DOWN_ACTION and self._commanded_tcp[2] - self.action_step_m <= floor_z + 1e-9

    def render(self) -> np.ndarray | None:
        if self.render_mode == "rgb_array":
            return self.render_camera.render(self.sim.client_id).rgb
        return None

    def close(self) -> None:
        self.sim.close()

    # --- cameras -----------------------------------------------------------------------------
    def render_camera_frame(self, camera: Camera, lighting: Lighting | None = None) -> CameraFrame:
        """Render any camera (e.g. :data:`~kukapick.envs.camera.DETECTOR_CAMERA`) in this env's world."""
        return camera.render(self.sim.client_id, lighting)

    # --- internals ---------------------------------------------------------------------------
    def _scripted_grasp(self) -> bool:
        """Close the fingers, lift ``lift_m``, hold; return whether the target stayed up."""
        self.arm.set_finger_angle(0.0)
        self.sim.step(self.close_substeps)
        if self.arm.pinches(self.task.target_id):
            self.arm.attach(self.task.target_id)
        # Whole action steps, then what is left of lift_m (none with the default 2 cm step and 20 cm lift).
        whole_steps = int(math.floor(self.lift_m / self.action_step_m + 1e-9))
        rest_m = self.lift_m - whole_steps * self.action_step_m
        for step_m in [self.action_step_m] * whole_steps + ([rest_m] if rest_m > 1e-9 else []):
            self._commanded_tcp = self._commanded_tcp + np.array([0.0, 0.0, step_m])
            self.arm.move_tcp(self._commanded_tcp, max(1, int(round(self.n_substeps * step_m / self.action_step_m))))
        self.sim.step(self.hold_substeps)
        return self.task.lifted()

    def _current_distance(self) -> float:
        return float(np.linalg.norm(self.task.target_position() - self.arm.tcp_position()))

    def _check_action(self, action) -> int:
        value = np.asarray(action)
        if value.size != 1 or not np.issubdtype(value.dtype, np.number) or not np.isfinite(value).all():
            raise ValueError(f"action must be one integer in [0, {self.action_space.n}), got {action!r}")
        scalar = value.reshape(()).item()
        if scalar != int(scalar) or not 0 <= int(scalar) < self.action_space.n:
            raise ValueError(f"action must be one integer in [0, {self.action_space.n}), got {action!r}")
        return int(scalar)

    def _observation(self):
        if self.obs_mode == "rgbd":
            frame = self.detector_camera.render(self.sim.client_id)
            depth = np.clip(frame.depth_m, 0.0, self.detector_camera.far_m)[..., None]
            return {"rgb": frame.rgb, "depth": depth.astype(np.float32)}
        tcp = self.arm.tcp_position()
        target = self.task.target_position()
        if self.obs_mode == "seed":
            vector = target - tcp
        else:
            vector = np.concatenate([tcp, [self.arm.fingertip_gap_m()], target, target - tcp])
        # An object knocked off the tray would leave the box: report it at the box's edge (info has the truth).
        return np.clip(vector, self.observation_space.low, self.observation_space.high).astype(np.float32)

    def _info(self, is_success: bool) -> dict[str, Any]:
        return {
            "is_success": bool(is_success),
            "distance_m": self._distance_m,
            "ee_position": self.arm.tcp_position(),
            "target_position": self.task.target_position(),
            "target_class": self.task.target_class,
            "target_scale": self.task.target_scale,
        }


def _check_size(size: tuple[int, int], name: str) -> tuple[int, int]:
    """``size`` as (height, width) pixels, each a positive integer, or a ValueError naming ``name``."""
    values = tuple(size) if isinstance(size, (tuple, list)) else ()
    if len(values) != 2 or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v > 0 for v in values):
        raise ValueError(f"{name} must be (height, width) in pixels, two positive integers, got {size!r}")
    return int(values[0]), int(values[1])


def _check_target(target: str | None, name: str) -> None:
    if target is not None and target not in OBJECT_CLASSES:
        raise ValueError(f"{name} must be one of {OBJECT_CLASSES} or None, got {target!r}")
