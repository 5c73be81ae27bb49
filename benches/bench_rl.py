"""RL speed at the default configs, in one run: DAPG's environment steps per second (on the
point-mass toy, where the simulator costs nothing, and on robosuite Lift seen through a QGFS
encoder at the quickstart's 2 cameras of 64x64), and the gradient steps per second of BCQ,
IQL and IRIS on transitions shaped like the quickstart's ([z (128), proprio (50)], 7-d
actions), and BCQ's with the encoder in the loop: frozen (the latent stored), fine-tuned at
1e-7 (the views stored, Omega run on every batch), CURL (Omega learning with the critic and
its contrastive loss on two random shifts of the batch, keys from the momentum encoder), GSRL
(a PointNet over 512 Gaussians), with their ratios to the frozen encoder measured in the same run. Writes benches/RESULTS-rl.md.

    python benches/bench_rl.py [--skip-sim]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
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
    cfg = dapg.DAPGConfig(
        **{
            **asdict(cfg),
            "total_steps": iterations * cfg.num_envs * cfg.rollout_steps,
            "eval_every": 10**9,
            "eval_episodes": 0,
            "bc_epochs": 0,
        }
    )
    with tempfile.TemporaryDirectory() as out:
        return dapg.train(cfg, make_env, out, None, progress=False)["steps_per_s"]


def quickstart_model(tmp: Path, method: str = "qgfs") -> Path:
    """A model.pt of `method` with the quickstart's architecture (random weights: speed only)."""
    from qsgf import config as config_io
    from qsgf.pretraining import PretrainConfig, build_model, scene_bounds

    cfg = config_io.load(PretrainConfig, ROOT / "configs" / "pretrain-quickstart.toml")
    cfg.method = method
    cfg.model.workspace = (-0.8, -0.5, 0.75, 0.5, 0.5, 1.6)
    cfg.model.scene_center, cfg.model.scene_scale = scene_bounds(cfg.model.workspace)
    cfg.data.ring_views = 12
    model = build_model(cfg)
    path = tmp / f"{method}.pt"
    torch.save({"model": model.state_dict(), "config": config_io.to_dict(cfg)}, path)
    return path


def encoder_in_the_loop(tmp: Path, steps: int = 30) -> list[tuple[str, float, str]]:
    """BCQ (default config) gradient steps per second with each kind of encoder, on 400
    observations of 2 random 64x64 views (+ 50 proprio numbers) prepared by the encoder."""
    from qsgf.rl.algorithms import config_for, train_offline
    from qsgf.rl.encoders import EncoderSection, load_scene_encoder
    from qsgf.rl.offline_data import Transitions

    rng = np.random.default_rng(0)
    n, H = 400, 64
    observations = {
        "rgb": rng.integers(0, 256, (n, 2, H, H, 3), dtype=np.uint8),
        "depth": (0.8 + 0.7 * rng.random((n, 2, H, H))).astype(np.float32),
        "K": np.broadcast_to(np.array([[64.0, 0, 32], [0, 64.0, 32], [0, 0, 1]], np.float32), (n, 2, 3, 3)).copy(),
        "cam2world": np.broadcast_to(np.eye(4), (n, 2, 4, 4)).copy(),
    }
    qgfs, curl, gsrl = (str(quickstart_model(tmp, m)) for m in ("qgfs", "curl", "gsrl"))
    settings = [
        ("frozen QGFS encoder (z stored)", EncoderSection(checkpoint=qgfs)),
        ("QGFS encoder fine-tuned at 1e-7 (views stored)", EncoderSection(checkpoint=qgfs, lr=1e-7)),
        ("CURL: Omega learning with the critic and its contrastive loss (views stored)", EncoderSection(checkpoint=curl)),
        ("GSRL: PointNet over 512 Gaussians, learning", EncoderSection(checkpoint=gsrl)),
    ]
    rows, reference = [], None
    for what, section in settings:
        encoder = load_scene_encoder(section, H, H)
        t0 = time.perf_counter()
        scene = encoder.prepare_steps(observations)
        rows.append((f"`prepare` of one observation (what every env step costs), {what}", 1000 * (time.perf_counter() - t0) / n, "ms"))
        obs = np.concatenate([scene, np.zeros((n, 50), np.float32)], 1)
        episodes = [
            {
                "obs": obs[i : i + 50],
                "actions": np.zeros((49, 7), np.float32),
                "rewards": np.zeros(49, np.float32),
                "dones": np.zeros(49, bool),
            }
            for i in range(0, n, 50)
        ]
        with tempfile.TemporaryDirectory() as out:
            speed = train_offline(
                "bcq",
                config_for("bcq", {"steps": steps}),
                Transitions.from_episodes(episodes),
                out,
                encoder=encoder,
                progress=False,
                checkpoint_every=10**9,
            )["steps_per_s"]
        reference = reference or speed
        rows.append((f"BCQ, {what}; x{speed / reference:.2f} of frozen", speed, "gradient steps/s"))
    return rows


def offline_steps_per_second(name: str, steps: int = 200) -> float:
    from qsgf.rl.algorithms import config_for, train_offline
    from qsgf.rl.offline_data import Transitions

    rng = np.random.default_rng(0)
    n, obs_dim, act_dim = 5000, 178, 7
    episodes = [
        {
            "obs": rng.normal(size=(51, obs_dim)).astype(np.float32),
            "actions": rng.uniform(-1, 1, (50, act_dim)).astype(np.float32),
            "rewards": rng.random(50).astype(np.float32),
            "dones": np.zeros(50, bool),
        }
        for _ in range(n // 50)
    ]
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
        from qsgf.rl.encoders import EncoderSection, load_scene_encoder
        from qsgf.rl.latent_env import latent_env

        with tempfile.TemporaryDirectory() as tmp:
            encoder = load_scene_encoder(EncoderSection(checkpoint=str(quickstart_model(Path(tmp)))))
            rows.append(
                (
                    "DAPG, robosuite Lift through the QGFS encoder (2 x 64x64)",
                    dapg_steps_per_second(lambda s: latent_env("robosuite:Lift", encoder, 64, 64, seed=s), iterations=1),
                    "env steps/s",
                )
            )
    for name in ("bcq", "iql", "iris"):
        rows.append((f"{name.upper()}, default config", offline_steps_per_second(name), "gradient steps/s"))
    with tempfile.TemporaryDirectory() as tmp:
        rows += encoder_in_the_loop(Path(tmp))
    lines = [
        "# RL speed (benches/bench_rl.py)",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
        f"rasterizer threads {qsgf.get_num_threads()}. Default configs (qsgf.rl.dapg.DAPGConfig: 2 envs x 200 steps per "
        "iteration, 10 PPO epochs; BCQ / IQL / IRIS configs as their modules), transitions shaped like the quickstart's.",
        "",
        "| what | speed | unit |",
        "|---|---:|---|",
    ]
    lines += [f"| {what} | {v:.1f} | {unit} |" for what, v, unit in rows]
    try:
        import robomimic  # noqa: F401 - is it installed?
    except ImportError:
        lines += ["", "robomimic is not installed (`pip install --no-deps robomimic==0.3.0`): no comparison with its algorithms."]
    else:
        from bench_robomimic import robomimic_speed

        lines += [
            "",
            "## Beside robomimic 0.3's algorithm classes",
            "",
            "One gradient step on the same random batch (Lift's 19-d low-dim state, 7-d actions, batch 100), both with "
            "robomimic's default networks (300-400), one torch thread, interleaved; median of 200. IRIS: robomimic's "
            "with an MLP actor of 300-400 (its default is a BC-RNN) on a batch of 10-step sequences, ours on the same "
            "observations, actions and subgoals; robomimic's planner adds a goal VAE, ours a perturbation actor, and "
            "both sample 10 subgoals per critic target.",
            "",
            *robomimic_speed(),
        ]
    text = "\n".join(lines) + "\n"
    print(text)
    (ROOT / "benches" / "RESULTS-rl.md").write_text(text)


if __name__ == "__main__":
    sys.exit(main())
