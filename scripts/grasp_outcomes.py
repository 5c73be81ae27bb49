"""Where a policy closes the gripper, episode by episode: the lateral distance from the gripper to
the object at the step the fingers start to close, and how the episode ends, on robosuite's Can
(docs/RESULTS.md, "Why the image rows fail on Can").

    python scripts/grasp_outcomes.py RUN/seed_S [--episodes 20]   # a train-rl seed's own evaluation episodes
    python scripts/grasp_outcomes.py --demos RL_DATA.h5            # the demonstrations it learnt from

A seed is rolled out from the first `--episodes` of its evaluation reset seeds, the episodes its
ledger line averages (qsgf.reset_seeds). Each episode ends as one of: success; lifted (the can
left the bin floor by 4 cm, then the episode timed out); closed-near (the fingers closed within
3 cm of the can's centre and did not lift it); missed (they closed farther away, or never). The
privileged state read here (the can's and the end effector's positions) is for the measurement
only; the policy acts on what it was trained on.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter

import numpy as np

import qsgf.envs  # noqa: F401  (before mujoco: it selects the GL backend)

LIFTED = 0.04  # metres above the can's starting height
NEAR = 0.03  # metres from the gripper to the can's centre when the fingers close


def closing_step(finger: np.ndarray) -> int:
    """The first step at which the finger joint moves inwards (-1: never)."""
    steps = np.where(np.diff(finger) < -1e-3)[0]
    return int(steps[0]) if len(steps) else -1


def outcome(eef: np.ndarray, can: np.ndarray, finger: np.ndarray, success: bool) -> dict:
    """The grasp of one episode from its (T, 3) end-effector and can positions and (T,) finger joint."""
    c = closing_step(finger)
    offset = eef[c] - can[c] if c >= 0 else np.full(3, np.nan)
    distance = float(np.linalg.norm(offset)) if c >= 0 else float("inf")
    lifted = bool((can[:, 2] - can[0, 2] > LIFTED).any())
    mode = "success" if success else "lifted" if lifted else "closed-near" if distance < NEAR else "missed"
    return {"mode": mode, "close_step": c, "lateral_mm": round(float(np.hypot(*offset[:2])) * 1000, 1), "success": success}


def policy_outcomes(run: str, episodes: int) -> list[dict]:
    import torch

    from qsgf.reset_seeds import evaluation_seeds
    from qsgf.rl.policy import load_policy

    policy = load_policy(run, device="cpu")
    env = policy.make_env(seed=0)
    adapter = env.unwrapped.adapter
    seed = int(str(run).rstrip("/").rsplit("_", 1)[1])
    rows = []
    try:
        for reset_seed in evaluation_seeds(seed, episodes, "eval"):
            torch.manual_seed(reset_seed)  # as qsgf.rl.latent_env.rollout_episodes draws BCQ's samples
            obs, _ = env.reset(seed=reset_seed)
            trace, success, done = [], False, False
            while not done:
                obs, _, terminated, truncated, info = env.step(policy.act(obs[None])[0])
                state = adapter.privileged_state()
                trace.append(np.concatenate([state["robot0_eef_pos"], state["Can_pos"], state["robot0_gripper_qpos"][:1]]))
                success = success or bool(info.get("success", False))
                done = success or terminated or truncated
            t = np.asarray(trace)
            rows.append({"reset_seed": reset_seed, **outcome(t[:, :3], t[:, 3:6], t[:, 6], success)})
            print(json.dumps(rows[-1]), flush=True)
    finally:
        env.close()
    return rows


def demo_outcomes(path: str) -> list[dict]:
    from qsgf.data.dataset import MultiViewDataset

    rows = []
    with MultiViewDataset(path) as ds:
        pieces = {name: length for name, length in ds.attrs["object_layout"]}
        start = sum(length for name, length in ds.attrs["object_layout"][: list(pieces).index("Can_pos")])
        for e in range(len(ds)):
            ep = ds.episode(e)
            eef, finger, can = ep["proprio"][:, :3], ep["proprio"][:, 7], ep["object"][:, start : start + 3]
            rows.append({"episode": e, **outcome(eef, can, finger, bool(ep["success"].any()))})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", nargs="?", help="a train-rl seed folder of a Can run")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--demos", help="a Can dataset whose episodes to measure instead")
    args = parser.parse_args()
    if bool(args.run) == bool(args.demos):
        parser.error("give a seed folder or --demos, one of them")
    rows = demo_outcomes(args.demos) if args.demos else policy_outcomes(args.run, args.episodes)
    modes = Counter(r["mode"] for r in rows)
    print(f"{len(rows)} episodes: " + ", ".join(f"{m} {modes[m]}" for m in ("success", "lifted", "closed-near", "missed") if modes[m]))
    for mode in ("success", "lifted", "closed-near", "missed"):
        mm = sorted(r["lateral_mm"] for r in rows if r["mode"] == mode and r["close_step"] >= 0)
        if mm:
            print(f"  {mode}: lateral distance at closing, mm: median {np.median(mm):.1f}, range {mm[0]:.1f}-{mm[-1]:.1f}")


if __name__ == "__main__":
    main()
