"""PickPlaceCan: grasp the can, carry it over its bin and lower it in."""

from __future__ import annotations

import numpy as np

from qsgf.data.scripted.motion import CLOSED, OPEN, Grip, funnel, towards


class CanPolicy:
    """PickPlaceCan: towards the can through a funnel, closing on the way in (as LiftPolicy
    does, see there) -> up to carry height as soon as the fingers hold it -> over its bin
    compartment -> down -> open. The target compartment comes from the task
    (`target_bin_placements`), passed in as `target` by `make_policy`. Each phase hands over to
    the next before its target is reached, so that none ends at rest. It leaves the gripper's
    rotation alone (held straight down, the arm cannot reach the far compartments), so
    demonstration noise perturbs its translation commands only."""

    corrects_rotation = False

    def __init__(
        self,
        target: np.ndarray,
        hover: float = 0.1,
        funnel: float = 0.03,
        carry_z: float = 1.05,
        close_within: float = 0.015,
        approach_speed: float = 0.25,
    ):
        self.target, self.hover, self.funnel, self.carry_z = np.asarray(target, dtype=float), hover, funnel, carry_z
        self.approach_speed = approach_speed
        self.grip = Grip(close_within)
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
                return towards(
                    eef, funnel(eef, can, self.hover, self.funnel), gripper, min_speed=0.0 if self.grip.closing else self.approach_speed
                )
            self.phase = "up"
        if self.phase == "up":
            if eef[2] > self.carry_z - 0.03:
                self.phase = "over"
            return towards(eef, np.array([eef[0], eef[1], self.carry_z]), CLOSED)
        if self.phase == "over":
            target = np.array([drop[0], drop[1], self.carry_z])
            if np.linalg.norm((target - eef)[:2]) < 0.02:
                self.phase = "lower"
            return towards(eef, target, CLOSED)
        if self.phase == "lower":
            if np.linalg.norm(drop - eef) < 0.02:
                self.phase = "release"
            return towards(eef, drop, CLOSED)
        return towards(eef, drop, OPEN)
