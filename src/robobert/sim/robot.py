"""The Franka Panda of the play table: inverse kinematics to a target TCP pose and a two-finger gripper.

The TCP is the ``panda_grasptarget`` link (between the finger tips, about 1.3 cm above their ends).
Poses are world-frame: position (3,) in metres, orientation as XYZ Euler angles (3,) in radians
(PyBullet's convention, as CALVIN's). The robot faces ``+y``; a TCP pointing straight down with the
fingers opening along ``x`` has Euler angles ``(pi, 0, pi/2)``.
"""

from __future__ import annotations

import numpy as np

ARM_JOINTS = (0, 1, 2, 3, 4, 5, 6)
FINGER_JOINTS = (9, 10)
HAND_LINK = 8
TCP_LINK = 11
LOWER = np.array([-2.9671, -1.8326, -2.9671, -3.1416, -2.9671, -0.0873, -2.9671])
UPPER = np.array([2.9671, 1.8326, 2.9671, 0.0, 2.9671, 3.8223, 2.9671])
ARM_FORCES = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
FINGER_OPEN = 0.04  # per finger, metres
DOWN_EULER = np.array([np.pi, 0.0, np.pi / 2])
NEUTRAL_TCP = np.array([0.0, 0.30, 0.25])
# A joint configuration near which the neutral TCP pose is solved (also the IK null-space rest pose).
REST_JOINTS = np.array([0.0, -0.35, 0.0, -2.4, 0.0, 2.05, 0.785])


class PandaArm:
    """Joint-level control of the Panda body ``uid`` in PyBullet client ``client``."""

    def __init__(self, p, client: int, uid: int, gripper_force: float = 30.0):
        self.p, self.client, self.uid = p, client, uid
        self.gripper_force = gripper_force
        for link in FINGER_JOINTS:
            p.changeDynamics(uid, link, lateralFriction=1.5, spinningFriction=0.002, frictionAnchor=True,
                             physicsClientId=client)
        self.neutral_joints = self._solve_neutral()

    # -- state ------------------------------------------------------------------------------
    def joint_positions(self) -> np.ndarray:
        """(7,) arm joint angles, radians."""
        states = self.p.getJointStates(self.uid, ARM_JOINTS, physicsClientId=self.client)
        return np.array([s[0] for s in states])

    def gripper_width(self) -> float:
        """Distance between the fingers, metres (0 closed, 0.08 fully open)."""
        states = self.p.getJointStates(self.uid, FINGER_JOINTS, physicsClientId=self.client)
        return float(states[0][0] + states[1][0])

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World TCP position (3,) and XYZ Euler angles (3,)."""
        state = self.p.getLinkState(self.uid, TCP_LINK, computeForwardKinematics=True, physicsClientId=self.client)
        return np.array(state[4]), np.array(self.p.getEulerFromQuaternion(state[5]))

    def hand_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World position (3,) and rotation matrix (3, 3) of the hand link (the wrist camera's mount)."""
        state = self.p.getLinkState(self.uid, HAND_LINK, computeForwardKinematics=True, physicsClientId=self.client)
        rot = np.array(self.p.getMatrixFromQuaternion(state[5])).reshape(3, 3)
        return np.array(state[4]), rot

    # -- commands ---------------------------------------------------------------------------
    def reset_joints(self, arm: np.ndarray, finger_width: float) -> None:
        """Teleport the arm to ``arm`` (7,) and the fingers to ``finger_width`` (no dynamics)."""
        for j, q in zip(ARM_JOINTS, arm):
            self.p.resetJointState(self.uid, j, float(q), physicsClientId=self.client)
        for j in FINGER_JOINTS:
            self.p.resetJointState(self.uid, j, float(finger_width) / 2, physicsClientId=self.client)
        self.command_joints(np.asarray(arm))

    def inverse_kinematics(self, pos: np.ndarray, euler: np.ndarray) -> np.ndarray:
        """(7,) joint angles that put the TCP at ``pos`` with orientation ``euler`` (null space near rest)."""
        orn = self.p.getQuaternionFromEuler([float(v) for v in euler])
        # The wrist's rest angle follows the wanted yaw, so that the null space does not fight a turned hand.
        rest = REST_JOINTS.copy()
        yaw_offset = float((euler[2] - DOWN_EULER[2] + np.pi) % (2 * np.pi) - np.pi)
        rest[6] = np.clip(REST_JOINTS[6] - yaw_offset, LOWER[6] + 0.1, UPPER[6] - 0.1)
        sol = self.p.calculateInverseKinematics(
            self.uid, TCP_LINK, [float(v) for v in pos], orn,
            lowerLimits=list(LOWER) + [0.0, 0.0], upperLimits=list(UPPER) + [0.04, 0.04],
            jointRanges=list(UPPER - LOWER) + [0.04, 0.04], restPoses=list(rest) + [0.02, 0.02],
            maxNumIterations=40, residualThreshold=1e-5, physicsClientId=self.client)
        return np.clip(np.array(sol[:7]), LOWER, UPPER)

    def command_joints(self, q: np.ndarray) -> None:
        self.p.setJointMotorControlArray(self.uid, ARM_JOINTS, self.p.POSITION_CONTROL, targetPositions=list(q),
                                         forces=ARM_FORCES, physicsClientId=self.client)

    def command_gripper(self, action: float) -> None:
        """``action`` -1 closes the fingers, +1 opens them."""
        target = FINGER_OPEN if action > 0 else 0.0
        for j in FINGER_JOINTS:
            self.p.setJointMotorControl2(self.uid, j, self.p.POSITION_CONTROL, targetPosition=target,
                                         force=self.gripper_force, maxVelocity=0.2, physicsClientId=self.client)

    def _solve_neutral(self) -> np.ndarray:
        """Joint angles of the neutral pose: TCP at NEUTRAL_TCP pointing down (iterated IK from rest)."""
        saved = [self.p.getJointState(self.uid, j, physicsClientId=self.client)[0] for j in ARM_JOINTS]
        for j, q in zip(ARM_JOINTS, REST_JOINTS):
            self.p.resetJointState(self.uid, j, float(q), physicsClientId=self.client)
        q = REST_JOINTS
        for _ in range(20):
            q = self.inverse_kinematics(NEUTRAL_TCP, DOWN_EULER)
            for j, v in zip(ARM_JOINTS, q):
                self.p.resetJointState(self.uid, j, float(v), physicsClientId=self.client)
        for j, v in zip(ARM_JOINTS, saved):
            self.p.resetJointState(self.uid, j, float(v), physicsClientId=self.client)
        return q
