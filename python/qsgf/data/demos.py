"""Demonstrations generated locally, no downloads.

ManiSkill3: its motion-planning solutions (mplib) run in a child process - mplib can crash
the interpreter, and a crash must not take the collection with it - and write trajectories
of `pd_joint_pos` targets. ManiSkill's own converter (`mani_skill.trajectory.replay_trajectory`,
also a child process) re-simulates them closed loop in a delta controller (default
`pd_ee_delta_pos`, the mode of ManiSkill's behaviour-cloning examples) and keeps those that
still succeed. Absolute joint targets make poor labels for a policy: regressed from a state
that holds the current joints they feed back and run away; a delta controller's target is
computed from the current state each step, so a replay by stepping from the first state is
exact and the simulator computes its contacts (a grasp is registered, unlike in a replay that
sets each stored state).

`noisy_replay_label` makes the labels of DART-style replays (Laskey et al. 2017): the
demonstration is executed with noise on the arm's translation, and each step is labelled with
the command that returns the tool centre point to the demonstration's target for that step.
Tasks with a solver: StackCube, PickCube, PlugCharger, PegInsertionSide (and PushCube,
PullCube, LiftPegUpright).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from qsgf.envs.registry import SIMULATORS

MOTION_PLANNING_TASKS = {"StackCube", "PickCube", "PlugCharger", "PegInsertionSide", "PushCube", "PullCube", "LiftPegUpright"}
# Controllers ManiSkill's converter reaches from pd_joint_pos (Panda); noisy replays need the
# first three action entries to be the tool centre point's translation.
DEFAULT_CONTROL_MODE = SIMULATORS["maniskill"].control_mode
DEMO_CONTROL_MODES = ("pd_ee_delta_pos", "pd_ee_delta_pose", "pd_joint_delta_pos")
TRANSLATION_MODES = ("pd_ee_delta_pos", "pd_ee_delta_pose")


@dataclass
class Demo:
    seed: int
    actions: np.ndarray  # (T, A) in the converted control mode
    first_state: dict  # {"actors": {name: (13,)}, "articulations": {name: (D,)}}, as ManiSkill stores it
    tcp: np.ndarray  # (T + 1, 3) the tool centre point's world position along the demonstration


def noisy_replay_label(demo: Demo, t: int, tcp_now: np.ndarray, scale: float) -> np.ndarray:
    """The label of step `t` of a perturbed replay: the demonstration's gripper command and the
    translation that takes the tool centre point from `tcp_now` to where the demonstration's
    command at `t` aimed (tcp[t] + scale * action[t, :3]), in the controller's normalised units
    (`scale` metres per unit, ManiSkill's ee-delta default 0.1), clipped to [-1, 1]."""
    label = demo.actions[t].astype(np.float64).copy()
    target = demo.tcp[t] + scale * demo.actions[t, :3]
    label[:3] = np.clip((target - tcp_now) / scale, -1.0, 1.0)
    return label


def _run(cmd: list[str], what: str, timeout_s: float) -> None:
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    if proc.returncode != 0:
        tail = (proc.stdout + proc.stderr)[-2000:]
        raise RuntimeError(f"{what} failed (exit {proc.returncode}); its output ends with:\n{tail}")


def generate_maniskill_demos(
    task: str, count: int, folder: Path, control_mode: str = DEFAULT_CONTROL_MODE, timeout_s: float = 3600
) -> Path:
    """Runs ManiSkill's motion planner and converter until `count` successful trajectories in
    `control_mode` exist in `folder`/demos.{control_mode}.h5 (reused if it already holds them)."""
    if task not in MOTION_PLANNING_TASKS:
        raise ValueError(
            f"ManiSkill has no motion-planning solution for {task}, so no demonstrations of it can be made here "
            f"(--policy random collects its views); tasks with one: {sorted(MOTION_PLANNING_TASKS)}"
        )
    if control_mode not in DEMO_CONTROL_MODES:
        raise ValueError(f"control_mode: demonstrations convert to one of {DEMO_CONTROL_MODES}, got {control_mode!r}")
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"demos.{control_mode}.h5"
    if path.exists() and len(load_maniskill_demos(path)) >= count:
        return path
    planned = count + max(2, count // 5)  # spares: a few no longer succeed when converted or replayed
    # ManiSkill's recorder derives its .json name by replacing ".h5" anywhere in the path, so
    # both tools write into a fresh temporary folder; the result is moved here when complete.
    with tempfile.TemporaryDirectory(prefix="qsgf-motionplanning-") as tmp:
        _run(
            [sys.executable, "-m", "mani_skill.examples.motionplanning.panda.run", "-e", f"{task}-v1", "-n", str(planned)]
            + ["--only-count-success", "-b", "cpu", "--record-dir", tmp, "--traj-name", "demos"],
            f"ManiSkill's motion planner for {task}",
            timeout_s,
        )
        planned_path = Path(tmp) / f"{task}-v1" / "motionplanning" / "demos.h5"
        _run(
            [sys.executable, "-m", "mani_skill.trajectory.replay_trajectory", "--traj-path", str(planned_path), "--use-first-env-state"]
            + ["-c", control_mode, "-o", "state_dict", "--save-traj", "-b", "physx_cpu"],
            f"ManiSkill's conversion of the {task} demonstrations to {control_mode}",
            timeout_s,
        )
        made = planned_path.with_name(f"demos.state_dict.{control_mode}.physx_cpu.h5")
        if not made.exists():
            raise RuntimeError(f"ManiSkill's converter wrote no trajectories for {task} ({made.name} missing)")
        shutil.move(str(made.with_suffix(".json")), path.with_suffix(".json"))
        shutil.move(str(made), path)
    got = len(load_maniskill_demos(path))
    if got < count:
        raise RuntimeError(
            f"{got} of {planned} planned {task} demonstrations still succeed in {control_mode}, fewer than {count}: ask for fewer"
        )
    return path


def load_maniskill_demos(path: Path) -> list[Demo]:
    import h5py

    meta = json.loads(path.with_suffix(".json").read_text())
    demos = []
    with h5py.File(path, "r") as f:
        for ep in meta["episodes"]:
            g = f[f"traj_{ep['episode_id']}"]
            states = g["env_states"]
            first = {kind: {name: states[kind][name][0] for name in states[kind]} for kind in states}
            extra = g["obs"]["extra"]
            if "tcp_pose" not in extra:
                raise ValueError(f"{path}: the {meta['env_info']['env_id']} observations hold no tcp_pose")
            demos.append(Demo(int(ep["episode_seed"]), g["actions"][()], first, extra["tcp_pose"][:, :3].astype(np.float64)))
    return demos
