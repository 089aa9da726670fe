"""SA-Net's data: episodes of the arm seen by the 45-degree observer camera, with labels from the simulator.

Two drivers move the arm (``kukapick sanet dataset``):

- *random*: each episode draws a gripper heading (one of the six, tilted up to ``heading_jitter_deg``
  in pitch and yaw, any roll) and a reachable start, then holds random actions for ``segment_steps``
  frames each. The arm is posed kinematically (IK, joints set directly, no physics): SA-Net watches
  the arm, it does not need contacts, and every heading, Up and South included, can be posed.
- *dqn*: the trained DQN reacher drives the real environment (physics, gripper down) until it would
  grasp, so the data also holds the motion SA-Net will observe in the pick task.

A random episode keeps one gripper pose (heading, tilt, roll, finger opening) throughout, so the
number of episodes, not of frames, is how many poses the data shows: at the same number of samples
(the same training time), 2400 episodes of 12 frames beat 600 of 40 on X, Y, Z and theta by 1.9-8.8
points over 5 folds each, the action level (the ablation tables of ``docs/RESULTS.md``; the 600-episode run
predates the vote branch's heading context, so the networks differ too).

A frame's action label is what the arm *visibly did* since the previous frame: the commanded action
when the TCP moved at least half a step along its axis, ``stop`` (0) when it stayed within 5 mm, and
-1 (unusable) otherwise, e.g. an unreachable target or the workspace edge.

Each episode is one compressed NPZ shard (:data:`SHARD_FIELDS`), written atomically; an interrupted
run resumes where it stopped. ``dataset.json`` says how the folder was recorded and, once complete, how
many episodes it holds: :func:`list_shards` takes those, and refuses a recording that did not finish.
Conditions for the robustness sets: ``distractor`` (a look-alike WSG-50
gripper lying on the table or in the tray), ``occlusion`` (a cardboard-coloured patch over about half of the gripper,
painted into the image in front of it) and ``dim`` (ambient and diffuse light halved).
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing
import re
import zipfile
import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path

import numpy as np
import pybullet as p
from tqdm import tqdm

from kukapick.io import read_json, save_atomic, settings_changes, write_json_atomic
from kukapick.envs.camera import Camera, Lighting
from kukapick.envs.kuka_pick_env import ACTION_DIRECTIONS, KukaPickEnv
from kukapick.envs.robot import GRIPPER_YAW_JOINT, RIGHT_TIP_JOINT
from kukapick.envs.sim import Simulation
from kukapick.sanet.labels import GRID, HEADING_DIRECTIONS, NUM_CLASSES, heading_label
from kukapick.sanet.settings import CONDITIONS, DISTRACTOR_PLACEMENT, GAP_RANGE

#: The observer's 45-degree view (yaw 45, pitch -45, as the env's ``OBSERVER_CAMERA``), aimed at the
#: SA-Net's workspace grid, so that all of it is in view; the gripper's box spans about 40 x 50 px of its
#: 320 x 240 frame, where a pixel spans 5.5 mm at the workspace's centre. ``kukapick sanet dataset
#: --image-size`` renders the same view at another size (at 480 x 360 a pixel spans 3.7 mm).
SANET_CAMERA = Camera(target_m=(0.45, 0.0, 0.18), distance_m=1.6, yaw_deg=45.0, pitch_deg=-45.0,
                      width=320, height=240)
NORMAL_LIGHT = Lighting()
DIM_LIGHT = Lighting(ambient=NORMAL_LIGHT.ambient / 2, diffuse=NORMAL_LIGHT.diffuse / 2,
                     specular=NORMAL_LIGHT.specular / 2)
GRIPPER_LINKS = tuple(range(GRIPPER_YAW_JOINT, RIGHT_TIP_JOINT + 1))
#: Arrays in every shard: name -> (dtype, shape after the frame axis T; H, W are the frame's size).
SHARD_FIELDS = {
    "rgb": (np.uint8, ("H", "W", 3)),
    "depth_mm": (np.uint16, ("H", "W")),
    "gripper_mask": (np.bool_, ("H", "W")),
    "gripper_box_xyxy": (np.float32, (4,)),
    "tcp_m": (np.float32, (3,)),
    "approach_axis": (np.float32, (3,)),
    "relative_xyz_m": (np.float32, (3,)),
    "action": (np.int8, ()),
    "cell_xyz": (np.int8, (3,)),
    "theta": (np.int8, ()),
}
#: The per-frame labels and targets: all that indexing samples and counting labels needs.
LABEL_FIELDS = ("action", "cell_xyz", "theta", "relative_xyz_m", "approach_axis", "tcp_m")
OCCLUDER_RGB = (176, 136, 92)
#: Episode ``index`` of a dataset recorded with ``--seed s`` is driven and rendered from seed
#: ``s * EPISODE_SEED_STRIDE + index`` (:func:`episode_seed`): sets of other seeds hold other episodes while
#: they hold fewer episodes than this.
EPISODE_SEED_STRIDE = 100_003
#: The fewest frames an episode can hold a sample in: frames t-2g, t-g, t with the smallest gap g.
MIN_FRAMES_PER_EPISODE = 2 * GAP_RANGE[0] + 1


@dataclass(frozen=True)
class RecordingConfig:
    """How episodes are driven and rendered (metres, degrees, frames)."""

    frames_per_episode: int = 40
    segment_steps: tuple[int, int] = (8, 20)
    heading_jitter_deg: float = 25.0
    dqn_fraction: float = 0.2
    condition: str = "normal"
    action_step_m: float = 0.02

    def __post_init__(self) -> None:
        if self.condition not in CONDITIONS:
            raise ValueError(f"condition must be one of {CONDITIONS}, got {self.condition!r}")
        if not 0.0 <= self.dqn_fraction <= 1.0:
            raise ValueError(f"dqn_fraction must be in [0, 1], got {self.dqn_fraction}")
        if self.frames_per_episode < MIN_FRAMES_PER_EPISODE:
            raise ValueError(f"frames_per_episode (--frames) must be at least {MIN_FRAMES_PER_EPISODE}, the frames "
                             f"t-{2 * GAP_RANGE[0]}, t-{GAP_RANGE[0]}, t of a sample with the smallest gap; got "
                             f"{self.frames_per_episode}")


class SANetDataError(ValueError):
    """A shard or dataset folder that cannot be read; the message names the file."""


def orientation_for(direction: np.ndarray, roll_rad: float) -> tuple[float, float, float, float]:
    """Flange quaternion (x, y, z, w) whose z axis (the gripper's approach axis) is ``direction``,
    rolled by ``roll_rad`` about it."""
    direction = np.asarray(direction, dtype=float) / np.linalg.norm(direction)
    z_axis = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z_axis, direction)
    sin, cos = np.linalg.norm(axis), float(z_axis @ direction)
    if sin < 1e-9:
        swing = (0.0, 0.0, 0.0, 1.0) if cos > 0 else (1.0, 0.0, 0.0, 0.0)
    else:
        swing = p.getQuaternionFromAxisAngle((axis / sin).tolist(), math.atan2(sin, cos))
    twist = p.getQuaternionFromAxisAngle((0.0, 0.0, 1.0), roll_rad)
    return tuple(p.multiplyTransforms((0, 0, 0), swing, (0, 0, 0), twist)[1])


def jittered_direction(heading: int, jitter_deg: float, rng: np.random.Generator) -> np.ndarray:
    """A heading's axis tilted by up to ``jitter_deg`` about each of the two axes across it."""
    base = HEADING_DIRECTIONS[heading]
    across = np.eye(3)[np.abs(base) < 0.5]
    tilt = np.tan(np.radians(rng.uniform(-jitter_deg, jitter_deg, size=2)))
    direction = base + tilt @ across
    return direction / np.linalg.norm(direction)


def visible_action(commanded: int, displacement_m: np.ndarray, step_m: float) -> int:
    """The action label of a frame (see the module doc): ``commanded``, 0 (stop) or -1 (unusable)."""
    if np.linalg.norm(displacement_m) < 0.005:
        return 0
    if commanded == 0:
        return -1
    along = float(displacement_m @ ACTION_DIRECTIONS[commanded])
    across = np.linalg.norm(displacement_m - along * ACTION_DIRECTIONS[commanded])
    return commanded if along >= step_m / 2 and across < step_m / 2 else -1


def dqn_action(policy, observation: np.ndarray, rng: np.random.Generator) -> int:
    """The DQN driver's action: the policy's greedy one, except that a tenth of the steps explore as the
    policy's epsilon-greedy would (a random action with its ``exploration_rate``), drawn from the
    episode's ``rng`` so that the episode is reproducible from its seed (SB3's own exploration draws
    from the global NumPy state)."""
    if rng.random() <= 0.1 and rng.random() < policy.exploration_rate:
        return int(rng.integers(len(ACTION_DIRECTIONS)))
    return int(policy.predict(observation, deterministic=True)[0])


def gripper_box_xyxy(env: KukaPickEnv, camera: Camera) -> np.ndarray:
    """Phase I's documented fallback detector: the known gripper links' bounding boxes projected
    into the image (x1, y1, x2, y2 in pixels, clipped to the frame). Occlusion does not shrink it."""
    cid, body = env.sim.client_id, env.arm.body_id
    corners = []
    for link in GRIPPER_LINKS:
        low, high = p.getAABB(body, link, physicsClientId=cid)
        corners += [(x, y, z) for x in (low[0], high[0]) for y in (low[1], high[1]) for z in (low[2], high[2])]
    pixels = np.array([camera.project(np.array(corner)) for corner in corners])
    x1, y1 = np.clip(pixels.min(axis=0), 0, [camera.width, camera.height])
    x2, y2 = np.clip(pixels.max(axis=0), 0, [camera.width, camera.height])
    return np.array([x1, y1, x2, y2], dtype=np.float32)


def load_dqn_driver(config: RecordingConfig, dqn_model_path: Path | None):
    """The DQN policy that drives ``config.dqn_fraction`` of the episodes (None when it is 0); a clear
    error for a missing model or one that does not act on the env's ``state`` observation."""
    if config.dqn_fraction == 0:
        return None
    if dqn_model_path is None:
        raise ValueError("dqn_fraction > 0 needs a DQN model (--dqn PATH), or set --dqn-fraction 0")
    from kukapick.agents.evaluate import load_policy

    policy, obs_mode = load_policy(Path(dqn_model_path))
    if obs_mode != "state":
        raise ValueError(f"{dqn_model_path}: SA-Net's DQN driver needs a 'state' policy, not {obs_mode!r}")
    return policy


class EpisodeRecorder:
    """Records SA-Net episodes in one :class:`KukaPickEnv` (its own PyBullet client)."""

    def __init__(self, config: RecordingConfig, dqn_model_path: Path | None = None,
                 camera: Camera = SANET_CAMERA) -> None:
        self.config = config
        self.camera = camera
        self._policy = load_dqn_driver(config, dqn_model_path)  # first: a bad model leaves no client open
        self.env = KukaPickEnv(obs_mode="state")
        self.lighting = DIM_LIGHT if config.condition == "dim" else NORMAL_LIGHT
        self._distractor_id: int | None = None
        self._distractor_shapes: VisualShapeProxies | None = None

    def close(self) -> None:
        self.env.close()

    def record(self, seed: int) -> dict[str, np.ndarray]:
        """One episode's arrays (:data:`SHARD_FIELDS`), reproducible from ``seed``."""
        rng = np.random.default_rng(seed)
        if self._distractor_id is not None:
            # Out of the scene while the reset settles the duck and the ball: where the last episode left it, it
            # could push them, and the episode would depend on the one before.
            self.env.sim.set_body_pose(self._distractor_id, VisualShapeProxies.PARKED_M, (0.0, 0.0, 0.0, 1.0))
        observation, _ = self.env.reset(seed=seed)
        self._place_distractor(rng)
        occluder_side = int(rng.integers(4))
        if rng.random() < self.config.dqn_fraction:
            poses = self._dqn_motion(observation, rng)
        else:
            poses = self._random_motion(rng)
        frames: list[dict[str, np.ndarray]] = []
        previous_tcp = None
        for commanded in poses:  # each yield leaves the arm in the frame's pose
            tcp = self.env.arm.tcp_position()
            action = -1 if previous_tcp is None else visible_action(commanded, tcp - previous_tcp,
                                                                     self.config.action_step_m)
            previous_tcp = tcp
            frames.append(self._frame(tcp, action, occluder_side))
        return {name: np.stack([frame[name] for frame in frames]).astype(dtype)
                for name, (dtype, _) in SHARD_FIELDS.items()}

    # --- drivers: generators that pose the arm, then yield the commanded action ------------
    def _random_motion(self, rng: np.random.Generator):
        arm, config = self.env.arm, self.config
        heading = int(rng.integers(len(HEADING_DIRECTIONS)))
        low, high = np.array(GRID.low_m) + 0.02, np.array(GRID.high_m) - 0.02
        for attempt in range(100):  # a reachable start (South, back at the base, is the hardest heading)
            if attempt == 99:
                heading = len(HEADING_DIRECTIONS) - 1  # down: reachable all over the grid
            orientation = orientation_for(jittered_direction(heading, config.heading_jitter_deg, rng),
                                          rng.uniform(0, 2 * math.pi))
            target = rng.uniform(low, high)
            arm.reset_to(self.env.home_tcp_m + (0.0, 0.0, self.env.sim.layout.tray_floor_z_m))
            arm.teleport_tcp_pose(target, orientation, ik_iterations=20)
            if np.linalg.norm(arm.tcp_position() - target) < 0.005:
                break
        arm.set_gripper_pose(rng.uniform(0.0, arm.config.finger_open_rad))
        yield -1
        action, remaining = 0, 0
        for _ in range(config.frames_per_episode - 1):
            if remaining == 0:
                action = int(rng.integers(len(ACTION_DIRECTIONS)))
                remaining = int(rng.integers(config.segment_steps[0], config.segment_steps[1] + 1))
            next_target = target + ACTION_DIRECTIONS[action] * config.action_step_m
            joints = arm.joint_positions()
            if GRID.contains(next_target):
                arm.teleport_tcp_pose(next_target, orientation)
            if GRID.contains(next_target) and np.linalg.norm(arm.tcp_position() - next_target) < 0.008:
                target = next_target
                remaining -= 1
            else:  # the grid's edge or out of reach for this heading: stay (labelled stop), draw anew
                arm.teleport_joints(joints)
                remaining = 0
            yield action

    def _dqn_motion(self, observation: np.ndarray, rng: np.random.Generator):
        env = self.env
        yield -1
        for _ in range(self.config.frames_per_episode - 1):
            action = dqn_action(self._policy, observation, rng)
            if env.starts_grasp(action):
                return  # SA-Net records the reach, not the scripted grasp: the episode ends here
            observation, *_ = env.step(action)
            yield action

    # --- rendering -------------------------------------------------------------------------
    def _frame(self, tcp: np.ndarray, action: int, occluder_side: int) -> dict[str, np.ndarray]:
        frame = self.camera.render(self.env.sim.client_id, self.lighting, link_segmentation=True)
        body = frame.segmentation & ((1 << 24) - 1)
        link = (frame.segmentation >> 24) - 1
        gripper_mask = (body == self.env.arm.body_id) & np.isin(link, GRIPPER_LINKS) & (frame.segmentation >= 0)
        box = gripper_box_xyxy(self.env, self.camera)
        rgb, depth_m = frame.rgb.copy(), np.clip(frame.depth_m, 0.0, 65.0)
        if self.config.condition == "occlusion":
            occlude_gripper(rgb, depth_m, gripper_mask, box, occluder_side)
        cell = GRID.cell(tcp)
        axis = self.env.arm.approach_axis()
        return {
            "rgb": rgb, "depth_mm": np.round(depth_m * 1000).astype(np.uint16), "gripper_mask": gripper_mask,
            "gripper_box_xyxy": box, "tcp_m": tcp, "approach_axis": axis,
            "relative_xyz_m": tcp - self.camera.eye_m, "action": np.int8(action),
            "cell_xyz": np.array(cell), "theta": np.int8(heading_label(axis)),
        }

    def _place_distractor(self, rng: np.random.Generator) -> None:
        """The look-alike: a loose WSG-50 gripper (the arm's own gripper model) lying on the table or in the
        tray (:data:`kukapick.sanet.settings.DISTRACTOR_PLACEMENT`) at a random place and orientation: lowered
        until what the camera sees of it touches them (:func:`rest_height_m`; the model's only collision shapes
        are its fingers, so its visual shapes are measured through :class:`VisualShapeProxies`), clear of the
        duck and the ball (a pose that would overlap them is drawn again). Static (massless): it stays where it
        lies in the episodes the DQN drives, which step the physics, as in the others."""
        if self.config.condition != "distractor":
            return
        sim, cid = self.env.sim, self.env.sim.client_id
        if self._distractor_id is None:
            self._distractor_id = sim.load_sdf("gripper/wsg50_one_motor_gripper_new_free_base.sdf")
            for link in range(-1, p.getNumJoints(self._distractor_id, physicsClientId=cid)):
                p.changeDynamics(self._distractor_id, link, mass=0.0, physicsClientId=cid)
            self._distractor_shapes = VisualShapeProxies(sim, self._distractor_id)
        # Its fingers at rest first (the last episode's physics may have moved them), so that the episode's
        # frames depend on its seed alone.
        sim.reset_joints(self._distractor_id)
        shapes = self._distractor_shapes
        try:
            for _ in range(DISTRACTOR_PLACEMENT_TRIES):
                xy = np.array([rng.uniform(0.45, 0.8), rng.uniform(-0.25, 0.35)])
                orientation = np.array(p.getQuaternionFromEuler(tuple(rng.uniform(-math.pi, math.pi, size=3))))

                def place(z_m: float) -> list[int]:
                    sim.set_body_pose(self._distractor_id, np.array([*xy, z_m]), orientation)
                    return shapes.follow()

                z_m = rest_height_m(sim, place, (sim.table_id, sim.tray_id))
                if all(_gap_m(sim, shape, body) >= 0.0 for shape in place(z_m) for body in self.env.task.body_ids.values()):
                    return
        finally:
            shapes.park()


#: Poses drawn for the look-alike before one clear of the duck and the ball is kept (the last, failing that).
DISTRACTOR_PLACEMENT_TRIES = 20


class VisualShapeProxies:
    """Invisible static bodies whose collision shapes are another body's visual shapes (meshes as their
    convex hulls, which they fit or slightly exceed): where a model's collision shapes leave out what the
    camera sees of it, distances to its visual shapes come from these. :meth:`follow` puts them where the
    body's visual shapes are now; :meth:`park` puts them out of the scene, where they touch nothing."""

    PARKED_M = np.array([0.0, 0.0, 50.0])

    def __init__(self, sim: Simulation, body: int) -> None:
        self.sim, self.body, self.shapes = sim, body, []
        cid = sim.client_id
        for shape in p.getVisualShapeData(body, physicsClientId=cid):
            link, geometry, dimensions, mesh, local_position, local_orientation = shape[1:7]
            if geometry == p.GEOM_MESH:
                collision = p.createCollisionShape(p.GEOM_MESH, fileName=mesh.decode(), meshScale=dimensions,
                                                   physicsClientId=cid)
            elif geometry == p.GEOM_BOX:
                collision = p.createCollisionShape(p.GEOM_BOX, halfExtents=np.array(dimensions) / 2, physicsClientId=cid)
            else:
                raise ValueError(f"body {body} link {link}: visual geometry type {geometry} has no proxy here")
            proxy = p.createMultiBody(0.0, collision, -1, list(self.PARKED_M), physicsClientId=cid)
            self.shapes.append((link, proxy, local_position, local_orientation))

    def follow(self) -> list[int]:
        """The proxies at the body's visual shapes as it stands; returns them and the body itself (whose own
        collision shapes count too)."""
        cid = self.sim.client_id
        for link, proxy, local_position, local_orientation in self.shapes:
            if link == -1:
                position, orientation = self.sim.body_pose(self.body)
            else:
                position, orientation = p.getLinkState(self.body, link, computeForwardKinematics=True,
                                                       physicsClientId=cid)[4:6]
            world_position, world_orientation = p.multiplyTransforms(position, orientation, local_position,
                                                                     local_orientation)
            self.sim.set_body_pose(proxy, np.array(world_position), np.array(world_orientation))
        return [self.body, *(proxy for _, proxy, _, _ in self.shapes)]

    def park(self) -> None:
        for _, proxy, _, _ in self.shapes:
            self.sim.set_body_pose(proxy, self.PARKED_M, np.array([0.0, 0.0, 0.0, 1.0]))


def _gap_m(sim: Simulation, body_a: int, body_b: int, reach_m: float = 1.0) -> float:
    """The closest distance (m) between two bodies' collision shapes, negative where they overlap; ``reach_m``
    where they lie farther apart than that."""
    points = p.getClosestPoints(body_a, body_b, reach_m, physicsClientId=sim.client_id)
    return min((point[8] for point in points), default=reach_m)


def rest_height_m(sim: Simulation, place: Callable[[float], Sequence[int]], supports: tuple[int, ...],
                  step_m: float = 0.005, tolerance_m: float = 5e-4) -> float:
    """The base height (m) at which a body lowered straight down from well above the tray's rim first touches
    one of ``supports`` (the table and the tray): ``place(z)`` puts it at base height ``z`` and returns the
    bodies whose collision shapes stand for it. Lowered in ``step_m`` steps until it would overlap one, then
    bisected to within ``tolerance_m``. (Bisecting the whole range would not do: lower down, the body may
    fit under the table top.)"""
    def clear(z_m: float) -> bool:
        return all(_gap_m(sim, shape, support) >= 0.0 for shape in place(z_m) for support in supports)

    high_m = sim.layout.tray_floor_z_m + 0.6
    while clear(high_m - step_m):
        high_m -= step_m
        if high_m < sim.layout.plane_z_m:
            raise RuntimeError(f"the body fell through the table and tray at base height {high_m:.3f} m")
    low_m = high_m - step_m
    while high_m - low_m > tolerance_m:
        middle_m = (low_m + high_m) / 2
        low_m, high_m = (low_m, middle_m) if clear(middle_m) else (middle_m, high_m)
    return high_m


def occlude_gripper(rgb: np.ndarray, depth_m: np.ndarray, gripper_mask: np.ndarray, box: np.ndarray, side: int) -> None:
    """Paint a patch over half the gripper's box (``side`` 0-3: left, right, top or bottom half), 5 cm
    in front of the gripper, in place: the ``occlusion`` condition, and training's occlusion augmentation."""
    x1, y1, x2, y2 = np.round(box).astype(int)
    if x2 <= x1 or y2 <= y1:
        return
    xm, ym = (x1 + x2) // 2, (y1 + y2) // 2
    x1, x2, y1, y2 = [(x1, xm, y1, y2), (xm, x2, y1, y2), (x1, x2, y1, ym), (x1, x2, ym, y2)][side]
    region = (slice(max(y1, 0), max(y2, 0)), slice(max(x1, 0), max(x2, 0)))
    if depth_m[region].size == 0:  # a box 1 px wide, or the half outside the frame: nothing to cover
        return
    if gripper_mask[region].any():
        front_m = float(depth_m[region][gripper_mask[region]].min()) - 0.05
    else:
        front_m = float(depth_m[region].min()) - 0.05
    rgb[region] = OCCLUDER_RGB
    depth_m[region] = np.minimum(depth_m[region], front_m)
    gripper_mask[region] = False


# --- shards ----------------------------------------------------------------------------------
def shard_path(root: Path, index: int) -> Path:
    return Path(root) / f"episode_{index:05d}.npz"


def shard_index(path: Path) -> int | None:
    """The episode index a shard's name (:func:`shard_path`) gives, or None for a file not so named."""
    match = re.fullmatch(r"episode_(\d+)\.npz", Path(path).name)
    return int(match[1]) if match else None


def write_shard(path: Path, arrays: dict[str, np.ndarray]) -> None:
    save_atomic(lambda temporary: np.savez_compressed(temporary, **arrays), path)


def load_shard(path: Path, fields: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """Read and check one shard, all of :data:`SHARD_FIELDS` or only ``fields`` (the others are not
    decoded: :data:`LABEL_FIELDS` read in a fraction of the time); :class:`SANetDataError` naming the
    file on anything wrong."""
    path = Path(path)
    names = list(SHARD_FIELDS) if fields is None else list(fields)
    unknown = sorted(set(names) - set(SHARD_FIELDS))
    if unknown:
        raise ValueError(f"fields must be among {sorted(SHARD_FIELDS)}, got {unknown}")
    if not path.is_file():
        raise SANetDataError(f"{path}: shard not found")
    if not zipfile.is_zipfile(path):  # np.load would return a .npy's array, or try a text file as a pickle
        raise SANetDataError(f"{path}: truncated or not an NPZ shard (no zip archive)")
    try:
        with np.load(path, allow_pickle=False) as archive:
            missing = sorted(set(SHARD_FIELDS) - set(archive.files))
            arrays = {name: archive[name] for name in names if name in archive.files}
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError) as error:
        raise SANetDataError(f"{path}: truncated or not an NPZ shard ({error})") from None
    if missing:
        raise SANetDataError(f"{path}: missing array(s) {missing}")
    counted = "action" if "action" in arrays else next(iter(arrays))  # its length is the shard's frame count
    if arrays[counted].ndim == 0:
        raise SANetDataError(f"{path}: array {counted!r} is a scalar, expected one entry per frame")
    frames = len(arrays[counted])
    height, width = arrays["rgb"].shape[1:3] if "rgb" in arrays and arrays["rgb"].ndim == 4 else (None, None)
    sizes = {"H": height, "W": width}
    for name, array in arrays.items():
        dtype, shape = SHARD_FIELDS[name]
        expected = (frames, *[sizes.get(dim, dim) for dim in shape])
        matches = len(array.shape) == len(expected) and all(want is None or got == want
                                                            for got, want in zip(array.shape, expected))
        if not matches or array.dtype != dtype:
            raise SANetDataError(f"{path}: array {name!r} is {array.dtype}{array.shape}, "
                                 f"expected {np.dtype(dtype)}{expected}")
    return arrays


def record_dataset(out: Path, episodes: int, seed: int, config: RecordingConfig,
                   dqn_model_path: Path | None = None, camera: Camera = SANET_CAMERA, workers: int = 1) -> dict:
    """Record ``episodes`` shards into ``out`` (resuming: existing valid shards are kept) and write
    ``dataset.json``; returns that manifest. ``workers`` processes record at once, each with its own
    :class:`EpisodeRecorder`; episode ``k``'s seed depends only on ``k``, so the shards are the same
    for any number of workers."""
    if not 1 <= episodes < EPISODE_SEED_STRIDE:  # beyond, its episodes would be the next --seed's
        raise ValueError(f"episodes must be in 1..{EPISODE_SEED_STRIDE - 1}, got {episodes}")
    if seed < 0:  # numpy's generators take no negative seed
        raise ValueError(f"seed must not be negative, got {seed}")
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    # Here, before anything is written: a worker whose recorder fails to start is respawned by the pool
    # without end, and the folder would keep a manifest of settings it never recorded.
    load_dqn_driver(config, dqn_model_path)
    out = Path(out)
    manifest_path = out / "dataset.json"
    # Through JSON and back, so that it compares equal to what an earlier run wrote.
    # The driver's file by its hash: resuming with another --dqn would mix two drivers' episodes.
    dqn_sha256 = None if config.dqn_fraction == 0 else hashlib.sha256(Path(dqn_model_path).read_bytes()).hexdigest()
    settings = json.loads(json.dumps({"seed": seed, "config": asdict(config), "camera": camera_dict(camera),
                                      "dqn_sha256": dqn_sha256,
                                      **({"distractor": DISTRACTOR_PLACEMENT} if config.condition == "distractor" else {})}))
    if manifest_path.exists():
        previous = read_json(manifest_path)
        if changes := settings_changes(previous.get("settings") or {}, settings):
            raise FileExistsError(f"{out} holds a dataset recorded with other settings "
                                  f"({manifest_path}: {'; '.join(changes)}); choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(manifest_path, {"settings": settings, "episodes": 0, "complete": False})
    recorded = [index for index in range(episodes) if shard_path(out, index).exists()]
    valid = {index for index in tqdm(recorded, desc="checking recorded shards", unit="shard", disable=not recorded)
             if _is_valid_shard(shard_path(out, index))}  # an invalid one is from an interrupted write
    todo = [index for index in range(episodes) if index not in valid]
    bar = tqdm(total=episodes, initial=episodes - len(todo), desc=f"sanet dataset ({config.condition})", unit="episode")
    if workers == 1:
        _start_worker(config, dqn_model_path, camera)
        try:
            for index in todo:
                _record_episode(out, seed, index)
                bar.update()
        finally:
            _worker_recorder.close()
    else:
        # spawn, not fork: each worker opens its own PyBullet client from a clean interpreter
        with multiprocessing.get_context("spawn").Pool(workers, _start_worker, (config, dqn_model_path, camera)) as pool:
            for _ in pool.imap_unordered(partial(_record_episode, out, seed), todo):
                bar.update()
    bar.close()
    counts = summarise_shards([shard_path(out, index) for index in range(episodes)])
    manifest = {"settings": settings, "episodes": episodes, "complete": True, **counts}
    write_json_atomic(manifest_path, manifest)
    return manifest


#: This process's recorder: a worker's of :func:`record_dataset`, or the main process's with one worker.
_worker_recorder: EpisodeRecorder | None = None


def _start_worker(config: RecordingConfig, dqn_model_path: Path | None, camera: Camera) -> None:
    global _worker_recorder
    _worker_recorder = EpisodeRecorder(config, dqn_model_path, camera)


def episode_seed(seed: int, index: int) -> int:
    """The seed :meth:`EpisodeRecorder.record` takes for episode ``index`` of a set of ``--seed seed``."""
    return seed * EPISODE_SEED_STRIDE + index


def episode_seeds(root: Path) -> range:
    """The episode seeds (:func:`episode_seed`) of a dataset folder's episodes: two folders share an episode
    (its motion and labels; the light or a patch may differ) where these meet."""
    first = episode_seed(dataset_settings(root)["seed"], 0)
    return range(first, first + len(list_shards(root)))


def _record_episode(out: Path, seed: int, index: int) -> int:
    write_shard(shard_path(out, index), _worker_recorder.record(episode_seed(seed, index)))
    return index


def _is_valid_shard(path: Path) -> bool:
    try:
        load_shard(path)
    except SANetDataError:
        return False
    return True


def summarise_shards(paths: list[Path]) -> dict:
    """Frame and label counts over shards, and how many frames' TCP lies outside :data:`GRID` (their cell
    labels are the nearest edge cell's: the DQN driver can leave the grid, the random one does not)."""
    totals = {"frames": 0, "action": np.zeros(NUM_CLASSES["action"], int), "theta": np.zeros(NUM_CLASSES["theta"], int),
              "outside": 0}
    for path in paths:
        arrays = load_shard(path, LABEL_FIELDS)
        totals["frames"] += len(arrays["action"])
        valid = arrays["action"] >= 0
        totals["action"] += np.bincount(arrays["action"][valid], minlength=NUM_CLASSES["action"])
        totals["theta"] += np.bincount(arrays["theta"], minlength=NUM_CLASSES["theta"])
        tcp = arrays["tcp_m"]
        totals["outside"] += int(np.sum(np.any((tcp < GRID.low_m) | (tcp > GRID.high_m), axis=1)))
    return {"frames": totals["frames"], "frames_per_action": totals["action"].tolist(),
            "frames_per_theta": totals["theta"].tolist(), "frames_outside_grid": totals["outside"]}


def list_shards(root: Path) -> list[Path]:
    """The shards its ``dataset.json`` lists of a dataset folder, in index order (not every
    ``episode_*.npz`` there: a folder re-recorded with fewer ``--episodes`` keeps the others);
    :class:`SANetDataError` if there is no manifest, the recording did not finish or a shard is gone."""
    manifest_path = Path(root) / "dataset.json"
    if not manifest_path.exists():
        raise SANetDataError(f"{root}: no dataset.json (make the folder with `kukapick sanet dataset`)")
    manifest = read_json(manifest_path)
    manifest = manifest if isinstance(manifest, dict) else {}
    episodes = manifest.get("episodes")
    if not manifest.get("complete") or not isinstance(episodes, int) or episodes < 1:
        raise SANetDataError(f"{manifest_path}: the recording did not finish (complete: {manifest.get('complete')!r}, "
                             f"episodes: {episodes!r}); run its `kukapick sanet dataset` command again to resume it")
    shards = [shard_path(root, index) for index in range(episodes)]
    missing = [path.name for path in shards if not path.exists()]
    if missing:
        raise SANetDataError(f"{root}: {len(missing)} of the {episodes} shards {manifest_path.name} lists are gone "
                             f"(first {missing[0]})")
    return shards


def dataset_settings(root: Path) -> dict:
    """How a dataset folder was recorded (its ``dataset.json``): ``seed``, ``config`` (a
    :class:`RecordingConfig` as a dict) and ``camera``."""
    if not Path(root).is_dir():
        raise SANetDataError(f"{root}: no such dataset folder ({'a file' if Path(root).exists() else 'missing'}); "
                             "give the folder `kukapick sanet dataset --out` wrote")
    manifest_path = Path(root) / "dataset.json"
    hint = "record the folder with `kukapick sanet dataset`"
    try:
        settings = read_json(manifest_path)["settings"]
        missing = sorted({"seed", "config", "camera"} - set(settings))
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise SANetDataError(f"{manifest_path}: no readable recording settings ({error!r}); {hint}") from error
    if missing:
        raise SANetDataError(f"{manifest_path}: no readable recording settings (missing {missing}); {hint}")
    return settings


def dataset_camera(root: Path) -> Camera:
    """The camera a dataset folder was recorded with: phase I back-projects the gripper's box with it."""
    try:
        return camera_from_dict(dataset_settings(root)["camera"])
    except (KeyError, TypeError) as error:
        raise SANetDataError(f"{Path(root) / 'dataset.json'}: no readable camera settings ({error!r})") from error


def camera_from_dict(settings: dict) -> Camera:
    """The inverse of :func:`camera_dict`."""
    return Camera(target_m=tuple(settings["target_m"]), distance_m=settings["distance_m"],
                  yaw_deg=settings["yaw_deg"], pitch_deg=settings["pitch_deg"], width=settings["width"],
                  height=settings["height"], fov_deg=settings["fov_deg"])


def camera_dict(camera: Camera) -> dict:
    return {"target_m": list(camera.target_m), "distance_m": camera.distance_m, "yaw_deg": camera.yaw_deg,
            "pitch_deg": camera.pitch_deg, "width": camera.width, "height": camera.height,
            "fov_deg": camera.fov_deg}
