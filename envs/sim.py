"""The simulation layer: one PyBullet physics client and the static scene around the robot.

Every :class:`Simulation` owns its own client (``p.connect(p.DIRECT)``), so several environments can
live in one process without sharing bodies, gravity or time. All PyBullet calls in kukapick pass the
client id explicitly instead of going through ``pybullet_utils.bullet_client``, whose per-call
``functools.partial`` costs more than a physics sub-step on this scale of scene.
"""

from __future__ import annotations

import os
import sys
import weakref
from dataclasses import dataclass

import numpy as np
import pybullet as p
import pybullet_data

#: Physics time step (s). PyBullet's default; the robot's gains and sub-step counts are tuned for it.
TIME_STEP_S = 1.0 / 240.0
#: Constraint-solver iterations per sub-step. 10 instead of PyBullet's 50 halves the cost of a
#: sub-step and still holds a grasped object (checked by the oracle pick tests).
SOLVER_ITERATIONS = 10


@dataclass(frozen=True)
class SceneLayout:
    """Where the static furniture stands (world frame, metres), as in pybullet's KukaGymEnv."""

    plane_z_m: float = -1.0
    table_position_m: tuple[float, float, float] = (0.5, 0.0, -0.82)
    tray_position_m: tuple[float, float, float] = (0.64, 0.075, -0.19)
    #: Height of the tray's inner floor: objects rest on it.
    tray_floor_z_m: float = -0.175


class Simulation:
    """A headless (or GUI) PyBullet world holding the plane, the table and the tray.

    Args:
        gui: open PyBullet's OpenGL window instead of the headless ``DIRECT`` server.
        layout: positions of the static furniture.
    """

    def __init__(self, gui: bool = False, layout: SceneLayout = SceneLayout()) -> None:
        if gui and sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            # PyBullet's GUI client calls exit(1) when it finds no X server: no exception, no finally blocks.
            raise RuntimeError("the GUI (render_mode='human') needs a display and DISPLAY is unset;"
                               " render headless with render_mode='rgb_array'")
        self.layout = layout
        self.client_id = p.connect(p.GUI if gui else p.DIRECT)
        if self.client_id < 0:
            raise RuntimeError("could not start a PyBullet client (is another GUI client open?)")
        # An env dropped without close() would keep its server and its meshes (about 50 MB) until exit.
        self._disconnect_when_collected = weakref.finalize(self, _disconnect, self.client_id)
        cid = self.client_id
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
        p.setGravity(0.0, 0.0, -9.81, physicsClientId=cid)
        p.setTimeStep(TIME_STEP_S, physicsClientId=cid)
        # Deterministic pair ordering makes a seeded episode independent of the episodes before it.
        p.setPhysicsEngineParameter(
            numSolverIterations=SOLVER_ITERATIONS, deterministicOverlappingPairs=1, physicsClientId=cid
        )
        if gui:
            p.configureDebugVisualizer(p.COV_ENABLE_GUI, 0, physicsClientId=cid)
        self.plane_id = self.load_urdf("plane.urdf", (0.0, 0.0, layout.plane_z_m), fixed=True)
        self.table_id = self.load_urdf("table/table.urdf", layout.table_position_m, fixed=True)
        self.tray_id = self.load_urdf("tray/traybox.urdf", layout.tray_position_m, fixed=True)

    def __reduce__(self):
        # A copy would share the client, and the finalizer of whichever went first would disconnect it.
        raise TypeError("a Simulation owns a PyBullet client and cannot be copied or pickled; make another")

    def load_urdf(
        self,
        file_name: str,
        position_m: tuple[float, float, float] | np.ndarray,
        orientation_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0),
        fixed: bool = False,
        scale: float = 1.0,
    ) -> int:
        """Load a URDF from ``pybullet_data`` and return its body id."""
        return p.loadURDF(
            file_name,
            basePosition=list(position_m),
            baseOrientation=list(orientation_xyzw),
            useFixedBase=fixed,
            globalScaling=scale,
            physicsClientId=self.client_id,
        )

    def load_sdf(self, file_name: str) -> int:
        """Load an SDF from ``pybullet_data`` and return the id of its first body."""
        return p.loadSDF(file_name, physicsClientId=self.client_id)[0]

    def remove_body(self, body_id: int) -> None:
        p.removeBody(body_id, physicsClientId=self.client_id)

    def step(self, n_substeps: int = 1) -> None:
        """Advance the physics by ``n_substeps`` fixed steps of :data:`TIME_STEP_S` (never real time)."""
        for _ in range(n_substeps):
            p.stepSimulation(physicsClientId=self.client_id)

    def body_pose(self, body_id: int) -> tuple[np.ndarray, np.ndarray]:
        """Position (m) and orientation quaternion (x, y, z, w) of a body's base."""
        position, orientation = p.getBasePositionAndOrientation(body_id, physicsClientId=self.client_id)
        return np.asarray(position), np.asarray(orientation)

    def set_body_pose(
        self, body_id: int, position_m: np.ndarray, orientation_xyzw: np.ndarray | tuple[float, ...]
    ) -> None:
        """Teleport a body and zero its velocity."""
        cid = self.client_id
        p.resetBasePositionAndOrientation(body_id, list(position_m), list(orientation_xyzw), physicsClientId=cid)
        p.resetBaseVelocity(body_id, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], physicsClientId=cid)

    def reset_joints(self, body_id: int) -> None:
        """Every joint of a body at position 0 and at rest."""
        cid = self.client_id
        for joint in range(p.getNumJoints(body_id, physicsClientId=cid)):
            p.resetJointState(body_id, joint, 0.0, 0.0, physicsClientId=cid)

    def close(self) -> None:
        """Disconnect the client; safe to call twice (also done when the simulation is garbage-collected)."""
        self._disconnect_when_collected()
        self.client_id = -1


def _disconnect(client_id: int) -> None:
    try:
        p.disconnect(physicsClientId=client_id)
    except p.error:  # the server is already gone (at interpreter exit, say)
        pass
