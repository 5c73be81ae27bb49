"""Where an image policy's evaluation step goes: physics, rendering, encoding and acting, as
shares of one step under cProfile (benches/PROFILE.md, "An image policy's evaluation step").

    python benches/profile_eval_step.py RUN/seed_S [--steps 150]

Steps the seed's policy from its first evaluation reset seed on one torch thread and prints the
milliseconds per step and the share of each part: robosuite's control step (the physics and
its controllers), the adapter's render passes, the encoder's `prepare_steps` and the policy's `act`.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import time

import qsgf.envs  # noqa: F401  (before mujoco: it selects the GL backend)

PARTS = {  # (file suffix, function) of each part's outermost call
    "physics (robosuite's step)": ("robosuite/environments/base.py", "step"),
    "rendering (the adapter's passes)": ("qsgf/envs/mujoco_camera.py", "render"),
    "encoding (prepare_steps)": ("qsgf/representation.py", "prepare_steps"),
    "acting (the policy)": ("qsgf/rl/policy.py", "act"),
}


def main() -> None:
    import torch

    from qsgf.reset_seeds import evaluation_seeds
    from qsgf.rl.policy import load_policy

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", help="a train-rl seed folder of an image encoder")
    parser.add_argument("--steps", type=int, default=150)
    args = parser.parse_args()
    torch.set_num_threads(1)
    policy = load_policy(args.run, device="cpu")
    env = policy.make_env(seed=0)
    seed = int(str(args.run).rstrip("/").rsplit("_", 1)[1])
    obs, _ = env.reset(seed=evaluation_seeds(seed, 1, "eval")[0])
    profile = cProfile.Profile()
    start = time.perf_counter()
    profile.enable()
    for _ in range(args.steps):
        obs, _, terminated, truncated, _ = env.step(policy.act(obs[None])[0])
        if terminated or truncated:
            break
    profile.disable()
    total = time.perf_counter() - start
    env.close()
    stats = pstats.Stats(profile).stats
    print(f"{total / args.steps * 1000:.1f} ms per step over {args.steps} steps")
    for part, (suffix, name) in PARTS.items():
        seconds = sum(v[3] for (file, _, function), v in stats.items() if file.endswith(suffix) and function == name)
        print(f"  {part}: {seconds / args.steps * 1000:.1f} ms ({seconds / total:.0%})")


if __name__ == "__main__":
    main()
