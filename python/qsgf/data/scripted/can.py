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
    demonstration noise perturbs its translation commands only.

    Recoveries, as LiftPolicy's: whenever the fingers close on nothing (their gap under
    `empty_gap`), it opens them while rising `hover` above where it missed, and once they are
    open approaches the can again. `reset(miss=offset)` aims the first grasp `offset`
    (horizontal, metres) beside the can's centre, as far as a learned policy's missed grasps
    land (`miss_distance`: 26-80 mm for the image rows, docs/RESULTS.md)."""

    corrects_rotation = False
    supports_recovery = True
    miss_distance = (0.045, 0.06)  # metres beside the can's centre (its radius is 33 mm) that a missed grasp is aimed

    def __init__(
        self,
        target: np.ndarray,
        hover: float = 0.1,
        funnel: float = 0.03,
        carry_z: float = 1.05,
        close_within: float = 0.015,
        approach_speed: float = 0.25,
        empty_gap: float = 0.02,
        open_gap: float = 0.07,
    ):
        self.target, self.hover, self.funnel, self.carry_z = np.asarray(target, dtype=float), hover, funnel, carry_z
        self.approach_speed, self.empty_gap, self.open_gap = approach_speed, empty_gap, open_gap
        self.grip = Grip(close_within)
        self.reset()

    def reset(self, miss: np.ndarray | None = None) -> None:
        """A new episode; `miss`: the horizontal offset (x, y) of a first grasp that misses."""
        self.grip.reset()
        self.phase, self.count, self.reopen_at = "reach", 0, None
        self.miss = np.zeros(3) if miss is None else np.array([miss[0], miss[1], 0.0])

    def __call__(self, state: dict[str, np.ndarray]) -> np.ndarray:
        eef, can, qpos = state["robot0_eef_pos"], state["Can_pos"], state["robot0_gripper_qpos"]

        drop = np.array([self.target[0], self.target[1], self.target[2] + 0.12])
        if self.reopen_at is not None:  # after a miss: open while rising, until the fingers are open
            if float(qpos[0] - qpos[1]) < self.open_gap:
                return towards(eef, self.reopen_at, OPEN)
            self.reopen_at = None
        if self.phase == "reach":
            grasp = can + self.miss
            # The fingers may touch the bin floor (or the can, beside it) before the palm
            # reaches the grasp point: start closing when the descent has stalled over it, too.
            self.count += float(np.linalg.norm((grasp - eef)[:2])) < 0.01
            distance = 0.0 if self.count > 25 else float(np.linalg.norm(grasp - eef))
            gripper, held = self.grip(distance, qpos)
            if not held:
                return towards(
                    eef, funnel(eef, grasp, self.hover, self.funnel), gripper, min_speed=0.0 if self.grip.closing else self.approach_speed
                )
            if float(qpos[0] - qpos[1]) < self.empty_gap:  # closed on nothing
                self.miss, self.count, self.reopen_at = np.zeros(3), 0, eef + [0.0, 0.0, self.hover]
                self.grip.reset()
                return towards(eef, self.reopen_at, OPEN)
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
