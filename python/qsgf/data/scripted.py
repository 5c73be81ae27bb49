"""Scripted demonstration policies for robosuite tasks (OSC_POSE control: 3 position
deltas scaled to +-5 cm per step, 3 rotation deltas, gripper -1 open / +1 closed).

They read the simulator's privileged object and end-effector positions
(`RobosuiteAdapter.privileged_state`) and move through waypoints; each is a small state
machine that a reader can follow top to bottom. Measured success rates are in the docs.
"""

from __future__ import annotations

import numpy as np

OPEN, CLOSED = -1.0, 1.0


def _towards(eef: np.ndarray, target: np.ndarray, gripper: float, gain: float = 12.0) -> np.ndarray:
    action = np.zeros(7)
    action[:3] = np.clip((target - eef) * gain, -1.0, 1.0)
    action[6] = gripper
    return action


class LiftPolicy:
    """Lift: above the cube -> down to it -> close -> up by 20 cm."""

    def __init__(self, hover: float = 0.08, grasp_depth: float = 0.0, close_steps: int = 8):
        self.hover, self.grasp_depth, self.close_steps = hover, grasp_depth, close_steps
        self.reset()

    def reset(self) -> None:
        self.phase, self.count, self.lift_target = "above", 0, None

    def __call__(self, state: dict[str, np.ndarray]) -> np.ndarray:
        eef, cube = state["robot0_eef_pos"], state["cube_pos"]
        if self.phase == "above":
            target = cube + [0.0, 0.0, self.hover]
            if np.linalg.norm(target - eef) < 0.01:
                self.phase = "down"
            return _towards(eef, target, OPEN)
        if self.phase == "down":
            target = cube + [0.0, 0.0, self.grasp_depth]
            if np.linalg.norm(target - eef) < 0.006:
                self.phase = "close"
            return _towards(eef, target, OPEN)
        if self.phase == "close":
            self.count += 1
            if self.count >= self.close_steps:
                self.phase, self.lift_target = "lift", eef + [0.0, 0.0, 0.2]
            return _towards(eef, eef, CLOSED)
        return _towards(eef, self.lift_target, CLOSED)


POLICIES = {"robosuite:Lift": LiftPolicy}


def make_policy(env_id: str):
    if env_id not in POLICIES:
        raise ValueError(f"no scripted policy for {env_id}; scripted policies exist for {sorted(POLICIES)}")
    return POLICIES[env_id]()
