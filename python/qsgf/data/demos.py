"""Demonstrations generated locally, no downloads.

ManiSkill3: its motion-planning solutions (mplib) run in a child process - mplib can crash
the interpreter, and a crash must not take the collection with it - and write trajectories
(seed, `pd_joint_pos` actions, simulator states). They are replayed through our adapter
state by state - the simulator is set to each recorded state and rendered with our cameras -
because re-simulating the actions from the first state alone diverges now and then (the PD
drives' targets are not part of the recorded state) and loses grasps. Tasks with a solver:
StackCube, PickCube, PlugCharger, PegInsertionSide (and PushCube, PullCube, LiftPegUpright).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MOTION_PLANNING_TASKS = {"StackCube", "PickCube", "PlugCharger", "PegInsertionSide", "PushCube", "PullCube", "LiftPegUpright"}


@dataclass
class Demo:
    seed: int
    actions: np.ndarray  # (T, A), pd_joint_pos
    states: dict  # {"actors": {name: (T + 1, 13)}, "articulations": {name: (T + 1, D)}}

    def state(self, t: int) -> dict:
        return {kind: {name: rows[t] for name, rows in items.items()} for kind, items in self.states.items()}


def generate_maniskill_demos(task: str, count: int, folder: Path, timeout_s: float = 3600) -> Path:
    """Runs ManiSkill's motion planner until `count` successful trajectories exist in
    `folder`/demos.h5 (reused if it already holds them)."""
    if task not in MOTION_PLANNING_TASKS:
        raise ValueError(f"ManiSkill has no motion-planning solution for {task}; tasks with one: {sorted(MOTION_PLANNING_TASKS)}")
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "demos.h5"
    if path.exists() and len(load_maniskill_demos(path)) >= count:
        return path
    # ManiSkill's recorder derives its .json name by replacing ".h5" anywhere in the path, so
    # it writes into a fresh temporary folder; the files are moved here when complete.
    with tempfile.TemporaryDirectory(prefix="qsgf-motionplanning-") as tmp:
        cmd = [
            sys.executable,
            "-m",
            "mani_skill.examples.motionplanning.panda.run",
            "-e",
            f"{task}-v1",
            "-n",
            str(count),
            "--only-count-success",
            "-b",
            "cpu",
            "--record-dir",
            tmp,
            "--traj-name",
            "demos",
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
        made = Path(tmp) / f"{task}-v1" / "motionplanning" / "demos.h5"
        if proc.returncode != 0 or not made.exists():
            tail = (proc.stdout + proc.stderr)[-2000:]
            raise RuntimeError(f"ManiSkill's motion planner failed for {task} (exit {proc.returncode}); its output ends with:\n{tail}")
        shutil.move(str(made.with_suffix(".json")), path.with_suffix(".json"))
        shutil.move(str(made), path)
    got = len(load_maniskill_demos(path))
    if got < count:
        raise RuntimeError(f"ManiSkill's motion planner wrote {got} of {count} demonstrations to {path}")
    return path


def load_maniskill_demos(path: Path) -> list[Demo]:
    import json

    import h5py

    meta = json.loads(path.with_suffix(".json").read_text())
    demos = []
    with h5py.File(path, "r") as f:
        for ep in meta["episodes"]:
            g = f[f"traj_{ep['episode_id']}"]
            states = g["env_states"]
            rows = {kind: {name: states[kind][name][()] for name in states[kind]} for kind in states}
            demos.append(Demo(seed=int(ep["episode_seed"]), actions=g["actions"][()], states=rows))
    return demos
