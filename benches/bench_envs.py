"""Steps per second of the simulator adapters against the raw simulators, in one run, with
2 cameras at 128x128 RGB + depth + segmentation; and the time to generate one scripted
demonstration of each robosuite task that has one. Writes benches/RESULTS-envs.md.

    python benches/bench_envs.py [--steps 30]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def steps_per_second(step, n: int) -> float:
    step()  # warm up
    t0 = time.perf_counter()
    for _ in range(n):
        step()
    return n / (time.perf_counter() - t0)


def robosuite_rows(n: int, size: int):
    import robosuite as suite

    from qsgf.envs import make_env

    cams = ["agentview", "frontview"]
    raw = suite.make(
        "Lift",
        robots="Panda",
        has_renderer=False,
        has_offscreen_renderer=True,
        use_camera_obs=True,
        camera_names=cams,
        camera_widths=size,
        camera_heights=size,
        camera_depths=True,
        camera_segmentations=[["element"]] * 2,
        hard_reset=False,
    )
    raw.sim.model.vis.quality.offsamples = 0
    raw.sim.model.mat_reflectance[:] = 0
    raw.reset()
    zero = np.zeros(7)
    raw_sps = steps_per_second(lambda: raw.step(zero), n)
    raw.close()
    env = make_env("robosuite:Lift", width=size, height=size)
    env.reset(seed=0)
    ours_sps = steps_per_second(lambda: env.step(zero), n)
    env.close()
    return raw_sps, ours_sps


def scripted_demo(task: str, size: int) -> tuple[float, int, bool]:
    """Seconds and steps of one scripted demonstration (seed 1) until robosuite's success or
    the end of the episode (the adapter's horizon)."""
    from qsgf.data.scripted import make_policy
    from qsgf.envs import make_env

    env = make_env(task, width=size, height=size)
    policy = make_policy(env)
    t0 = time.perf_counter()
    env.reset(seed=1)
    policy.reset()
    steps, success, ended = 0, False, False
    while not (success or ended):
        _, _, terminated, truncated, info = env.step(policy(env.privileged_state()))
        steps, success, ended = steps + 1, info["success"], terminated or truncated
    seconds = time.perf_counter() - t0
    env.close()
    return seconds, steps, success


def maniskill_rows(n: int, size: int):
    from qsgf.envs import make_env

    env = make_env("maniskill:StackCube", width=size, height=size, views=2)
    env.reset(seed=0)
    action = np.zeros(env.action_dim, dtype=np.float32)
    raw_sps = steps_per_second(lambda: env._env.step(action[None]), n)
    ours_sps = steps_per_second(lambda: env.step(action), n)
    env.close()
    return raw_sps, ours_sps


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--out", default=str(ROOT / "benches" / "RESULTS-envs.md"))
    args = ap.parse_args()
    rs_raw, rs_ours = robosuite_rows(args.steps, args.size)
    demos = {
        task: scripted_demo(f"robosuite:{task}", args.size) for task in ("Lift", "PickPlaceCan", "NutAssemblySquare", "TwoArmTransport")
    }
    ms_raw, ms_ours = maniskill_rows(args.steps, args.size)
    lines = [
        "# Simulator adapter benchmark",
        "",
        f"Written by `python benches/bench_envs.py --steps {args.steps} --size {args.size}` on {time.strftime('%Y-%m-%d')}, "
        f"{platform.machine()}, {os.cpu_count()} cores; 2 cameras at {args.size}² with RGB, depth and segmentation.",
        "",
        "| simulator | raw simulator steps/s | qsgf adapter steps/s | ratio |",
        "|---|---:|---:|---:|",
        f"| robosuite Lift (raw: robosuite's camera observations) | {rs_raw:.1f} | {rs_ours:.1f} | {rs_ours / rs_raw:.2f} |",
        f"| ManiSkill3 StackCube (raw: the env's own step, same cameras) | {ms_raw:.1f} | {ms_ours:.1f} | {ms_ours / ms_raw:.2f} |",
        "",
        "The robosuite adapter renders with mujoco.Renderer instead of robosuite's cameras (for exact metric depth);",
        "the ManiSkill adapter adds only the conversion to numpy, metres and OpenCV poses.",
        "",
        "Scripted demonstrations (seed 1, the cameras rendered every step):",
        "",
        "| task | seconds | steps | success |",
        "|---|---:|---:|---|",
        *(f"| robosuite {task} | {s:.1f} | {n} | {'yes' if ok else 'no'} |" for task, (s, n, ok) in demos.items()),
        "",
    ]
    text = "\n".join(lines)
    print(text)
    Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
