"""The motions every scripted demonstrator is made of: proportional steps towards a point, turning
the gripper to a heading, the funnel that descends onto a grasp, and closing on an object."""

from __future__ import annotations

import numpy as np

OPEN, CLOSED = -1.0, 1.0


def towards(eef: np.ndarray, target: np.ndarray, gripper: float, gain: float = 12.0, min_speed: float = 0.0) -> np.ndarray:
    """Proportional position control towards `target`, at least `min_speed` (command norm)."""
    action = np.zeros(7)
    step = (target - eef) * gain
    norm = float(np.linalg.norm(step))
    if 0.0 < norm < min_speed:
        step *= min_speed / norm
    action[:3] = np.clip(step, -1.0, 1.0)
    action[6] = gripper
    return action


def rotation_matrix(quat_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix of a robosuite observation quaternion (x, y, z, w)."""
    x, y, z, w = np.asarray(quat_xyzw, dtype=float) / np.linalg.norm(quat_xyzw)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def yaw_of(quat_xyzw: np.ndarray, axis: int = 0) -> float:
    """Heading in the world's xy plane of a frame's x axis (or of its y, `axis` 1, or z, 2)."""
    R = rotation_matrix(quat_xyzw)
    return float(np.arctan2(R[1, axis], R[0, axis]))


def wrap(angle: float, period: float = 2 * np.pi) -> float:
    """`angle` moved into [-period / 2, period / 2)."""
    return float((angle + period / 2) % period - period / 2)


def nearest(angle: float, reference: float, period: float = 2 * np.pi) -> float:
    """The angle equivalent to `angle` (modulo `period`) closest to `reference`."""
    return reference + wrap(angle - reference, period)


def turning(eef_quat: np.ndarray, yaw: float, gain: float = 2.0) -> np.ndarray:
    """OSC rotation deltas (axis-angle, world frame, 0.5 rad per unit) that turn the gripper
    towards pointing straight down with its x axis at heading `yaw`."""
    c, s = np.cos(yaw), np.sin(yaw)
    desired = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])  # Rz(yaw) @ diag(1, -1, -1)
    error = desired @ rotation_matrix(eef_quat).T
    angle = np.arccos(np.clip((np.trace(error) - 1) / 2, -1.0, 1.0))
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([error[2, 1] - error[1, 2], error[0, 2] - error[2, 0], error[1, 0] - error[0, 1]]) / (2 * np.sin(angle))
    return np.clip(axis * angle * gain, -1.0, 1.0)


def reach(eef: np.ndarray, target: np.ndarray, gripper: float, eef_quat: np.ndarray, yaw: float, min_speed: float = 0.0) -> np.ndarray:
    """Position and heading together: `towards` the target while `turning` to `yaw`."""
    action = towards(eef, target, gripper, min_speed=min_speed)
    action[3:6] = turning(eef_quat, yaw)
    return action


def funnel(eef: np.ndarray, grasp: np.ndarray, hover: float, width: float, within: float = 0.01) -> np.ndarray:
    """The point to head for on the way to `grasp`: `hover` above it while the gripper is more
    than `within + width` away horizontally, lower as it comes over it, `grasp` itself within
    `within` of above it. Heading for it descends and aligns in one motion that ends only at
    the grasp (`within` keeps the noise's horizontal jitter from holding it up)."""
    horizontal = float(np.linalg.norm((grasp - eef)[:2]))
    return grasp + [0.0, 0.0, hover * float(np.clip((horizontal - within) / width, 0.0, 1.0))]


class Grip:
    """Closing on an object: closes once the gripper is within `close_within` of the grasp
    point (on the way in) and says when the fingers have stopped closing on it (the gap
    between them shrank by less than 0.2 mm in a step after 2 steps of closing)."""

    def __init__(self, close_within: float):
        self.close_within = close_within
        self.reset()

    def reset(self) -> None:
        self.closing, self.steps, self.gap = False, 0, None

    def __call__(self, distance: float, gripper_qpos: np.ndarray) -> tuple[float, bool]:
        """(gripper command, whether the fingers hold the object now)."""
        gap = float(gripper_qpos[0] - gripper_qpos[1])
        self.closing = self.closing or distance < self.close_within
        self.steps += self.closing
        held = self.closing and self.steps > 2 and self.gap is not None and self.gap - gap < 2e-4
        self.gap = gap
        return (CLOSED if self.closing else OPEN), held
