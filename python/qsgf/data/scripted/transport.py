"""TwoArmTransport: two arms hand the hammer over from one bin to the other."""

from __future__ import annotations

import numpy as np

from qsgf.data.scripted.motion import CLOSED, OPEN, nearest, reach, yaw_of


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

    def __init__(
        self,
        base_rotations: list[np.ndarray],
        lid_shift: tuple[float, float] = (-0.38, 0.0),
        lid_set_z: float = 0.89,
        middle: tuple[float, float, float] = (0.0, 0.0, 1.05),
        grip_from_centre: float = 0.06,
        carry_z: float = 1.1,
        hammer_grip_z: float = 0.008,
        trash_grip_z: float = 0.015,
        close_steps: int = 10,
    ):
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
        heading = yaw_of(state["payload_quat"], 2)
        return state["payload_pos"], np.array([np.cos(heading), np.sin(heading), 0.0]), heading

    def _robot0(self, state: dict[str, np.ndarray]) -> np.ndarray:
        eef, quat = state["robot0_eef_pos"], state["robot0_eef_quat"]
        yaw_now = yaw_of(quat)
        phase = self.phase0
        if phase.startswith("lid"):
            handle = state["lid_handle_pos"]
            # The lid's handle is long along the lid's y: the fingers close across it.
            yaw = nearest(yaw_of(state["lid_handle_quat"], 1), yaw_now, np.pi)
            if phase == "lid_above":
                target = handle + [0.0, 0.0, 0.06]
                if np.linalg.norm(target - eef) < 0.01:
                    self.phase0 = "lid_down"
                return reach(eef, target, OPEN, quat, yaw)
            if phase == "lid_down":
                self.count0 += 1
                if np.linalg.norm(handle - eef) < 0.006 or self.count0 > 25:
                    self.phase0, self.count0 = "lid_close", 0
                return reach(eef, handle, OPEN, quat, yaw)
            if phase == "lid_close":
                self.count0 += 1
                if self.count0 >= self.close_steps:
                    self.phase0, self.count0 = "lid_up", 0
                    self.aside = np.array([handle[0] + self.lid_shift[0], handle[1] + self.lid_shift[1], self.lid_set_z])
                return reach(eef, eef, CLOSED, quat, yaw)
            if phase == "lid_up":
                target = np.array([eef[0], eef[1], self.carry_z])
                if abs(eef[2] - self.carry_z) < 0.02:
                    self.phase0 = "lid_aside"
                return reach(eef, target, CLOSED, quat, yaw)
            if phase == "lid_aside":
                target = np.array([self.aside[0], self.aside[1], self.carry_z])
                if np.linalg.norm(target - eef) < 0.02:
                    self.phase0 = "lid_lower"
                return reach(eef, target, CLOSED, quat, yaw)
            if phase == "lid_lower":
                if eef[2] < self.aside[2] + 0.01:
                    self.phase0 = "lid_release"
                return reach(eef, self.aside, CLOSED, quat, yaw)
            self.count0 += 1
            if self.count0 >= self.close_steps:
                self.phase0, self.count0 = "hammer_above", 0
            return reach(eef, eef + [0.0, 0.0, 0.03], OPEN, quat, yaw)
        centre, direction, heading = self._hammer(state)
        # Handed over with the handle along y: its head towards robot1 (+y) or robot0 (-y),
        # whichever is the smaller turn; robot0 holds the half on its own side.
        presented = nearest(np.pi / 2, heading, np.pi)
        if phase in ("hammer_above", "hammer_down", "hammer_close"):
            self.hammer_grip0 = -self.grip_from_centre if presented > 0 else self.grip_from_centre
            grip = centre + self.hammer_grip0 * direction + [0.0, 0.0, self.hammer_grip_z]
            yaw = nearest(heading, yaw_now, np.pi)
            if phase == "hammer_above":
                target = grip + [0.0, 0.0, 0.16]
                if np.linalg.norm(target - eef) < 0.01:
                    self.phase0 = "hammer_down"
                return reach(eef, target, OPEN, quat, yaw)
            if phase == "hammer_down":
                self.count0 += 1
                if np.linalg.norm(grip - eef) < 0.008 or self.count0 > 30:
                    self.phase0, self.count0 = "hammer_close", 0
                return reach(eef, grip, OPEN, quat, yaw)
            self.count0 += 1
            if self.count0 >= self.close_steps:
                self.phase0, self.count0 = "hammer_up", 0
            return reach(eef, eef, CLOSED, quat, yaw)
        yaw = yaw_now + presented - heading
        if phase == "hammer_up":
            target = np.array([eef[0], eef[1], self.carry_z])
            if abs(eef[2] - self.carry_z) < 0.02:
                self.phase0 = "present"
            return reach(eef, target, CLOSED, quat, yaw_now)
        if phase in ("present", "hold"):
            if centre[2] < eef[2] - 0.1:  # the grasp missed: try again
                self.phase0 = "hammer_above"
            target = eef + self.middle - centre
            if phase == "present" and np.linalg.norm(self.middle - centre) < 0.01 and abs(presented - heading) < 0.03:
                self.phase0 = "hold"
            if self.phase1 == "hammer_wait":
                self.phase0 = "let_go"
            return reach(eef, target, CLOSED, quat, yaw)
        if phase == "let_go":
            self.count0 += 1
            if self.count0 >= self.close_steps:
                self.phase0 = "back_off"
            return reach(eef, eef, OPEN, quat, yaw_now)
        return reach(eef, np.array([eef[0], self.middle[1] - 0.3, self.carry_z]), OPEN, quat, yaw_now)

    def _robot1(self, state: dict[str, np.ndarray]) -> np.ndarray:
        eef, quat = state["robot1_eef_pos"], state["robot1_eef_quat"]
        yaw_now = yaw_of(quat)
        phase = self.phase1
        if phase.startswith("trash"):
            trash = state["trash_pos"] + [0.0, 0.0, self.trash_grip_z]
            yaw = nearest(yaw_of(state["trash_quat"]), yaw_now, np.pi / 2)
            if phase == "trash_above":
                target = trash + [0.0, 0.0, 0.12]
                if np.linalg.norm(target - eef) < 0.01 and abs(yaw - yaw_now) < 0.03:
                    self.phase1 = "trash_down"
                return reach(eef, target, OPEN, quat, yaw)
            if phase == "trash_down":
                self.count1 += 1
                if np.linalg.norm(trash - eef) < 0.006 or self.count1 > 25:
                    self.phase1, self.count1 = "trash_close", 0
                return reach(eef, trash, OPEN, quat, yaw)
            if phase == "trash_close":
                self.count1 += 1
                if self.count1 >= self.close_steps:
                    self.phase1, self.count1 = "trash_up", 0
                return reach(eef, np.array([trash[0], trash[1], eef[2]]), CLOSED, quat, yaw)
            if phase == "trash_up":
                if eef[2] > trash[2] + 0.05:  # the grasp missed: try again
                    self.phase1 = "trash_above"
                target = np.array([eef[0], eef[1], self.carry_z])
                if abs(eef[2] - self.carry_z) < 0.02:
                    self.phase1 = "trash_over"
                return reach(eef, target, CLOSED, quat, yaw_now)
            if phase == "trash_over":
                target = np.array([state["trash_bin_pos"][0], state["trash_bin_pos"][1], self.carry_z])
                if np.linalg.norm(target - eef) < 0.02:
                    self.phase1 = "trash_drop"
                return reach(eef, target, CLOSED, quat, yaw_now)
            self.count1 += 1
            if self.count1 >= self.close_steps:
                self.phase1, self.count1 = "wait", 0
            return reach(eef, eef, OPEN, quat, yaw_now)
        centre, direction, heading = self._hammer(state)
        grip = centre - self.hammer_grip0 * direction
        yaw = nearest(heading, yaw_now, np.pi)
        if phase == "wait":
            ready = self.middle + [0.0, 0.1, 0.12]
            if self.phase0 == "hold":
                self.phase1 = "hammer_above"
            return reach(eef, ready, OPEN, quat, yaw_now)
        if phase == "hammer_above":
            target = grip + [0.0, 0.0, 0.08]
            if np.linalg.norm(target - eef) < 0.01 and abs(yaw - yaw_now) < 0.03:
                self.phase1 = "hammer_down"
            return reach(eef, target, OPEN, quat, yaw)
        if phase == "hammer_down":
            self.count1 += 1
            if np.linalg.norm(grip - eef) < 0.006 or self.count1 > 25:
                self.phase1, self.count1 = "hammer_close", 0
            return reach(eef, grip, OPEN, quat, yaw)
        if phase == "hammer_close":
            self.count1 += 1
            if self.count1 >= self.close_steps:
                self.phase1, self.count1 = "hammer_wait", 0
            return reach(eef, eef, CLOSED, quat, yaw_now)
        if phase == "hammer_wait":
            if self.phase0 == "back_off":
                self.phase1 = "hammer_up"
            return reach(eef, eef, CLOSED, quat, yaw_now)
        if phase == "hammer_up":
            target = np.array([eef[0], eef[1], self.carry_z])
            if abs(eef[2] - self.carry_z) < 0.02:
                self.phase1 = "target_over"
            return reach(eef, target, CLOSED, quat, yaw_now)
        bin_top = state["target_bin_pos"] + [0.0, 0.0, 0.12]
        if phase == "target_over":
            target = eef + [bin_top[0] - centre[0], bin_top[1] - centre[1], 0.0]
            if np.linalg.norm(bin_top[:2] - centre[:2]) < 0.02:
                self.phase1 = "target_lower"
            return reach(eef, target, CLOSED, quat, yaw_now)
        if phase == "target_lower":
            target = eef + bin_top - centre
            if centre[2] < bin_top[2] + 0.01:
                self.phase1 = "target_drop"
            return reach(eef, target, CLOSED, quat, yaw_now)
        return reach(eef, eef, OPEN, quat, yaw_now)
