"""Wall time of `qsgf collect` in one process against `--workers N`, on the two datasets of the
cpu-small grid's Lift (configs/experiment-cpu-small.toml): the pretraining views (12 ring
cameras, first attempts kept) and the RL data (the 2 input cameras, noisy scripted episodes, a
quarter of them recovering from a missed grasp), each at 64x64, fewer episodes than the grid
asks. The settings alternate over the rounds, and every file is checked to hold the same
episodes. Prints a markdown table (benches/RESULTS-envs.md keeps it).

    python benches/bench_collect.py [--episodes 8] [--workers 2] [--rounds 2]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from qsgf.data import MultiViewDataset  # noqa: E402
from qsgf.data.collect import CollectConfig, collect  # noqa: E402


def datasets(episodes: int) -> dict[str, CollectConfig]:
    """The grid's two Lift collections (qsgf.experiments.stages.stage_data, stage_rl_data) at `episodes` episodes."""
    common = {"env": "robosuite:Lift", "width": 64, "height": 64, "policy": "scripted", "episodes": episodes}
    return {
        "pretraining views (12 cameras, 80 steps)": CollectConfig(**common, steps=80, views=12, seed=0, successes_only=False),
        "RL data (2 cameras, noise 0.1, recoveries 0.25)": CollectConfig(
            **common, steps=120, views=12, ring_subset=(0, 1), seed=1, action_noise=0.1, recoveries=0.25
        ),
    }


def same_episodes(a: Path, b: Path) -> bool:
    with MultiViewDataset(a) as x, MultiViewDataset(b) as y:
        if len(x) != len(y):
            return False
        for i in range(len(x)):
            ex, ey = x.episode(i), y.episode(i)
            if sorted(ex) != sorted(ey) or not all(np.array_equal(ex[k], ey[k]) for k in ex):
                return False
    return True


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--rounds", type=int, default=2)
    args = p.parse_args()
    rows, identical = [], True
    with tempfile.TemporaryDirectory() as tmp:
        for label, cfg in datasets(args.episodes).items():
            times: dict[int, list[float]] = {1: [], args.workers: []}
            steps = 0
            for r in range(args.rounds):
                order = [1, args.workers] if r % 2 == 0 else [args.workers, 1]
                for w in order:
                    out = Path(tmp) / f"{len(rows)}-{w}-{r}.h5"
                    t0 = time.perf_counter()
                    collect(replace(cfg, out=out, workers=w), progress=False)
                    times[w].append(time.perf_counter() - t0)
                    with MultiViewDataset(out) as ds:
                        steps = sum(len(ds.episode(i)["actions"]) for i in range(len(ds)))
                reference = Path(tmp) / f"{len(rows)}-1-0.h5"
                identical &= all(same_episodes(reference, Path(tmp) / f"{len(rows)}-{w}-{r}.h5") for w in times)
            one, many = float(np.median(times[1])), float(np.median(times[args.workers]))
            rows.append(f"| {label} | {args.episodes} ({steps} steps) | {one:.1f} | {many:.1f} | {one / many:.2f}x |")
    print(
        f"Lift, {args.episodes} episodes per dataset, median of {args.rounds} collections per setting (alternating), {os.cpu_count()} cores.\n"
    )
    print(f"| dataset | episodes | 1 process, s | {args.workers} workers, s | speed-up |")
    print("|---|---|---:|---:|---:|")
    print("\n".join(rows))
    print(f"\nEvery file holds the same episodes, array for array: {identical}")
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())
