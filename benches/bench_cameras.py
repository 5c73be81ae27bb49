"""MuJoCo camera cost with llvmpipe's rasterizer threads (LP_NUM_THREADS) against none.

Each setting runs in its own process (llvmpipe reads the variable when the first GL context is
made), alternating, `--rounds` times; each process renders one view of Lift's ring, Lift's
named cameras and Can's ring 10 times at 64 x 64 and checks its images against the first
process's, to the bit. Prints a Markdown table of the medians and their ratio.

    python benches/bench_cameras.py --rounds 3
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

SCENES = [
    ("Lift ring", "Lift", {"views": 12, "ring_subset": [0, 1]}),
    ("Lift named", "Lift", {}),
    ("Can ring", "PickPlaceCan", {"views": 12}),
]


def child(out: str) -> None:
    from qsgf.envs.robosuite_adapter import RobosuiteAdapter

    times, images = {}, []
    for label, task, options in SCENES:
        env = RobosuiteAdapter(task, width=64, height=64, **options)
        env.reset(seed=3)
        data = env._env.sim.data._data
        images += [a for c, _ in env._cameras for a in env._camera.render(data, c, env._scene_option)]
        start = time.perf_counter()
        for _ in range(10):
            env._camera.render(data, env._cameras[0][0], env._scene_option)
        times[label] = (time.perf_counter() - start) / 10 * 1000
        env.close()
    np.savez(out, *images)
    print(json.dumps(times))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", default="2", help="LP_NUM_THREADS of the reference (default 2: this machine's cores)")
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        child(args.child)
        return 0
    runs: dict[str, list[dict]] = {args.threads: [], "0": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for lp in runs:
                env = {**os.environ, "LP_NUM_THREADS": lp}
                out = subprocess.run(
                    [sys.executable, __file__, "--child", f"{tmp}/{lp}-{r}.npz"], env=env, capture_output=True, text=True, check=True
                )
                runs[lp].append(json.loads(out.stdout.strip().splitlines()[-1]))
        first = np.load(f"{tmp}/{args.threads}-0.npz")
        same = all(
            np.array_equal(first[k], np.load(f"{tmp}/{lp}-{r}.npz")[k]) for lp in runs for r in range(args.rounds) for k in first.files
        )
    print(f"| scene (one 64x64 view: RGB, depth, ids) | LP_NUM_THREADS={args.threads}, ms | LP_NUM_THREADS=0, ms | ratio |")
    print("|---|---:|---:|---:|")
    for label, _, _ in SCENES:
        a = float(np.median([t[label] for t in runs[args.threads]]))
        b = float(np.median([t[label] for t in runs["0"]]))
        print(f"| {label} | {a:.1f} | {b:.1f} | {a / b:.2f}x |")
    print(f"\nImages identical across all {2 * args.rounds} processes: {same}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
