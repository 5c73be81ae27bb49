"""Rendering at a level of detail (qsgf.envs.mesh_detail) against every mesh, in one run: for
each task, the encoders' two input cameras of the 12-view ring at 64², full detail and a twin
at `--detail`, the same states (4 resets, each stepped k x 5 random actions); the images' worst
rgb mean abs error, segmentation agreement and median depth error over the states, and the
median time of one `observe_state` on each side, with the ratio. Writes
benches/RESULTS-mesh-detail.md.

    python benches/bench_mesh_detail.py [--detail 0.1] [--tasks Lift,Can,Square]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def measure(task: str, detail: float, repeats: int = 5) -> str:
    from qsgf.envs import make_env

    full = make_env(f"robosuite:{task}", views=12, ring_subset=[0, 1], width=64, height=64)
    lod = make_env(f"robosuite:{task}", views=12, ring_subset=[0, 1], width=64, height=64, mesh_detail=detail)
    rng = np.random.default_rng(0)
    errors, agreements, depths, t_full, t_lod = [], [], [], [], []
    try:
        for k in range(4):
            a, b = full.reset(seed=k), lod.reset(seed=k)
            for _ in range(k * 5):
                action = rng.uniform(-1, 1, full.action_dim)
                a, *_ = full.step(action)
                b, *_ = lod.step(action)
            errors.append(np.abs(a.rgb.astype(float) - b.rgb.astype(float)).mean())
            agreements.append((a.segmentation == b.segmentation).mean())
            depths.append(np.median(np.abs(a.depth - b.depth)))
            state = full.sim_state()
            for env, times in ((full, t_full), (lod, t_lod)):  # alternating, so that both see the same load
                t0 = time.perf_counter()
                for _ in range(repeats):
                    env.observe_state(state)
                times.append((time.perf_counter() - t0) / repeats)
    finally:
        full.close()
        lod.close()
    tf, tl = np.median(t_full) * 1e3, np.median(t_lod) * 1e3
    return f"| {task} | {max(errors):.2f} | {min(agreements):.4f} | {max(depths):.1e} | {tf:.1f} | {tl:.1f} | {tf / tl:.2f}x |"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--detail", type=float, default=0.1)
    ap.add_argument("--tasks", default="Lift,Can,Square")
    ap.add_argument("--out", default=str(Path(__file__).with_name("RESULTS-mesh-detail.md")))
    args = ap.parse_args()
    rows = [measure(task, args.detail) for task in args.tasks.split(",")]
    text = "\n".join(
        [
            "# Rendering at a level of detail",
            "",
            f"Written by `python benches/bench_mesh_detail.py --detail {args.detail}`: two 64² ring views "
            "(the encoders' inputs), full detail beside the twin whose robot visual meshes keep "
            f"{args.detail:g} of their faces (at least 400 each); 4 states per task. Times: median of one `observe_state`, "
            "both sides alternating in one process.",
            "",
            "| task | rgb mean abs error (/255, worst state) | segmentation agreement (worst) | depth median abs error (m) | full ms | twin ms | ratio |",
            "|---|---:|---:|---:|---:|---:|---:|",
            *rows,
            "",
        ]
    )
    Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
