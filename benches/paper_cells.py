"""How long each cell of the paper grid (configs/experiment-paper.toml) takes on this machine's
device: the work a cell asks for, counted from the configs, times the cost of one unit of it
measured here.

    python benches/paper_cells.py [--device auto|cpu|cuda] [--out FILE]

Units, each measured at the paper's sizes (128x128 views, pretrain-paper.toml's networks, the
grid's RL settings; random weights, since only the time matters):
- a QGFS pretraining step at batch 8 (`pretraining_step_seconds`);
- an offline gradient step (BCQ at the grid's sizes, batch 100) with the QGFS encoder
  fine-tuned at 1e-7 on two stored views, the paper's setting;
- an evaluation step in robosuite Lift: two cameras rendered, encoded, the policy applied;
- a DAPG environment step on ManiSkill StackCube through the fine-tuned encoder, PPO updates
  included: 8 envs one by one on the CPU, the grid's 64 simulated together on CUDA.
Evaluation time is an upper bound: every episode is counted at the horizon, which successful
episodes (ending at their first success) do not reach. Writes the table to --out (default
benches/RESULTS-paper-cells-<device>.md) and prints it.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def pretraining_step_seconds(dataset: Path, device: str, steps: int, out: Path, batch: int = 8) -> float:
    """Seconds per step of QGFS pretraining at configs/pretrain-paper.toml on `device`: the
    difference between a run of 1 + `steps` steps and a run of 1, both after a warm-up run
    that builds the kernels and caches, divided by `steps`. What every run does once (loading
    the data, the final picture, evaluation and checkpoint) cancels out."""
    from qsgf import config as config_io
    from qsgf.pretraining import PretrainConfig
    from qsgf.pretraining.train import pretrain

    def seconds(n: int, name: str) -> float:
        overrides = {
            "data.dataset": str(dataset),
            "data.inputs": 2,
            "data.holdout_episodes": 1,
            "train.out": str(out / name),
            "train.device": device,
            "train.max_steps": n,
            "train.batch_size": batch,
            "train.log_every": 1,
            "train.image_every": 10**6,
            "train.eval_every": 10**6,
            "train.checkpoint_every": 10**6,
        }
        return pretrain(config_io.load(PretrainConfig, ROOT / "configs" / "pretrain-paper.toml", overrides), progress=False)["seconds"]

    seconds(1, "warm-up")
    return (seconds(1 + steps, "long") - seconds(1, "short")) / max(1, steps)


def paper_model(tmp: Path) -> Path:
    """A model.pt of QGFS at pretrain-paper.toml's architecture (random weights)."""
    from qsgf import config as config_io
    from qsgf.pretraining import PretrainConfig, build_model, scene_bounds

    cfg = config_io.load(PretrainConfig, ROOT / "configs" / "pretrain-paper.toml")
    cfg.model.workspace = (-0.8, -0.5, 0.75, 0.5, 0.5, 1.6)
    cfg.model.scene_center, cfg.model.scene_scale = scene_bounds(cfg.model.workspace)
    cfg.data.ring_views = 12
    path = tmp / "paper-qgfs.pt"
    torch.save({"model": build_model(cfg).state_dict(), "config": config_io.to_dict(cfg)}, path)
    return path


def offline_step_seconds(model: Path, device: str, rl: dict, steps: int) -> float:
    """Seconds per BCQ gradient step at the grid's sizes, batch 100, the encoder fine-tuned at
    `encoder.lr` on 2 stored 128x128 views per observation."""
    from qsgf.model.views import Views
    from qsgf.rl.algorithms import config_for, train_offline
    from qsgf.rl.encoders import EncoderSection, load_scene_encoder
    from qsgf.rl.offline_data import Transitions

    g = torch.Generator().manual_seed(0)
    n, H = 300, 128
    K = torch.tensor([[128.0, 0, 64], [0, 128.0, 64], [0, 0, 1]]).expand(n, 2, 3, 3)
    views = Views(
        torch.rand(n, 2, H, H, 3, generator=g), 0.8 + 0.7 * torch.rand(n, 2, H, H, generator=g), K, torch.eye(4).expand(n, 2, 4, 4)
    )
    encoder = load_scene_encoder(EncoderSection(checkpoint=str(model), lr=rl["encoder.lr"]), H, H, device=device)
    scene = torch.cat([encoder.prepare(views.apply(lambda t, i=i: t[i : i + 50]).to(device)).cpu() for i in range(0, n, 50)]).numpy()
    obs = np.concatenate([scene, np.zeros((n, 50), np.float32)], 1)
    episodes = [
        {"obs": obs[i : i + 50], "actions": np.zeros((49, 7), np.float32), "rewards": np.zeros(49, np.float32), "dones": np.zeros(49, bool)}
        for i in range(0, n, 50)
    ]
    sizes = {k.split(".", 1)[1]: v for k, v in rl.items() if k.startswith("bcq.") and k != "bcq.steps"}
    with tempfile.TemporaryDirectory() as out:
        r = train_offline(
            "bcq",
            config_for("bcq", {**sizes, "steps": steps}),
            Transitions.from_episodes(episodes),
            out,
            encoder=encoder,
            progress=False,
            checkpoint_every=10**9,
            device=device,
        )
    return 1.0 / r["steps_per_s"]


def eval_step_seconds(model: Path, device: str, steps: int) -> float:
    """Seconds per evaluation step in robosuite Lift at 128x128: two cameras rendered and
    encoded, and the policy's networks (negligible beside them) left out."""
    from qsgf.rl.encoders import EncoderSection, load_scene_encoder
    from qsgf.rl.latent_env import latent_env

    encoder = load_scene_encoder(EncoderSection(checkpoint=str(model)), 128, 128, device=device)
    env = latent_env("robosuite:Lift", encoder, 128, 128, seed=0)
    try:
        env.reset(seed=0)
        zero = np.zeros(env.action_space.shape, np.float32)
        env.step(zero)
        t0 = time.perf_counter()
        for _ in range(steps):
            env.step(zero)
        return (time.perf_counter() - t0) / steps
    finally:
        env.close()


def dapg_steps_per_s(encoder, num_envs: int, rollout_steps: int, minibatches: int, iterations: int, size: int, device: str) -> float:
    """Environment steps per second of DAPG's PPO iterations (no demonstrations, no evaluation)
    on ManiSkill StackCube observed through `encoder` at size x size, its updates included:
    the envs simulated together on CUDA, one by one in this process on the CPU."""
    from qsgf.rl import dapg
    from qsgf.rl.latent_env import LatentVectorEnv, latent_env

    cfg = dapg.DAPGConfig(
        num_envs=num_envs,
        rollout_steps=rollout_steps,
        minibatches=minibatches,
        total_steps=num_envs * rollout_steps * iterations,
        eval_episodes=0,
        bc_epochs=0,
    )
    with tempfile.TemporaryDirectory() as out:
        if torch.device(device).type == "cuda":
            vector = lambda k, s: LatentVectorEnv("maniskill:StackCube", encoder, k, size, size, device=device, seed=s)  # noqa: E731
            r = dapg.train(cfg, None, out, progress=False, encoder=encoder, device=device, make_vector_env=vector)
        else:
            one = lambda s: latent_env("maniskill:StackCube", encoder, size, size, seed=s)  # noqa: E731
            r = dapg.train(cfg, one, out, progress=False, encoder=encoder, device=device)
    return float(r["steps_per_s"])


def dapg_step_seconds(model: Path, device: str, rl: dict, iterations: int) -> float:
    """Seconds per DAPG environment step at 128x128 through the encoder fine-tuned at
    `encoder.lr`: on CUDA the grid's envs simulated together and its PPO sizes
    (dapg.num_envs, rollout_steps, minibatches); on the CPU 8 envs one by one, 25 steps
    each, 4 minibatches."""
    from qsgf.rl.encoders import EncoderSection, load_scene_encoder

    encoder = load_scene_encoder(EncoderSection(checkpoint=str(model), lr=rl["encoder.lr"]), 128, 128, device=device)
    on_gpu = torch.device(device).type == "cuda"
    n, steps, minibatches = (rl["dapg.num_envs"], rl["dapg.rollout_steps"], rl["dapg.minibatches"]) if on_gpu else (8, 25, 4)
    return 1.0 / dapg_steps_per_s(encoder, n, steps, minibatches, iterations, 128, device)


def cell_work(experiment: Path) -> list[dict]:
    """Per cell of the grid: its pretraining steps (shared by the cells of one encoder) and,
    per seed, its RL steps and evaluation steps (at most: every episode at the horizon)."""
    from qsgf import config as config_io
    from qsgf.experiments import grid as R
    from qsgf.pretraining import PretrainConfig
    from qsgf.pretraining.samples import view_groups

    cfg = config_io.load(R.ExperimentConfig, experiment)
    from qsgf.envs.maniskill_adapter import NOT_IN_MANISKILL3

    rows = []
    for cell in R.cells(cfg):
        name = R.task_name(cell.task)
        if name in NOT_IN_MANISKILL3:
            continue  # ManiSkill2's only: the grid reports it as failed without running it
        pre = config_io.load(
            PretrainConfig, ROOT / cfg.pretrain_config, config_io.merge_overrides(cfg.pretrain, cfg.pretrain_per_task.get(name, {}))
        )
        rl = config_io.merge_overrides(cfg.rl, cfg.rl_per_task.get(name, {}))
        c = R.collect_for(cfg, cell.task)
        samples = (c.pretrain_episodes - pre.data.holdout_episodes) * (c.pretrain_steps + 1) * len(view_groups(c.views, cell.inputs))
        pretrain_steps = 0 if cell.method == R.LOWDIM else pre.train.epochs * math.ceil(samples / pre.train.batch_size)
        if cell.algorithm == "dapg":
            rl_steps, evals = rl["dapg.total_steps"], 0
        else:
            rl_steps = rl[f"{cell.algorithm}.steps"]
            evals = (rl_steps // rl["eval.every"]) * rl["eval.episodes"] * rl["env.horizon"]
        rows.append({"cell": cell, "pretrain_steps": pretrain_steps, "rl_steps": rl_steps, "eval_steps": evals})
    return rows


def main() -> int:
    from qsgf.devices import resolve_device

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="auto")
    p.add_argument("--out", default="")
    p.add_argument("--pretrain-steps", type=int, default=5)
    p.add_argument("--rl-steps", type=int, default=20)
    p.add_argument("--note", default="", help="a sentence for the header (what else shared the machine)")
    args = p.parse_args()
    device = str(resolve_device(args.device, "--device"))
    from qsgf import config as config_io
    from qsgf.experiments import grid as R
    from synthetic_data import write_tabletop_dataset

    experiment = ROOT / "configs" / "experiment-paper.toml"
    rl = dict(config_io.load(R.ExperimentConfig, experiment).rl)
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        dataset, _ = write_tabletop_dataset(tmp / "tabletop.h5", episodes=3, steps=4, views=12, size=128)
        unit = {"pretrain": pretraining_step_seconds(dataset, device, args.pretrain_steps, tmp / "pre")}
        print(f"pretraining step: {unit['pretrain']:.3f} s", flush=True)
        model = paper_model(tmp)
        unit["offline"] = offline_step_seconds(model, device, rl, args.rl_steps)
        print(f"offline fine-tuning step: {unit['offline']:.3f} s", flush=True)
        unit["eval"] = eval_step_seconds(model, device, 10)
        print(f"evaluation step: {unit['eval']:.3f} s", flush=True)
        unit["dapg"] = dapg_step_seconds(model, device, rl, 1)
        print(f"DAPG env step: {unit['dapg']:.3f} s", flush=True)
    name = torch.cuda.get_device_name(0) if device.startswith("cuda") else f"{os.cpu_count()}-core CPU"
    lines = [
        f"# The paper grid's cells on one device: {name}",
        "",
        f"`python benches/paper_cells.py --device {args.device}`, {time.strftime('%Y-%m-%d')}, torch {torch.__version__}, "
        f"measured in {time.perf_counter() - t_all:.0f} s.{' ' + args.note if args.note else ''} Units at the paper's sizes (128x128, pretrain-paper.toml, "
        "experiment-paper.toml's [rl]):",
        "",
        f"- QGFS pretraining step, batch 8: {unit['pretrain'] * 1e3:.0f} ms",
        f"- offline gradient step (BCQ), encoder fine-tuned at {rl['encoder.lr']:g}: {unit['offline'] * 1e3:.0f} ms",
        f"- evaluation step, robosuite Lift, 2 cameras encoded: {unit['eval'] * 1e3:.0f} ms",
        f"- DAPG environment step, ManiSkill StackCube, encoder fine-tuned, PPO included "
        f"({str(rl['dapg.num_envs']) + ' envs simulated together' if device.startswith('cuda') else '8 envs one by one'}): {unit['dapg'] * 1e3:.1f} ms",
        "",
        "Hours per cell, QGFS's units for every method (the baselines' pretraining steps cost 0.5-3x QGFS's on the CPU: "
        "benches/RESULTS-pretrain.md). Pretraining once per encoder, RL and evaluation per seed, evaluation at most (every "
        "episode at the horizon; DAPG's own evaluations, 10 episodes every 5 PPO iterations, are not counted). "
        "Cells of one task, algorithm and input count cost the same: one row each, with how many cells it stands for.",
        "",
        "| task | algorithm | input views | cells | pretraining steps | pretraining h | RL steps per seed | RL h per seed | evaluation h per seed (at most) |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    total = 0.0
    seeds = len(config_io.load(R.ExperimentConfig, experiment).seeds)
    groups: dict[tuple, list[dict]] = {}
    for row in cell_work(experiment):
        cell = row["cell"]
        groups.setdefault((cell.task, cell.algorithm, cell.inputs), []).append(row)
    pretrained = set()
    for (task, algo, inputs), rows in groups.items():
        row = rows[0]
        pre_h = row["pretrain_steps"] * unit["pretrain"] / 3600
        rl_h = row["rl_steps"] * (unit["dapg"] if algo == "dapg" else unit["offline"]) / 3600
        eval_h = row["eval_steps"] * unit["eval"] / 3600
        for r in rows:
            encoder = (task, r["cell"].method, r["cell"].mode, inputs)
            total += (0.0 if encoder in pretrained else pre_h) + seeds * (rl_h + eval_h)
            pretrained.add(encoder)
        lines.append(
            f"| {task} | {algo} | {inputs} | {len(rows)} | {row['pretrain_steps']} | {pre_h:.1f} | {row['rl_steps']} | {rl_h:.1f} | {eval_h:.1f} |"
        )
    cells = sum(len(r) for r in groups.values())
    lines += [
        "",
        f"The whole grid ({cells} cells, {seeds} seeds, one after another on this device): at most {total:.0f} h ({total / 24:.1f} days).",
    ]
    out = Path(args.out or ROOT / "benches" / f"RESULTS-paper-cells-{'gpu' if device.startswith('cuda') else 'cpu'}.md")
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
