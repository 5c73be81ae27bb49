"""What an image step costs against the bare physics step, in one run: for each task, one
`step` of the adapter with the encoders' two input cameras of the 12-view ring at 64² (RGB,
depth and segmentation, as evaluation renders them) at full mesh detail and at `--detail`,
against the same adapter without cameras (`views=0`: the physics and robosuite's low-dim
observation alone), the three stepped in turn through the same seeded random actions so that
they share the machine's load. Medians over `--steps` steps after a reset. Writes
benches/RESULTS-image-step.md.

    python benches/bench_image_step.py [--detail 0.1] [--tasks Lift,Can] [--steps 60]
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import time
from pathlib import Path

import numpy as np


def measure(task: str, detail: float, steps: int) -> str:
    from qsgf.envs import make_env

    envs = {
        "physics": make_env(f"robosuite:{task}", views=0),
        "full": make_env(f"robosuite:{task}", views=12, ring_subset=[0, 1], width=64, height=64),
        "detail": make_env(f"robosuite:{task}", views=12, ring_subset=[0, 1], width=64, height=64, mesh_detail=detail),
    }
    times = {name: [] for name in envs}
    rng = np.random.default_rng(0)
    try:
        for env in envs.values():
            env.reset(seed=1)
        for _ in range(steps):
            action = rng.uniform(-1, 1, envs["physics"].action_dim)
            for name, env in envs.items():  # in turn: the same load on each
                t0 = time.perf_counter()
                env.step(action)
                times[name].append(time.perf_counter() - t0)
    finally:
        for env in envs.values():
            env.close()
    ms = {name: 1e3 * float(np.median(t)) for name, t in times.items()}
    p = ms["physics"]
    return f"| {task} | {p:.1f} | {ms['full']:.1f} | {ms['full'] / p:.2f}x | {ms['detail']:.1f} | {ms['detail'] / p:.2f}x |"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--detail", type=float, default=0.1)
    ap.add_argument("--tasks", default="Lift,Can")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--note", default="", help="what else ran on the machine, for the record")
    ap.add_argument("--out", default=str(Path(__file__).with_name("RESULTS-image-step.md")))
    args = ap.parse_args()
    rows = [measure(task, args.detail, args.steps) for task in args.tasks.split(",")]
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    text = "\n".join(
        [
            "# An image step against the bare physics step",
            "",
            f"Written by `python benches/bench_image_step.py --detail {args.detail} --steps {args.steps}` at {commit}, "
            f"{time.strftime('%Y-%m-%d')}, {platform.machine()}, {os.cpu_count()} cores{'; ' + args.note if args.note else ''}.",
            "One adapter `step` (robosuite's 20 Hz control step and its observation), median over the steps; the three",
            "envs stepped in turn through the same random actions. Cameras: the encoders' two input cameras of the",
            "12-view ring at 64², RGB + depth + segmentation (two render passes, qsgf.envs.mujoco_camera).",
            "",
            f"| task | physics, ms | full detail, ms | ratio | detail {args.detail:g}, ms | ratio |",
            "|---|---:|---:|---:|---:|---:|",
            *rows,
            "",
        ]
    )
    Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
