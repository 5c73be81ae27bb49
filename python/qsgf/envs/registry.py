"""The simulator registry: an env id "simulator:Task" names an adapter.

A name -> factory mapping, the shape of every registry in the package; each factory imports
its simulator's adapter when it is called, so a simulator that is not installed costs nothing
until a task of it is asked for.
"""

from __future__ import annotations

from typing import Callable

from qsgf.envs.base import EnvAdapter


def _robosuite(task: str, **options) -> EnvAdapter:
    from qsgf.envs.robosuite_adapter import RobosuiteAdapter

    return RobosuiteAdapter(task, **options)


def _maniskill(task: str, **options) -> EnvAdapter:
    from qsgf.envs.maniskill_adapter import ManiSkillAdapter

    return ManiSkillAdapter(task.removesuffix("-v1"), **options)  # ManiSkill's own "StackCube-v1" too


SIMULATORS: dict[str, Callable[..., EnvAdapter]] = {"robosuite": _robosuite, "maniskill": _maniskill}


def simulator_of(env_id: str) -> str:
    """The simulator part of an env id ("robosuite:Lift" -> "robosuite"); a one-line error
    naming the id when it is not "simulator:Task" with a registered simulator."""
    simulator, _, task = env_id.partition(":")
    if simulator not in SIMULATORS or not task:
        raise ValueError(f"unknown env id {env_id!r}: use 'simulator:Task' with simulator one of {sorted(SIMULATORS)}")
    return simulator


def task_names(simulator: str, runnable: bool = False) -> set[str]:
    """The task names `simulator`'s adapter recognises (aliases, and ManiSkill2-only tasks it
    explains when asked for, included; `runnable`: those it can make), read without starting it."""
    if simulator == "robosuite":
        from qsgf.envs import robosuite_adapter as adapter
    elif simulator == "maniskill":
        from qsgf.envs import maniskill_adapter as adapter
    else:
        raise ValueError(f"unknown simulator {simulator!r}; known: {sorted(SIMULATORS)}")
    explained = set() if runnable else set(getattr(adapter, "NOT_IN_MANISKILL3", ()))
    return set(adapter.TASKS) | set(adapter.ALIASES) | explained


def make_env(env_id: str, **options) -> EnvAdapter:
    """The adapter of `env_id`, e.g. "robosuite:Lift" or "maniskill:StackCube"; `options` go to
    the adapter (views, width, height, horizon, ...)."""
    simulator = simulator_of(env_id)
    return SIMULATORS[simulator](env_id.partition(":")[2], **options)
