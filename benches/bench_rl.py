"""RL speed at the default configs, in one run: DAPG's environment steps per second (on the
point-mass toy, where the simulator costs nothing, and on robosuite Lift seen through a QGFS
encoder at the quickstart's 2 cameras of 64x64), and the gradient steps per second of BCQ,
IQL and IRIS on transitions shaped like the quickstart's ([z (128), proprio (50)], 7-d
actions). Writes benches/RESULTS-rl.md.

    python benches/bench_rl.py [--skip-sim]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
from dataclasses import asdict
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def dapg_steps_per_second(make_env, iterations: int = 2) -> float:
    from qsgf.rl import dapg

    cfg = dapg.DAPGConfig()
    cfg = dapg.DAPGConfig(**{**asdict(cfg), "total_steps": iterations * cfg.num_envs * cfg.rollout_steps, "eval_every": 10**9,
                             "eval_episodes": 0, "bc_epochs": 0})
    with tempfile.TemporaryDirectory() as out:
        return dapg.train(cfg, make_env, out, None, progress=False)["steps_per_s"]


def quickstart_encoder(tmp: Path) -> Path:
    """A QGFS model.pt with the quickstart's architecture (random weights: speed only)."""
    from qsgf import config as config_io
    from qsgf.pretrain import PretrainConfig, build_model, scene_bounds

    cfg = config_io.load(PretrainConfig, ROOT / "configs" / "pretrain-quickstart.toml")
    cfg.model.workspace = (-0.8, -0.5, 0.75, 0.5, 0.5, 1.6)
    cfg.model.scene_center, cfg.model.scene_scale = scene_bounds(cfg.model.workspace)
    cfg.data.ring_views = 12
    model = build_model(cfg)
    path = tmp / "model.pt"
    torch.save({"model": model.state_dict(), "config": config_io.to_dict(cfg)}, path)
    return path


def offline_steps_per_second(name: str, steps: int = 200) -> float:
    from qsgf.rl.offline import config_for, train_offline
    from qsgf.rl.offline_data import Transitions

    rng = np.random.default_rng(0)
    n, obs_dim, act_dim = 5000, 178, 7
    episodes = [{"obs": rng.normal(size=(51, obs_dim)).astype(np.float32), "actions": rng.uniform(-1, 1, (50, act_dim)).astype(np.float32),
                 "rewards": rng.random(50).astype(np.float32), "dones": np.zeros(50, bool)} for _ in range(n // 50)]
    data = Transitions.from_episodes(episodes)
    with tempfile.TemporaryDirectory() as out:
        return train_offline(name, config_for(name, {"steps": steps}), data, out, progress=False, checkpoint_every=10**9)["steps_per_s"]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--skip-sim", action="store_true", help="leave out the robosuite measurement")
    args = parser.parse_args()
    import qsgf
    from qsgf.rl.toy import PointMassReach

    rows = [("DAPG, point-mass toy (algorithm cost alone)", dapg_steps_per_second(lambda s: PointMassReach()), "env steps/s")]
    if not args.skip_sim:
        from qsgf.rl.encoders import load_scene_encoder
        from qsgf.rl.envs import LatentEnv

        with tempfile.TemporaryDirectory() as tmp:
            encoder = load_scene_encoder("pretrained", str(quickstart_encoder(Path(tmp))))
            rows.append(("DAPG, robosuite Lift through the QGFS encoder (2 x 64x64)",
                         dapg_steps_per_second(lambda s: LatentEnv("robosuite:Lift", encoder, 64, 64, seed=s), iterations=1), "env steps/s"))
    for name in ("bcq", "iql", "iris"):
        rows.append((f"{name.upper()}, default config", offline_steps_per_second(name), "gradient steps/s"))
    lines = ["# RL speed (benches/bench_rl.py)", "",
             f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
             f"rasterizer threads {qsgf.get_num_threads()}. Default configs (qsgf.rl.dapg.DAPGConfig: 2 envs x 200 steps per "
             "iteration, 10 PPO epochs; BCQ / IQL / IRIS configs as their modules), transitions shaped like the quickstart's.", "",
             "| what | speed | unit |", "|---|---:|---|"]
    lines += [f"| {what} | {v:.1f} | {unit} |" for what, v, unit in rows]
    text = "\n".join(lines) + "\n"
    print(text)
    (ROOT / "benches" / "RESULTS-rl.md").write_text(text)


if __name__ == "__main__":
    sys.exit(main())
