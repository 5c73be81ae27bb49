"""Wall time of `qsgf train-rl` over several seeds one after another against the same seeds side
by side (`workers`), each seed at one torch thread (the RL config's default): BCQ at
robomimic's defaults on the privileged low-dim state of scripted Lift demonstrations, each
seed trained and then evaluated in the simulator. The settings alternate over the rounds, and
each seed's results are checked to be the same under both. Prints a markdown table
(benches/RESULTS-rl.md keeps it).

    python benches/bench_seeds.py [--seeds 2] [--steps 2000] [--rounds 2]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from qsgf import config as config_io  # noqa: E402
from qsgf.data.collect import CollectConfig, collect  # noqa: E402
from qsgf.rl.config import RLConfig  # noqa: E402
from qsgf.rl.runner import train_rl  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--episodes", type=int, default=10, help="evaluation episodes per seed")
    p.add_argument("--rounds", type=int, default=2)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "lift-lowdim.h5"
        collect(
            CollectConfig(env="robosuite:Lift", out=data, episodes=20, steps=200, views=0, policy="scripted", workers=2), progress=False
        )
        base = {
            "algorithm": "bcq",
            "dataset": str(data),
            "seeds": list(range(args.seeds)),
            "encoder": {"method": "lowdim"},
            "eval": {"episodes": args.episodes, "every": args.steps},
            "bcq": {"steps": args.steps},
        }
        times: dict[int, list[float]] = {1: [], args.seeds: []}
        finals: dict[int, list[list]] = {1: [], args.seeds: []}
        for r in range(args.rounds):
            for w in [1, args.seeds] if r % 2 == 0 else [args.seeds, 1]:
                out = Path(tmp) / f"rl-{w}-{r}"
                t0 = time.perf_counter()
                train_rl(config_io.from_dict(RLConfig, {**base, "out": str(out), "workers": w}), progress=False)
                times[w].append(time.perf_counter() - t0)
                finals[w].append([json.loads((out / f"seed_{s}" / "final.json").read_text())["final"] for s in range(args.seeds)])
        same = all(f == finals[1][0] for runs in finals.values() for f in runs)
    one, many = float(np.median(times[1])), float(np.median(times[args.seeds]))
    print(
        f"BCQ (robomimic's defaults) on Lift's low-dim state, {args.seeds} seeds x {args.steps} gradient steps, then "
        f"{args.episodes} evaluation episodes each; one torch thread per seed; median of {args.rounds} runs per setting "
        f"(alternating), {os.cpu_count()} cores.\n"
    )
    print(f"| seeds | one after another, s | side by side (workers = {args.seeds}), s | speed-up |")
    print("|---|---:|---:|---:|")
    print(f"| {args.seeds} | {one:.1f} | {many:.1f} | {one / many:.2f}x |")
    print(f"\nEvery seed's final evaluation the same under both: {same}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
