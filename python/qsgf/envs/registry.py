"""The simulator registry: an env id "simulator:Task" names a `Simulator`, the record of what
the rest of the package asks of a simulator (robomimic's config_factory habit: an entry owns
its kind). Adding a simulator is one adapter module and one entry here; no caller tests a
simulator's name.

Each factory imports its simulator's adapter when it is called, so a simulator that is not
installed costs nothing until a task of it is asked for.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Callable

from qsgf.envs.base import EnvAdapter


def _robosuite(task: str, **options) -> EnvAdapter:
    from qsgf.envs.robosuite_adapter import RobosuiteAdapter

    return RobosuiteAdapter(task, **options)


def _maniskill(task: str, **options) -> EnvAdapter:
    from qsgf.envs.maniskill_adapter import ManiSkillAdapter

    return ManiSkillAdapter(task, **options)


@dataclass(frozen=True)
class Simulator:
    """One simulator's traits.

    make: task name, adapter options -> adapter; tasks_module: the adapter module whose TASKS,
    ALIASES (and NOT_IN_MANISKILL3, tasks it explains) name its tasks, read without starting it;
    demonstrator: the `qsgf collect --policy` that records its demonstrations; online_rl: its
    tasks are learnt online (DAPG, the paper's Table I) rather than offline from data (BCQ, IQL,
    IRIS, Table II); named_cameras: two views mean its own named cameras unless a ring is asked
    for; control_mode: the controller the grid gives its RL runs ("" = the task's own);
    controllers: its tasks take a controller (`control_mode`) at all (robosuite's are fixed);
    mesh_detail: its robot's visual meshes can be simplified (`mesh_detail` < 1); robomimic: its
    datasets export to and re-render from robomimic's layout, and store the object pose's layout
    the linear probe reads; batched: many envs simulate together on a GPU (DAPG, `qsgf eval`);
    wrist_camera: its robot has a camera on the gripper, ring position `views` (`wrist`)."""

    name: str
    make: Callable[..., EnvAdapter]
    tasks_module: str
    demonstrator: str
    online_rl: bool
    named_cameras: bool
    control_mode: str
    controllers: bool
    mesh_detail: bool
    robomimic: bool
    batched: bool
    wrist_camera: bool

    def task(self, env_id: str) -> str:
        """The task name of an env id of this simulator ("maniskill:StackCube-v1" -> "StackCube")."""
        return env_id.partition(":")[2].removesuffix("-v1")

    def task_names(self, runnable: bool = False) -> set[str]:
        """The task names the adapter recognises (aliases, and tasks it explains when asked
        for, included; `runnable`: those it can make)."""
        adapter = importlib.import_module(self.tasks_module)
        explained = set() if runnable else set(getattr(adapter, "NOT_IN_MANISKILL3", ()))
        return set(adapter.TASKS) | set(adapter.ALIASES) | explained


SIMULATORS: dict[str, Simulator] = {
    "robosuite": Simulator(
        "robosuite",
        _robosuite,
        "qsgf.envs.robosuite_adapter",
        demonstrator="scripted",
        online_rl=False,
        named_cameras=True,
        control_mode="",
        controllers=False,
        mesh_detail=True,
        robomimic=True,
        batched=False,
        wrist_camera=True,
    ),
    "maniskill": Simulator(
        "maniskill",
        _maniskill,
        "qsgf.envs.maniskill_adapter",
        demonstrator="demo",
        online_rl=True,
        named_cameras=False,
        control_mode="pd_ee_delta_pos",  # the paper's DAPG runs' controller (ManiSkill2-Learn's)
        controllers=True,
        mesh_detail=False,
        robomimic=False,
        batched=True,
        wrist_camera=False,
    ),
}


def simulator(env_id: str) -> Simulator:
    """The simulator of an env id ("robosuite:Lift" -> robosuite's); a one-line error naming the
    id when it is not "simulator:Task" with a registered simulator."""
    name, _, task = env_id.partition(":")
    if name not in SIMULATORS or not task:
        raise ValueError(f"unknown env id {env_id!r}: use 'simulator:Task' with simulator one of {sorted(SIMULATORS)}")
    return SIMULATORS[name]


def check_task(env_id: str, what: str) -> Simulator:
    """The simulator of `env_id` when it names one of its tasks, else a one-line error naming
    `what` (the key or flag that gave the id) and the known tasks."""
    try:
        sim = simulator(env_id)
    except ValueError as err:
        raise ValueError(f"{what}: {err}") from None
    if sim.task(env_id) not in sim.task_names():
        raise ValueError(f"{what}: unknown {sim.name} task {sim.task(env_id)!r} in {env_id!r}; known: {sorted(sim.task_names())}")
    return sim


def check_control_mode(env_id: str, control_mode: str, what: str) -> None:
    """Refuses, in one line naming `what`, a controller for a simulator whose tasks take none."""
    sim = simulator(env_id)
    if control_mode and not sim.controllers:
        raise ValueError(
            f"{what}: {sim.name} tasks take no controller ({env_id!r} acts through its own), got {control_mode!r}; leave it out"
        )


def make_env(env_id: str, **options) -> EnvAdapter:
    """The adapter of `env_id`, e.g. "robosuite:Lift" or "maniskill:StackCube"; `options` go to
    the adapter (views, width, height, horizon, ...)."""
    sim = simulator(env_id)
    return sim.make(sim.task(env_id), **options)
