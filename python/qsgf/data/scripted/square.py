"""NutAssemblySquare: grasp the square nut by its handle and drop it over the square peg."""

from __future__ import annotations

import numpy as np

from qsgf.data.scripted.motion import CLOSED, OPEN, reach, wrap, yaw_of


def _square_grasp(nut_yaw: float) -> tuple[float, float]:
    """The gripper heading to grasp the square nut's handle with, and the nut heading to set
    it on the peg with (handle pointing back at the robot, pi, or sideways, +-pi/2: with the
    handle pointing away, 0, the arm cannot reach over the peg). The fingers close across the
    handle whichever way round the gripper holds it; of all pairs the one is taken that keeps
    the gripper's heading closest to its start (0) both at the grasp and after the nut's turn:
    turning the hand more than about pi/2 drives the OSC arm into its joint limits."""
    best = None
    for placed in (np.pi, np.pi / 2, -np.pi / 2):
        turn = wrap(placed - nut_yaw)
        for grasp in (wrap(nut_yaw, np.pi), wrap(nut_yaw, np.pi) + np.pi, wrap(nut_yaw, np.pi) - np.pi):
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

    def __init__(
        self,
        peg: np.ndarray,
        handle_offset: float,
        grasp_out: float = 0.01,
        hover: float = 0.06,
        carry_z: float = 1.05,
        release_z: float = 0.9,
        close_steps: int = 8,
    ):
        self.peg, self.grasp_offset = np.asarray(peg, dtype=float), handle_offset + grasp_out
        self.hover, self.carry_z, self.release_z, self.close_steps = hover, carry_z, release_z, close_steps
        self.reset()

    def reset(self) -> None:
        self.phase, self.count, self.placed_yaw = "above", 0, np.pi

    def __call__(self, state: dict[str, np.ndarray]) -> np.ndarray:
        eef, eef_quat = state["robot0_eef_pos"], state["robot0_eef_quat"]
        nut, nut_yaw, gripper_yaw = state["SquareNut_pos"], yaw_of(state["SquareNut_quat"]), yaw_of(eef_quat)
        if self.phase in ("above", "down", "close"):
            yaw, self.placed_yaw = _square_grasp(nut_yaw)
            handle = nut + self.grasp_offset * np.array([np.cos(nut_yaw), np.sin(nut_yaw), 0.0])
            if self.phase == "above":
                target = handle + [0.0, 0.0, self.hover]
                if np.linalg.norm(target - eef) < 0.01 and abs(wrap(yaw - gripper_yaw)) < 0.03:
                    self.phase = "down"
                return reach(eef, target, OPEN, eef_quat, yaw)
            if self.phase == "down":
                self.count += 1
                if np.linalg.norm(handle - eef) < 0.006 or self.count > 25:
                    self.phase, self.count = "close", 0
                return reach(eef, handle, OPEN, eef_quat, yaw)
            self.count += 1
            if self.count >= self.close_steps:
                self.phase = "up"
            return reach(eef, eef, CLOSED, eef_quat, yaw)
        # Carrying, the nut turns with the gripper: turn the gripper by what the nut still lacks.
        turn = wrap(self.placed_yaw - nut_yaw)
        yaw = gripper_yaw + turn
        over_peg = eef + [self.peg[0] - nut[0], self.peg[1] - nut[1], 0.0]
        if self.phase == "up":
            target = np.array([eef[0], eef[1], self.carry_z])
            if abs(eef[2] - self.carry_z) < 0.02:
                self.phase = "over"
            return reach(eef, target, CLOSED, eef_quat, gripper_yaw)
        if self.phase == "over":
            if nut[2] < self.carry_z - 0.1:  # the grasp missed: try again
                self.phase, self.count = "above", 0
            target = np.array([over_peg[0], over_peg[1], self.carry_z])
            if np.linalg.norm(nut[:2] - self.peg[:2]) < 0.004 and abs(turn) < 0.03:
                self.phase = "lower"
            return reach(eef, target, CLOSED, eef_quat, yaw)
        if self.phase == "lower":
            # Aimed below the release height: the nut may rub on the peg on its way down.
            target = np.array([over_peg[0], over_peg[1], eef[2] + self.release_z - 0.02 - nut[2]])
            if nut[2] < self.release_z:
                self.phase = "release"
            return reach(eef, target, CLOSED, eef_quat, yaw)
        return reach(eef, eef + [0.0, 0.0, 0.05], OPEN, eef_quat, gripper_yaw)
