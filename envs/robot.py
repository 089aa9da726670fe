"""The robot layer: the Kuka iiwa with its two-finger gripper, moved in Cartesian space by IK.

The gripper always points straight down (Euler ``[0, -pi, 0]``, as in the seed design). Positions
are those of the *tool centre point* (TCP): the point between the fingertip pads (``ArmConfig.tcp_in_flange_m``
from the last arm link), so that "the gripper is at the duck" means what it says.

Motion scheme (the seed's "IK step of 0.001 m", kept cheap): an action moves the commanded TCP target
``action_step_m`` along one axis. IK is solved once, for the end of that move, and the joint targets
handed to the motors advance linearly in joint space over ``n_substeps`` physics sub-steps, i.e. the
target advances ``ik_step_m = action_step_m / n_substeps`` per sub-step. Over a 2 cm move the Jacobian
barely changes, so this is what solving IK at every increment would give to first order, at one IK
call per action instead of twenty; ``benchmarks/ik_step_error.py`` measures the tracking error
against the step size. The one solve runs with PyBullet's default iterations and is not converged:
along a straight run the TCP falls behind, by 23 mm after twelve "forward" actions
(``benchmarks/tcp_tracking.py``). It is kept because the shipped DQN learnt these dynamics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

from kukapick.envs.sim import Simulation

ARM_JOINTS = tuple(range(7))
GRIPPER_YAW_JOINT = 7
LEFT_FINGER_JOINT, RIGHT_FINGER_JOINT = 8, 11
LEFT_TIP_JOINT, RIGHT_TIP_JOINT = 10, 13
ARM_LINK = 6  # lbr_iiwa_link_7, the flange the gripper hangs from
#: Every motor we drive, in the order of :meth:`KukaArm._apply_motor_targets`' targets.
MOTOR_JOINTS = (*ARM_JOINTS, GRIPPER_YAW_JOINT, LEFT_FINGER_JOINT, RIGHT_FINGER_JOINT, LEFT_TIP_JOINT, RIGHT_TIP_JOINT)
#: Joint angles of pybullet's Kuka example: where every IK solve of :meth:`KukaArm.reset_to` starts.
REST_POSE = (0.006418, 0.413184, -0.011401, -1.589317, 0.005379, 1.137684, -0.006539,
             0.000048, -0.299912, 0.0, -0.000043, 0.299960, 0.0, -0.000200)  # fmt: skip


@dataclass(frozen=True)
class ArmConfig:
    """Tunable constants of the arm (metres, radians, newtons)."""

    base_position_m: tuple[float, float, float] = (-0.1, 0.0, 0.07)
    #: TCP in the flange frame: the middle of the fingertip pads, 0.245 m out along the gripper axis
    #: and, in this model, 0.0217 m off it sideways (measured from the fingertip links' bounding boxes).
    tcp_in_flange_m: tuple[float, float, float] = (0.0, 0.0217, 0.245)
    arm_force_n: float = 200.0
    #: Position gain of PyBullet's joint motors. Its default, 0.1, trails a moving target by about nine
    #: sub-steps (9 mm at the default IK step); 0.6 trails the joint targets by under 1 mm of TCP travel
    #: and still holds still at rest.
    position_gain: float = 0.6
    #: Finger joint angle when open (rad); 0 is closed. The fingertips are then about 0.12 m apart.
    finger_open_rad: float = 0.3
    finger_force_n: float = 10.0
    fingertip_force_n: float = 2.0
    #: Coulomb friction of the finger links; PyBullet's default 0.5 lets a squeezed ball slip out sideways.
    finger_friction: float = 1.0


class KukaArm:
    """Kuka iiwa + gripper (``kuka_iiwa/kuka_with_gripper2.sdf``) in a :class:`Simulation`."""

    def __init__(self, sim: Simulation, config: ArmConfig = ArmConfig()) -> None:
        self.sim = sim
        self.config = config
        cid = sim.client_id
        self.body_id = sim.load_sdf("kuka_iiwa/kuka_with_gripper2.sdf")
        p.resetBasePositionAndOrientation(self.body_id, config.base_position_m, (0, 0, 0, 1), physicsClientId=cid)
        for link in (LEFT_FINGER_JOINT, LEFT_TIP_JOINT, RIGHT_FINGER_JOINT, RIGHT_TIP_JOINT):
            p.changeDynamics(self.body_id, link, lateralFriction=config.finger_friction, physicsClientId=cid)
        self.down_orientation = p.getQuaternionFromEuler((0.0, -math.pi, 0.0))
        down_rotation = np.array(p.getMatrixFromQuaternion(self.down_orientation)).reshape(3, 3)
        self._tcp_from_flange_down_m = down_rotation @ np.array(config.tcp_in_flange_m)
        limits = [p.getJointInfo(self.body_id, j, physicsClientId=cid)[8:10] for j in ARM_JOINTS]
        self.joint_lower_rad = np.array([low for low, _ in limits])
        self.joint_upper_rad = np.array([high for _, high in limits])
        self.commanded_joints_rad = np.array(REST_POSE[:7])
        self.finger_rad = config.finger_open_rad
        self._grasp_constraint: int | None = None
        self._motor_forces = [config.arm_force_n] * 8 + [config.finger_force_n] * 2 + [config.fingertip_force_n] * 2
        self._motor_gains = [config.position_gain] * len(MOTOR_JOINTS)

    # --- state -------------------------------------------------------------------------------
    def joint_positions(self) -> np.ndarray:
        """Arm joint angles (rad), shape (7,)."""
        states = p.getJointStates(self.body_id, ARM_JOINTS, physicsClientId=self.sim.client_id)
        return np.array([s[0] for s in states])

    def tcp_position(self) -> np.ndarray:
        """World position (m) of the tool centre point between the fingertips."""
        state = p.getLinkState(self.body_id, ARM_LINK, computeForwardKinematics=True,
                               physicsClientId=self.sim.client_id)
        rotation = np.array(p.getMatrixFromQuaternion(state[5])).reshape(3, 3)
        return np.asarray(state[4]) + rotation @ np.array(self.config.tcp_in_flange_m)

    def fingertip_gap_m(self) -> float:
        """Distance (m) between the two fingertip links: the gripper opening."""
        cid = self.sim.client_id
        left = p.getLinkState(self.body_id, LEFT_TIP_JOINT, physicsClientId=cid)[4]
        right = p.getLinkState(self.body_id, RIGHT_TIP_JOINT, physicsClientId=cid)[4]
        return float(math.dist(left, right))

    def pinches(self, body_id: int) -> bool:
        """Whether both fingers (finger or fingertip link on each side) touch ``body_id``."""
        cid = self.sim.client_id
        links = {c[3] for c in p.getContactPoints(self.body_id, body_id, physicsClientId=cid)}
        return bool(links & {LEFT_FINGER_JOINT, LEFT_TIP_JOINT}) and bool(links & {RIGHT_FINGER_JOINT, RIGHT_TIP_JOINT})

    def attach(self, body_id: int) -> None:
        """Hold ``body_id`` rigidly where it is relative to the flange (see :meth:`release`).

        The gripper of ``kuka_with_gripper2.sdf`` closes and pinches convincingly, but its friction
        cannot carry a smooth ball against gravity at 10 solver iterations; a pinch is therefore
        turned into a fixed constraint, as grasping benchmarks with simulated grippers commonly do.
        """
        cid = self.sim.client_id
        flange = p.getLinkState(self.body_id, ARM_LINK, physicsClientId=cid)
        body_position, body_orientation = p.getBasePositionAndOrientation(body_id, physicsClientId=cid)
        inverse = p.invertTransform(flange[4], flange[5])
        local_position, local_orientation = p.multiplyTransforms(*inverse, body_position, body_orientation)
        self._grasp_constraint = p.createConstraint(
            self.body_id, ARM_LINK, body_id, -1, p.JOINT_FIXED, (0, 0, 0),
            parentFramePosition=local_position, childFramePosition=(0, 0, 0),
            parentFrameOrientation=local_orientation, physicsClientId=cid,
        )

    def release(self) -> None:
        """Drop whatever :meth:`attach` holds."""
        if self._grasp_constraint is not None:
            p.removeConstraint(self._grasp_constraint, physicsClientId=self.sim.client_id)
            self._grasp_constraint = None

    # --- kinematics --------------------------------------------------------------------------
    def solve_ik(self, tcp_target_m: np.ndarray) -> np.ndarray:
        """Arm joint angles (rad, shape (7,)) that put the TCP at ``tcp_target_m``, gripper down."""
        flange_target = np.asarray(tcp_target_m, dtype=float) - self._tcp_from_flange_down_m
        # Plain damped least squares: PyBullet's null-space variant (rest poses) misses by centimetres.
        solution = p.calculateInverseKinematics(
            self.body_id, ARM_LINK, flange_target.tolist(), self.down_orientation,
            physicsClientId=self.sim.client_id,
        )
        return np.clip(np.array(solution[:7]), self.joint_lower_rad, self.joint_upper_rad)

    def reset_to(self, tcp_position_m: np.ndarray, ik_iterations: int = 4) -> None:
        """Teleport the arm (no physics) to the gripper-down pose with its TCP at ``tcp_position_m``.

        IK starts from the rest pose every time, so the result depends only on the target.
        """
        self.release()
        self._set_joints(np.array(REST_POSE[:7]))
        for _ in range(ik_iterations):  # PyBullet's IK refines from the current pose: iterate
            self._set_joints(self.solve_ik(tcp_position_m))
        self.set_gripper_pose(self.config.finger_open_rad)
        self._apply_motor_targets(self.commanded_joints_rad)

    def teleport_tcp_pose(self, tcp_position_m: np.ndarray, orientation_xyzw: tuple[float, ...],
                          ik_iterations: int = 10) -> None:
        """Teleport (no physics) to the pose with the TCP at ``tcp_position_m`` and the flange at
        ``orientation_xyzw`` (any heading, unlike :meth:`reset_to`'s gripper-down pose).

        IK refines from the current joints, so a sequence of nearby targets gives a smooth motion.
        The pose reached may miss an unreachable target: read it back with :meth:`tcp_position`.
        """
        rotation = np.array(p.getMatrixFromQuaternion(orientation_xyzw)).reshape(3, 3)
        flange_target = np.asarray(tcp_position_m, dtype=float) - rotation @ np.array(self.config.tcp_in_flange_m)
        for _ in range(ik_iterations):
            # The null-space variant keeps the joints inside their limits, which a pose pointing the
            # gripper up or back towards the base needs; rest poses pull it towards the usual elbow-up shape.
            solution = p.calculateInverseKinematics(
                self.body_id, ARM_LINK, flange_target.tolist(), orientation_xyzw,
                lowerLimits=self.joint_lower_rad.tolist(), upperLimits=self.joint_upper_rad.tolist(),
                jointRanges=(self.joint_upper_rad - self.joint_lower_rad).tolist(), restPoses=list(REST_POSE[:7]),
                maxNumIterations=100, residualThreshold=1e-5, physicsClientId=self.sim.client_id,
            )
            self._set_joints(np.clip(np.array(solution[:7]), self.joint_lower_rad, self.joint_upper_rad))

    def teleport_joints(self, joints_rad: np.ndarray) -> None:
        """Set the arm joints (rad, shape (7,)) directly, no physics."""
        self._set_joints(np.asarray(joints_rad, dtype=float))

    def approach_axis(self) -> np.ndarray:
        """Unit vector (world) along which the gripper points: from the flange towards the fingertips."""
        state = p.getLinkState(self.body_id, ARM_LINK, computeForwardKinematics=True,
                               physicsClientId=self.sim.client_id)
        return np.array(p.getMatrixFromQuaternion(state[5])).reshape(3, 3)[:, 2]

    def set_gripper_pose(self, finger_rad: float) -> None:
        """Teleport the fingers to ``finger_rad`` (0 closed, ``finger_open_rad`` open); no physics."""
        self.finger_rad = finger_rad
        for joint, angle in self._gripper_targets().items():
            p.resetJointState(self.body_id, joint, angle, 0.0, physicsClientId=self.sim.client_id)

    def _set_joints(self, joints_rad: np.ndarray) -> None:
        cid = self.sim.client_id
        for joint, angle in zip(ARM_JOINTS, joints_rad):
            p.resetJointState(self.body_id, joint, float(angle), 0.0, physicsClientId=cid)
        self.commanded_joints_rad = np.array(joints_rad, dtype=float)

    # --- motion ------------------------------------------------------------------------------
    def move_tcp(self, tcp_target_m: np.ndarray, n_substeps: int) -> None:
        """Drive the TCP to ``tcp_target_m`` over ``n_substeps`` physics sub-steps (see module doc)."""
        start = self.commanded_joints_rad
        goal = self.solve_ik(tcp_target_m)
        for k in range(1, n_substeps + 1):
            self._apply_motor_targets(start + (goal - start) * (k / n_substeps))
            self.sim.step()
        self.commanded_joints_rad = goal

    def set_finger_angle(self, finger_rad: float) -> None:
        """Command the finger joints (0 = closed, ``finger_open_rad`` = open); no physics step."""
        self.finger_rad = finger_rad
        self._apply_motor_targets(self.commanded_joints_rad)

    def _gripper_targets(self) -> dict[int, float]:
        """Joint -> angle (rad) for the gripper: yaw held at 0, fingers mirrored, tips straight."""
        return {GRIPPER_YAW_JOINT: 0.0, LEFT_FINGER_JOINT: -self.finger_rad,
                RIGHT_FINGER_JOINT: self.finger_rad, LEFT_TIP_JOINT: 0.0, RIGHT_TIP_JOINT: 0.0}

    def _apply_motor_targets(self, arm_joints_rad: np.ndarray) -> None:
        p.setJointMotorControlArray(
            self.body_id, MOTOR_JOINTS, p.POSITION_CONTROL,
            targetPositions=[*arm_joints_rad, *self._gripper_targets().values()],
            forces=self._motor_forces, positionGains=self._motor_gains, physicsClientId=self.sim.client_id,
        )
