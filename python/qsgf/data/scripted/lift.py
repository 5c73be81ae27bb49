"""Lift: grasp the cube from above and raise it."""

from __future__ import annotations

import numpy as np

from qsgf.data.scripted.motion import CLOSED, OPEN, Grip, funnel, reach, yaw_of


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
    corrected as noise on its translation commands is.

    Recoveries: whenever the fingers close on nothing (their gap under `empty_gap`), it opens
    them while rising towards `hover` above where it missed, and once they are open approaches
    the cube again. `reset(miss=offset)` makes the first grasp miss on purpose, aimed `offset`
    (horizontal, metres) beside the cube. These are the states a learned policy reaches after
    its own missed grasp, which demonstrations that never miss do not show."""

    corrects_rotation = True
    supports_recovery = True
    miss_distance = (0.025, 0.035)  # metres beside the cube's centre that a missed grasp is aimed

    def __init__(
        self,
        hover: float = 0.08,
        funnel: float = 0.03,
        grasp_height: float = 0.01,
        close_within: float = 0.015,
        approach_speed: float = 0.25,
        empty_gap: float = 0.02,
        open_gap: float = 0.07,
    ):
        self.hover, self.funnel, self.grasp_height, self.approach_speed = hover, funnel, grasp_height, approach_speed
        self.empty_gap, self.open_gap = empty_gap, open_gap
        self.grip = Grip(close_within)
        self.reset()

    def reset(self, miss: np.ndarray | None = None) -> None:
        """A new episode; `miss`: the horizontal offset (x, y) of a first grasp that misses."""
        self.grip.reset()
        self.lift_target, self.heading, self.reopen_at = None, None, None
        self.miss = None if miss is None else np.array([miss[0], miss[1], 0.0])

    def __call__(self, state: dict[str, np.ndarray]) -> np.ndarray:
        eef, cube, quat = state["robot0_eef_pos"], state["cube_pos"], state["robot0_eef_quat"]
        self.heading = yaw_of(quat) if self.heading is None else self.heading  # held pointing down at its start heading
        qpos = state["robot0_gripper_qpos"]
        if self.reopen_at is not None:  # after the miss: open while rising, until the fingers are open
            if float(qpos[0] - qpos[1]) < self.open_gap:
                return reach(eef, self.reopen_at, OPEN, quat, self.heading)
            self.reopen_at = None
        if self.lift_target is None:
            grasp = cube + [0.0, 0.0, self.grasp_height] + (self.miss if self.miss is not None else 0.0)
            gripper, held = self.grip(float(np.linalg.norm(grasp - eef)), qpos)
            if not held:
                speed = 0.0 if self.grip.closing else self.approach_speed
                return reach(eef, funnel(eef, grasp, self.hover, self.funnel), gripper, quat, self.heading, speed)
            if float(qpos[0] - qpos[1]) < self.empty_gap:  # closed on nothing
                self.miss, self.reopen_at = None, eef + [0.0, 0.0, self.hover]
                self.grip.reset()
                return reach(eef, self.reopen_at, OPEN, quat, self.heading)
            self.lift_target = eef + [0.0, 0.0, 0.2]
        return reach(eef, self.lift_target, CLOSED, quat, self.heading)
