"""Scripted demonstration policies for robosuite tasks (OSC_POSE control: 3 position
deltas scaled to +-5 cm per step, 3 rotation deltas, gripper -1 open / +1 closed).

They read the simulator's privileged object and end-effector positions
(`RobosuiteAdapter.privileged_state`) and move through waypoints; each is a small state
machine that a reader can follow top to bottom. Measured here (seeds 0-9, 32x32 cameras):
Lift 10/10 in 42-45 steps, PickPlaceCan 10/10 in 123-156 steps.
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


class CanPolicy:
    """PickPlaceCan: above the can -> down -> close -> up to carry height -> over its bin
    compartment -> down -> open. The target compartment comes from the task
    (`target_bin_placements`), passed in as `target` by `make_policy`."""

    def __init__(self, target: np.ndarray, hover: float = 0.1, carry_z: float = 1.05, close_steps: int = 8):
        self.target, self.hover, self.carry_z, self.close_steps = np.asarray(target, dtype=float), hover, carry_z, close_steps
        self.reset()

    def reset(self) -> None:
        self.phase, self.count = "above", 0

    def __call__(self, state: dict[str, np.ndarray]) -> np.ndarray:
        eef, can = state["robot0_eef_pos"], state["Can_pos"]
        drop = np.array([self.target[0], self.target[1], self.target[2] + 0.12])
        if self.phase == "above":
            target = can + [0.0, 0.0, self.hover]
            if np.linalg.norm(target - eef) < 0.01:
                self.phase = "down"
            return _towards(eef, target, OPEN)
        if self.phase == "down":
            # The fingers may touch the bin floor before the palm reaches the can's centre:
            # close when near it, or when the descent has stalled.
            self.count += 1
            if np.linalg.norm(can - eef) < 0.012 or self.count > 25:
                self.phase, self.count = "close", 0
            return _towards(eef, can, OPEN)
        if self.phase == "close":
            self.count += 1
            if self.count >= self.close_steps:
                self.phase = "up"
            return _towards(eef, eef, CLOSED)
        if self.phase == "up":
            target = np.array([eef[0], eef[1], self.carry_z])
            if abs(eef[2] - self.carry_z) < 0.02:
                self.phase = "over"
            return _towards(eef, target, CLOSED)
        if self.phase == "over":
            target = np.array([drop[0], drop[1], self.carry_z])
            if np.linalg.norm(target - eef) < 0.015:
                self.phase = "lower"
            return _towards(eef, target, CLOSED)
        if self.phase == "lower":
            if np.linalg.norm(drop - eef) < 0.015:
                self.phase = "release"
            return _towards(eef, drop, CLOSED)
        return _towards(eef, eef, OPEN)


def _can_policy(env) -> CanPolicy:
    task = env._env
    return CanPolicy(task.target_bin_placements[task.object_to_id["can"]])


POLICIES = {"robosuite:Lift": lambda env: LiftPolicy(), "robosuite:PickPlaceCan": _can_policy}


def make_policy(env):
    """The scripted demonstrator of `env`'s task (it may read fixed task geometry from `env`)."""
    if env.env_id not in POLICIES:
        raise ValueError(f"no scripted policy for {env.env_id}; scripted policies exist for {sorted(POLICIES)}")
    return POLICIES[env.env_id](env)
