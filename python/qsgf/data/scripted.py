"""Scripted demonstration policies for robosuite tasks (OSC_POSE control: 3 position
deltas scaled to +-5 cm per step, 3 rotation deltas as an axis-angle scaled to +-0.5 rad,
both in the robot base's frame, gripper -1 open / +1 closed).

They read the simulator's privileged object and end-effector poses
(`RobosuiteAdapter.privileged_state`) and move through waypoints, turning the gripper about
the vertical where the object's heading matters; each is a small state machine that a
reader can follow top to bottom. Measured here: Lift 200/200 with noise 0.1 (`qsgf collect
--views 0 --noise 0.1 --seed 1`) in 29-42 steps (mean 33), PickPlaceCan 5/5 with noise
0.1 in 120-137 steps; without noise (seeds 0-9, 32x32 cameras) NutAssemblySquare 10/10 in 116-155 steps,
TwoArmTransport 8/10 in 378-398 steps (in the miss looked at, robot1's grasp at the
handover missed and the hammer fell; robot0 lets go without checking robot1's hold).
"""

from __future__ import annotations

import numpy as np

OPEN, CLOSED = -1.0, 1.0


def _towards(eef: np.ndarray, target: np.ndarray, gripper: float, gain: float = 12.0, min_speed: float = 0.0) -> np.ndarray:
    """Proportional position control towards `target`, at least `min_speed` (command norm)."""
    action = np.zeros(7)
    step = (target - eef) * gain
    norm = float(np.linalg.norm(step))
    if 0.0 < norm < min_speed:
        step *= min_speed / norm
    action[:3] = np.clip(step, -1.0, 1.0)
    action[6] = gripper
    return action


def _matrix(quat_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix of a robosuite observation quaternion (x, y, z, w)."""
    x, y, z, w = np.asarray(quat_xyzw, dtype=float) / np.linalg.norm(quat_xyzw)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _yaw(quat_xyzw: np.ndarray, axis: int = 0) -> float:
    """Heading in the world's xy plane of a frame's x axis (or of its y, `axis` 1, or z, 2)."""
    R = _matrix(quat_xyzw)
    return float(np.arctan2(R[1, axis], R[0, axis]))


def _wrap(angle: float, period: float = 2 * np.pi) -> float:
    """`angle` moved into [-period / 2, period / 2)."""
    return float((angle + period / 2) % period - period / 2)


def _turning(eef_quat: np.ndarray, yaw: float, gain: float = 2.0) -> np.ndarray:
    """OSC rotation deltas (axis-angle, world frame, 0.5 rad per unit) that turn the gripper
    towards pointing straight down with its x axis at heading `yaw`."""
    c, s = np.cos(yaw), np.sin(yaw)
    desired = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])  # Rz(yaw) @ diag(1, -1, -1)
    error = desired @ _matrix(eef_quat).T
    angle = np.arccos(np.clip((np.trace(error) - 1) / 2, -1.0, 1.0))
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([error[2, 1] - error[1, 2], error[0, 2] - error[2, 0], error[1, 0] - error[0, 1]]) / (2 * np.sin(angle))
    return np.clip(axis * angle * gain, -1.0, 1.0)


def _reach(eef: np.ndarray, target: np.ndarray, gripper: float, eef_quat: np.ndarray, yaw: float, min_speed: float = 0.0) -> np.ndarray:
    """Position and heading together: `_towards` the target while `_turning` to `yaw`."""
    action = _towards(eef, target, gripper, min_speed=min_speed)
    action[3:6] = _turning(eef_quat, yaw)
    return action


def _funnel(eef: np.ndarray, grasp: np.ndarray, hover: float, width: float, within: float = 0.01) -> np.ndarray:
    """The point to head for on the way to `grasp`: `hover` above it while the gripper is more
    than `within + width` away horizontally, lower as it comes over it, `grasp` itself within
    `within` of above it. Heading for it descends and aligns in one motion that ends only at
    the grasp (`within` keeps the noise's horizontal jitter from holding it up)."""
    horizontal = float(np.linalg.norm((grasp - eef)[:2]))
    return grasp + [0.0, 0.0, hover * float(np.clip((horizontal - within) / width, 0.0, 1.0))]


class _Grip:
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


class LiftPolicy:
    """Lift: towards the cube through a funnel (`hover` above it, descending as the gripper
    comes over it), closing the gripper once within `close_within` of the grasp point, then up
    by 20 cm as soon as the fingers hold the cube. The grasp point is `grasp_height` above the
    cube's centre: pointing straight down, the fingertips meet the table about 1.5 cm above it.

    No state of the task is a resting point of the demonstrations: the gripper never stops at
    a waypoint and never waits with its fingers still. A demonstrator that does (stops over the
    cube, then descends; holds still for a count of steps while closing, then lifts) gives two
    answers to one observation, and a policy fitted to their mean rests there forever; here
    each phase ends on something the observation shows (the fingers stop closing). Nor does it
    slow down before it closes (at least `approach_speed` until then): a proportional approach
    ends at a vanishing speed, and a policy that fits it a little short stops just outside the
    distance at which the gripper closes. It holds the
    gripper pointing down at its starting heading, so that noise on its rotation commands is
    corrected as noise on its translation commands is."""

    corrects_rotation = True

    def __init__(self, hover: float = 0.08, funnel: float = 0.03, grasp_height: float = 0.01, close_within: float = 0.015,
                 approach_speed: float = 0.25):
        self.hover, self.funnel, self.grasp_height, self.approach_speed = hover, funnel, grasp_height, approach_speed
        self.grip = _Grip(close_within)
        self.reset()

    def reset(self) -> None:
        self.grip.reset()
        self.lift_target, self.heading = None, None

    def __call__(self, state: dict[str, np.ndarray]) -> np.ndarray:
        eef, cube, quat = state["robot0_eef_pos"], state["cube_pos"], state["robot0_eef_quat"]
        self.heading = _yaw(quat) if self.heading is None else self.heading  # held pointing down at its start heading
        if self.lift_target is None:
            grasp = cube + [0.0, 0.0, self.grasp_height]
            gripper, held = self.grip(float(np.linalg.norm(grasp - eef)), state["robot0_gripper_qpos"])
            if not held:
                speed = 0.0 if self.grip.closing else self.approach_speed
                return _reach(eef, _funnel(eef, grasp, self.hover, self.funnel), gripper, quat, self.heading, speed)
            self.lift_target = eef + [0.0, 0.0, 0.2]
        return _reach(eef, self.lift_target, CLOSED, quat, self.heading)


class CanPolicy:
    """PickPlaceCan: towards the can through a funnel, closing on the way in (as LiftPolicy
    does, see there) -> up to carry height as soon as the fingers hold it -> over its bin
    compartment -> down -> open. The target compartment comes from the task
    (`target_bin_placements`), passed in as `target` by `make_policy`. Each phase hands over to
    the next before its target is reached, so that none ends at rest. It leaves the gripper's
    rotation alone (held straight down, the arm cannot reach the far compartments), so
    demonstration noise perturbs its translation commands only."""

    corrects_rotation = False

    def __init__(self, target: np.ndarray, hover: float = 0.1, funnel: float = 0.03, carry_z: float = 1.05, close_within: float = 0.015,
                 approach_speed: float = 0.25):
        self.target, self.hover, self.funnel, self.carry_z = np.asarray(target, dtype=float), hover, funnel, carry_z
        self.approach_speed = approach_speed
        self.grip = _Grip(close_within)
        self.reset()

    def reset(self) -> None:
        self.grip.reset()
        self.phase, self.count = "reach", 0

    def __call__(self, state: dict[str, np.ndarray]) -> np.ndarray:
        eef, can = state["robot0_eef_pos"], state["Can_pos"]

        drop = np.array([self.target[0], self.target[1], self.target[2] + 0.12])
        if self.phase == "reach":
            # The fingers may touch the bin floor before the palm reaches the can's centre:
            # start closing when the descent has stalled over the can, too.
            self.count += float(np.linalg.norm((can - eef)[:2])) < 0.01
            distance = 0.0 if self.count > 25 else float(np.linalg.norm(can - eef))
            gripper, held = self.grip(distance, state["robot0_gripper_qpos"])
            if not held:
                return _towards(eef, _funnel(eef, can, self.hover, self.funnel), gripper, min_speed=0.0 if self.grip.closing else self.approach_speed)
            self.phase = "up"
        if self.phase == "up":
            if eef[2] > self.carry_z - 0.03:
                self.phase = "over"
            return _towards(eef, np.array([eef[0], eef[1], self.carry_z]), CLOSED)
        if self.phase == "over":
            target = np.array([drop[0], drop[1], self.carry_z])
            if np.linalg.norm((target - eef)[:2]) < 0.02:
                self.phase = "lower"
            return _towards(eef, target, CLOSED)
        if self.phase == "lower":
            if np.linalg.norm(drop - eef) < 0.02:
                self.phase = "release"
            return _towards(eef, drop, CLOSED)
        return _towards(eef, drop, OPEN)


def _nearest(angle: float, reference: float, period: float = 2 * np.pi) -> float:
    """The angle equivalent to `angle` (modulo `period`) closest to `reference`."""
    return reference + _wrap(angle - reference, period)


def _square_grasp(nut_yaw: float) -> tuple[float, float]:
    """The gripper heading to grasp the square nut's handle with, and the nut heading to set
    it on the peg with (handle pointing back at the robot, pi, or sideways, +-pi/2: with the
    handle pointing away, 0, the arm cannot reach over the peg). The fingers close across the
    handle whichever way round the gripper holds it; of all pairs the one is taken that keeps
    the gripper's heading closest to its start (0) both at the grasp and after the nut's turn:
    turning the hand more than about pi/2 drives the OSC arm into its joint limits."""
    best = None
    for placed in (np.pi, np.pi / 2, -np.pi / 2):
        turn = _wrap(placed - nut_yaw)
        for grasp in (_wrap(nut_yaw, np.pi), _wrap(nut_yaw, np.pi) + np.pi, _wrap(nut_yaw, np.pi) - np.pi):
            cost = max(abs(grasp), abs(grasp + turn))
            if best is None or cost < best[0]:
                best = (cost, grasp, placed)
    return best[1], best[2]


class SquarePolicy:
    """NutAssemblySquare: turn the gripper to the handle's heading while moving above it ->
    down -> close -> up to carry height (back to the start if the nut stayed behind) -> over
    the peg while turning the nut square to it (`_square_grasp` chooses both headings) ->
    down until the nut's centre is below the peg's top -> open, and the nut falls around the
    peg. The peg's position and the handle's offset from the nut's centre (along the nut's x
    axis) are fixed task geometry, passed in by `make_policy`; the fingers grasp the handle
    `grasp_out` beyond its centre, where they clear the ring's outer wall."""

    def __init__(self, peg: np.ndarray, handle_offset: float, grasp_out: float = 0.01, hover: float = 0.06,
                 carry_z: float = 1.05, release_z: float = 0.9, close_steps: int = 8):
        self.peg, self.grasp_offset = np.asarray(peg, dtype=float), handle_offset + grasp_out
        self.hover, self.carry_z, self.release_z, self.close_steps = hover, carry_z, release_z, close_steps
        self.reset()

    def reset(self) -> None:
        self.phase, self.count, self.placed_yaw = "above", 0, np.pi

    def __call__(self, state: dict[str, np.ndarray]) -> np.ndarray:
        eef, eef_quat = state["robot0_eef_pos"], state["robot0_eef_quat"]
        nut, nut_yaw, gripper_yaw = state["SquareNut_pos"], _yaw(state["SquareNut_quat"]), _yaw(eef_quat)
        if self.phase in ("above", "down", "close"):
            yaw, self.placed_yaw = _square_grasp(nut_yaw)
            handle = nut + self.grasp_offset * np.array([np.cos(nut_yaw), np.sin(nut_yaw), 0.0])
            if self.phase == "above":
                target = handle + [0.0, 0.0, self.hover]
                if np.linalg.norm(target - eef) < 0.01 and abs(_wrap(yaw - gripper_yaw)) < 0.03:
                    self.phase = "down"
                return _reach(eef, target, OPEN, eef_quat, yaw)
            if self.phase == "down":
                self.count += 1
                if np.linalg.norm(handle - eef) < 0.006 or self.count > 25:
                    self.phase, self.count = "close", 0
                return _reach(eef, handle, OPEN, eef_quat, yaw)
            self.count += 1
            if self.count >= self.close_steps:
                self.phase = "up"
            return _reach(eef, eef, CLOSED, eef_quat, yaw)
        # Carrying, the nut turns with the gripper: turn the gripper by what the nut still lacks.
        turn = _wrap(self.placed_yaw - nut_yaw)
        yaw = gripper_yaw + turn
        over_peg = eef + [self.peg[0] - nut[0], self.peg[1] - nut[1], 0.0]
        if self.phase == "up":
            target = np.array([eef[0], eef[1], self.carry_z])
            if abs(eef[2] - self.carry_z) < 0.02:
                self.phase = "over"
            return _reach(eef, target, CLOSED, eef_quat, gripper_yaw)
        if self.phase == "over":
            if nut[2] < self.carry_z - 0.1:  # the grasp missed: try again
                self.phase, self.count = "above", 0
            target = np.array([over_peg[0], over_peg[1], self.carry_z])
            if np.linalg.norm(nut[:2] - self.peg[:2]) < 0.004 and abs(turn) < 0.03:
                self.phase = "lower"
            return _reach(eef, target, CLOSED, eef_quat, yaw)
        if self.phase == "lower":
            # Aimed below the release height: the nut may rub on the peg on its way down.
            target = np.array([over_peg[0], over_peg[1], eef[2] + self.release_z - 0.02 - nut[2]])
            if nut[2] < self.release_z:
                self.phase = "release"
            return _reach(eef, target, CLOSED, eef_quat, yaw)
        return _reach(eef, eef + [0.0, 0.0, 0.05], OPEN, eef_quat, gripper_yaw)


class TransportPolicy:
    """TwoArmTransport, two Pandas facing each other across the gap between two tables;
    robot0 by the start bin (lid on top, hammer inside), robot1 by the target bin (trash
    cube inside) and the trash bin. Neither reaches the other's table, so the hammer is
    handed over in the middle.

    robot0: above the lid's handle -> down -> close -> up -> beside the start bin -> down ->
    open and up -> above the hammer's handle, on the half that will face robot0 -> down ->
    close -> up -> to the middle, turning the handle along y (back to the hammer if it stayed
    behind) -> hold until robot1 holds the other half -> open -> back off.
    robot1: above the trash cube (heading square to it) -> down -> close -> up (back above it
    if it stayed behind) -> over the trash bin -> open -> wait above the middle -> above the
    hammer's other half once robot0 holds it there -> down -> close -> wait for robot0 to let
    go -> up -> over the target bin -> down -> open.

    Each robot's OSC deltas are in its base frame: the world-frame commands are rotated by
    the bases' orientations (`base_rotations`, from `make_policy`). The lid (0.3 m square) is
    set down `lid_shift` from where it was, clear of the start bin and still on the table
    (its handle at `lid_set_z`); `middle` is where the hammer's centre is handed over. The
    hammer and the trash cube lie on bin floors: they are grasped `hammer_grip_z` and
    `trash_grip_z` above their centres, so that the fingertips do not drag on the floor (a
    dragged grasp holds the cube by an edge, and it slips out on the way)."""

    def __init__(self, base_rotations: list[np.ndarray], lid_shift: tuple[float, float] = (-0.38, 0.0), lid_set_z: float = 0.89,
                 middle: tuple[float, float, float] = (0.0, 0.0, 1.05), grip_from_centre: float = 0.06, carry_z: float = 1.1,
                 hammer_grip_z: float = 0.008, trash_grip_z: float = 0.015, close_steps: int = 10):
        self.base_rotations = [np.asarray(R, dtype=float) for R in base_rotations]
        self.lid_shift, self.lid_set_z, self.middle = np.asarray(lid_shift, dtype=float), lid_set_z, np.asarray(middle, dtype=float)
        self.grip_from_centre, self.carry_z, self.close_steps = grip_from_centre, carry_z, close_steps
        self.hammer_grip_z, self.trash_grip_z = hammer_grip_z, trash_grip_z
        self.reset()

    def reset(self) -> None:
        self.phase0, self.phase1, self.count0, self.count1 = "lid_above", "trash_above", 0, 0
        self.aside = np.zeros(3)  # where the lid's handle goes, set when it is grasped
        self.hammer_grip0 = 0.0  # robot0's grip on the handle, along it from the hammer's centre (+ towards the head)

    def __call__(self, state: dict[str, np.ndarray]) -> np.ndarray:
        actions = [self._robot0(state), self._robot1(state)]
        for action, R in zip(actions, self.base_rotations):
            action[:3], action[3:6] = R.T @ action[:3], R.T @ action[3:6]
        return np.concatenate(actions)

    def _hammer(self, state: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, float]:
        """The hammer's centre, the handle's unit direction towards the head, its heading."""
        heading = _yaw(state["payload_quat"], 2)
        return state["payload_pos"], np.array([np.cos(heading), np.sin(heading), 0.0]), heading

    def _robot0(self, state: dict[str, np.ndarray]) -> np.ndarray:
        eef, quat = state["robot0_eef_pos"], state["robot0_eef_quat"]
        yaw_now = _yaw(quat)
        phase = self.phase0
        if phase.startswith("lid"):
            handle = state["lid_handle_pos"]
            # The lid's handle is long along the lid's y: the fingers close across it.
            yaw = _nearest(_yaw(state["lid_handle_quat"], 1), yaw_now, np.pi)
            if phase == "lid_above":
                target = handle + [0.0, 0.0, 0.06]
                if np.linalg.norm(target - eef) < 0.01:
                    self.phase0 = "lid_down"
                return _reach(eef, target, OPEN, quat, yaw)
            if phase == "lid_down":
                self.count0 += 1
                if np.linalg.norm(handle - eef) < 0.006 or self.count0 > 25:
                    self.phase0, self.count0 = "lid_close", 0
                return _reach(eef, handle, OPEN, quat, yaw)
            if phase == "lid_close":
                self.count0 += 1
                if self.count0 >= self.close_steps:
                    self.phase0, self.count0 = "lid_up", 0
                    self.aside = np.array([handle[0] + self.lid_shift[0], handle[1] + self.lid_shift[1], self.lid_set_z])
                return _reach(eef, eef, CLOSED, quat, yaw)
            if phase == "lid_up":
                target = np.array([eef[0], eef[1], self.carry_z])
                if abs(eef[2] - self.carry_z) < 0.02:
                    self.phase0 = "lid_aside"
                return _reach(eef, target, CLOSED, quat, yaw)
            if phase == "lid_aside":
                target = np.array([self.aside[0], self.aside[1], self.carry_z])
                if np.linalg.norm(target - eef) < 0.02:
                    self.phase0 = "lid_lower"
                return _reach(eef, target, CLOSED, quat, yaw)
            if phase == "lid_lower":
                if eef[2] < self.aside[2] + 0.01:
                    self.phase0 = "lid_release"
                return _reach(eef, self.aside, CLOSED, quat, yaw)
            self.count0 += 1
            if self.count0 >= self.close_steps:
                self.phase0, self.count0 = "hammer_above", 0
            return _reach(eef, eef + [0.0, 0.0, 0.03], OPEN, quat, yaw)
        centre, direction, heading = self._hammer(state)
        # Handed over with the handle along y: its head towards robot1 (+y) or robot0 (-y),
        # whichever is the smaller turn; robot0 holds the half on its own side.
        presented = _nearest(np.pi / 2, heading, np.pi)
        if phase in ("hammer_above", "hammer_down", "hammer_close"):
            self.hammer_grip0 = -self.grip_from_centre if presented > 0 else self.grip_from_centre
            grip = centre + self.hammer_grip0 * direction + [0.0, 0.0, self.hammer_grip_z]
            yaw = _nearest(heading, yaw_now, np.pi)
            if phase == "hammer_above":
                target = grip + [0.0, 0.0, 0.16]
                if np.linalg.norm(target - eef) < 0.01:
                    self.phase0 = "hammer_down"
                return _reach(eef, target, OPEN, quat, yaw)
            if phase == "hammer_down":
                self.count0 += 1
                if np.linalg.norm(grip - eef) < 0.008 or self.count0 > 30:
                    self.phase0, self.count0 = "hammer_close", 0
                return _reach(eef, grip, OPEN, quat, yaw)
            self.count0 += 1
            if self.count0 >= self.close_steps:
                self.phase0, self.count0 = "hammer_up", 0
            return _reach(eef, eef, CLOSED, quat, yaw)
        yaw = yaw_now + presented - heading
        if phase == "hammer_up":
            target = np.array([eef[0], eef[1], self.carry_z])
            if abs(eef[2] - self.carry_z) < 0.02:
                self.phase0 = "present"
            return _reach(eef, target, CLOSED, quat, yaw_now)
        if phase in ("present", "hold"):
            if centre[2] < eef[2] - 0.1:  # the grasp missed: try again
                self.phase0 = "hammer_above"
            target = eef + self.middle - centre
            if phase == "present" and np.linalg.norm(self.middle - centre) < 0.01 and abs(presented - heading) < 0.03:
                self.phase0 = "hold"
            if self.phase1 == "hammer_wait":
                self.phase0 = "let_go"
            return _reach(eef, target, CLOSED, quat, yaw)
        if phase == "let_go":
            self.count0 += 1
            if self.count0 >= self.close_steps:
                self.phase0 = "back_off"
            return _reach(eef, eef, OPEN, quat, yaw_now)
        return _reach(eef, np.array([eef[0], self.middle[1] - 0.3, self.carry_z]), OPEN, quat, yaw_now)

    def _robot1(self, state: dict[str, np.ndarray]) -> np.ndarray:
        eef, quat = state["robot1_eef_pos"], state["robot1_eef_quat"]
        yaw_now = _yaw(quat)
        phase = self.phase1
        if phase.startswith("trash"):
            trash = state["trash_pos"] + [0.0, 0.0, self.trash_grip_z]
            yaw = _nearest(_yaw(state["trash_quat"]), yaw_now, np.pi / 2)
            if phase == "trash_above":
                target = trash + [0.0, 0.0, 0.12]
                if np.linalg.norm(target - eef) < 0.01 and abs(yaw - yaw_now) < 0.03:
                    self.phase1 = "trash_down"
                return _reach(eef, target, OPEN, quat, yaw)
            if phase == "trash_down":
                self.count1 += 1
                if np.linalg.norm(trash - eef) < 0.006 or self.count1 > 25:
                    self.phase1, self.count1 = "trash_close", 0
                return _reach(eef, trash, OPEN, quat, yaw)
            if phase == "trash_close":
                self.count1 += 1
                if self.count1 >= self.close_steps:
                    self.phase1, self.count1 = "trash_up", 0
                return _reach(eef, np.array([trash[0], trash[1], eef[2]]), CLOSED, quat, yaw)
            if phase == "trash_up":
                if eef[2] > trash[2] + 0.05:  # the grasp missed: try again
                    self.phase1 = "trash_above"
                target = np.array([eef[0], eef[1], self.carry_z])
                if abs(eef[2] - self.carry_z) < 0.02:
                    self.phase1 = "trash_over"
                return _reach(eef, target, CLOSED, quat, yaw_now)
            if phase == "trash_over":
                target = np.array([state["trash_bin_pos"][0], state["trash_bin_pos"][1], self.carry_z])
                if np.linalg.norm(target - eef) < 0.02:
                    self.phase1 = "trash_drop"
                return _reach(eef, target, CLOSED, quat, yaw_now)
            self.count1 += 1
            if self.count1 >= self.close_steps:
                self.phase1, self.count1 = "wait", 0
            return _reach(eef, eef, OPEN, quat, yaw_now)
        centre, direction, heading = self._hammer(state)
        grip = centre - self.hammer_grip0 * direction
        yaw = _nearest(heading, yaw_now, np.pi)
        if phase == "wait":
            ready = self.middle + [0.0, 0.1, 0.12]
            if self.phase0 == "hold":
                self.phase1 = "hammer_above"
            return _reach(eef, ready, OPEN, quat, yaw_now)
        if phase == "hammer_above":
            target = grip + [0.0, 0.0, 0.08]
            if np.linalg.norm(target - eef) < 0.01 and abs(yaw - yaw_now) < 0.03:
                self.phase1 = "hammer_down"
            return _reach(eef, target, OPEN, quat, yaw)
        if phase == "hammer_down":
            self.count1 += 1
            if np.linalg.norm(grip - eef) < 0.006 or self.count1 > 25:
                self.phase1, self.count1 = "hammer_close", 0
            return _reach(eef, grip, OPEN, quat, yaw)
        if phase == "hammer_close":
            self.count1 += 1
            if self.count1 >= self.close_steps:
                self.phase1, self.count1 = "hammer_wait", 0
            return _reach(eef, eef, CLOSED, quat, yaw_now)
        if phase == "hammer_wait":
            if self.phase0 == "back_off":
                self.phase1 = "hammer_up"
            return _reach(eef, eef, CLOSED, quat, yaw_now)
        if phase == "hammer_up":
            target = np.array([eef[0], eef[1], self.carry_z])
            if abs(eef[2] - self.carry_z) < 0.02:
                self.phase1 = "target_over"
            return _reach(eef, target, CLOSED, quat, yaw_now)
        bin_top = state["target_bin_pos"] + [0.0, 0.0, 0.12]
        if phase == "target_over":
            target = eef + [bin_top[0] - centre[0], bin_top[1] - centre[1], 0.0]
            if np.linalg.norm(bin_top[:2] - centre[:2]) < 0.02:
                self.phase1 = "target_lower"
            return _reach(eef, target, CLOSED, quat, yaw_now)
        if phase == "target_lower":
            target = eef + bin_top - centre
            if centre[2] < bin_top[2] + 0.01:
                self.phase1 = "target_drop"
            return _reach(eef, target, CLOSED, quat, yaw_now)
        return _reach(eef, eef, OPEN, quat, yaw_now)


def _transport_policy(env) -> TransportPolicy:
    sim = env._env.sim
    roots = [r.robot_model.root_body for r in env._env.robots]
    return TransportPolicy([sim.data.body_xmat[sim.model.body_name2id(b)].reshape(3, 3).copy() for b in roots])


def _square_policy(env) -> SquarePolicy:
    task = env._env
    sim = task.sim
    handle = sim.model.site_pos[task.object_site_ids[task.nut_id]]
    return SquarePolicy(sim.data.body_xpos[task.peg1_body_id].copy(), float(handle[0]))


def _can_policy(env) -> CanPolicy:
    task = env._env
    return CanPolicy(task.target_bin_placements[task.object_to_id["can"]])


POLICIES = {
    "robosuite:Lift": lambda env: LiftPolicy(),
    "robosuite:PickPlaceCan": _can_policy,
    "robosuite:NutAssemblySquare": _square_policy,
    "robosuite:TwoArmTransport": _transport_policy,
}


def noisy_dims(policy, action_dim: int) -> list[int]:
    """The entries of an action that demonstration noise perturbs: each arm's OSC position
    deltas, and its rotation deltas where the demonstrator corrects its rotation
    (`corrects_rotation`: it holds or turns the gripper's heading), so that the data shows
    deviations and their corrections; never the gripper, whose command robosuite follows by
    its sign."""
    per_arm = 6 if getattr(policy, "corrects_rotation", False) else 3
    return [arm * 7 + k for arm in range(action_dim // 7) for k in range(per_arm)]


def make_policy(env):
    """The scripted demonstrator of `env`'s task (it may read fixed task geometry from `env`)."""
    if env.env_id not in POLICIES:
        raise ValueError(f"no scripted policy for {env.env_id}; scripted policies exist for {sorted(POLICIES)}")
    return POLICIES[env.env_id](env)
