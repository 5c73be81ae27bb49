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

Modules: `motion` (the shared motions), one per task (`lift`, `can`, `square`, `transport`);
here the registry `POLICIES` (env id -> the demonstrator's class and a factory reading the
task's fixed geometry from the adapter's `task`).
"""

from __future__ import annotations

from qsgf.data.scripted.can import CanPolicy
from qsgf.data.scripted.lift import LiftPolicy
from qsgf.data.scripted.square import SquarePolicy
from qsgf.data.scripted.transport import TransportPolicy


def _transport_policy(env) -> TransportPolicy:
    sim = env.task.sim
    roots = [r.robot_model.root_body for r in env.task.robots]
    return TransportPolicy([sim.data.body_xmat[sim.model.body_name2id(b)].reshape(3, 3).copy() for b in roots])


def _square_policy(env) -> SquarePolicy:
    task = env.task
    sim = task.sim
    handle = sim.model.site_pos[task.object_site_ids[task.nut_id]]
    return SquarePolicy(sim.data.body_xpos[task.peg1_body_id].copy(), float(handle[0]))


def _can_policy(env) -> CanPolicy:
    task = env.task
    return CanPolicy(task.target_bin_placements[task.object_to_id["can"]])


POLICIES = {
    "robosuite:Lift": (LiftPolicy, lambda env: LiftPolicy()),
    "robosuite:PickPlaceCan": (CanPolicy, _can_policy),
    "robosuite:NutAssemblySquare": (SquarePolicy, _square_policy),
    "robosuite:TwoArmTransport": (TransportPolicy, _transport_policy),
}


def recovers(env_id: str) -> bool:
    """Whether the scripted demonstrator of `env_id` ("robosuite:Can" or "robosuite:PickPlaceCan")
    makes recovery episodes (`supports_recovery`: a first grasp aimed beside the object, then
    caught again)."""
    from qsgf.envs.robosuite_adapter import ALIASES

    simulator, _, task = env_id.partition(":")
    entry = POLICIES.get(f"{simulator}:{ALIASES.get(task, task)}")
    return entry is not None and getattr(entry[0], "supports_recovery", False)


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
    return POLICIES[env.env_id][1](env)
