"""`qsgf train-rl CONFIG` and `qsgf eval CHECKPOINT`: an RL algorithm on the latent state of a
pretrained scene encoder, over several seeds, with success rates as mean +- std (the paper's
tables) and learning curves (CSV per seed, one PNG with the mean and spread).

Offline algorithms (bcq, iql, iris) train on `dataset`, whose views are turned once into the
encoder's input (`prepare`: z for a frozen encoder, the views for a fine-tuned one, Gaussians
for GSRL) and cached in `out`; DAPG behaviour-clones `dataset`'s episodes and then interacts
with the simulator through `qsgf.rl.envs.LatentEnv`. `encoder.lr` > 0 fine-tunes the
pretrained encoder with the RL loss (the paper: 1e-7); GSRL's PointNet always learns. Every
seed starts from the pretrained encoder. Evaluation always rolls the policy out in the
simulator. Every seed's run resumes from its checkpoint; a finished seed is skipped.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from qsgf.atomic import atomic_path, atomic_save, load_checkpoint
from qsgf.envs.base import ring_camera_names
from qsgf.rl import dapg
from qsgf.rl.encoders import EncoderSection, load_scene_encoder
from qsgf.rl.envs import rollout_success
from qsgf.rl.bcq import BCQConfig
from qsgf.rl.iql import IQLConfig
from qsgf.rl.iris import IRISConfig

OFFLINE = ("bcq", "iql", "iris")


@dataclass
class EnvSection:
    id: str = "robosuite:Lift"
    size: int = 64  # camera width and height: those of the encoder's pretraining data
    horizon: int = 0  # 0: the adapter's default
    # ManiSkill controller; "" = the adapter's default. DAPG's demonstrations from the motion
    # planner (qsgf collect --policy demo) are pd_joint_pos actions.
    control_mode: str = ""


@dataclass
class EvalSection:
    episodes: int = 10
    every: int = 1000  # gradient steps between evaluations of offline algorithms


@dataclass
class RLConfig:
    algorithm: str = "bcq"
    # torch threads for the networks: at robomimic's sizes (300-400 MLPs, batch 100) one thread
    # runs a gradient step about twice as fast as two on a 2-core machine (per-op overheads);
    # 0 keeps torch's default. Run seeds or cells side by side instead (qsgf experiment's workers).
    threads: int = 1
    out: str = "runs/rl"
    dataset: str = ""  # offline data, or DAPG's demonstrations (a qsgf collect file)
    seeds: tuple[int, ...] = (0,)
    encoder: EncoderSection = field(default_factory=EncoderSection)
    env: EnvSection = field(default_factory=EnvSection)
    eval: EvalSection = field(default_factory=EvalSection)
    dapg: dapg.DAPGConfig = field(default_factory=dapg.DAPGConfig)
    bcq: BCQConfig = field(default_factory=BCQConfig)
    iql: IQLConfig = field(default_factory=IQLConfig)
    iris: IRISConfig = field(default_factory=IRISConfig)


def dataset_object_dim(dataset: str | os.PathLike) -> int:
    """Length of the privileged object state a dataset stores per step (0 if it stores none)."""
    from qsgf.data.dataset import MultiViewDataset

    with MultiViewDataset(dataset) as ds:
        ep = ds.episode(0) if len(ds) else {}
    return int(ep["object"].shape[1]) if "object" in ep else 0


def encode_dataset(dataset: str | os.PathLike, encoder, env_id: str, cache: Path | None = None) -> list[dict[str, np.ndarray]]:
    """Episodes of [encoder input, proprio] observations (`encoder.prepare_steps` of the
    encoder's input cameras and the object state), actions, rewards and dones (success or
    termination) of a qsgf dataset."""
    from qsgf.data.dataset import MultiViewDataset

    checkpoint = Path(encoder.checkpoint)
    key = {"dataset": str(Path(dataset).resolve()), "mtime": os.path.getmtime(dataset), "encoder": encoder.checkpoint,
           "encoder_mtime": os.path.getmtime(checkpoint) if checkpoint.is_file() else 0.0, "kind": type(encoder).__name__,
           "input_dim": encoder.input_dim}
    if cache is not None and cache.exists():
        stored = load_checkpoint(cache, "encoded-dataset cache")
        if stored["key"] == key:
            return [{k: v.numpy() if isinstance(v, torch.Tensor) else v for k, v in ep.items()} for ep in stored["episodes"]]
    episodes = []
    with MultiViewDataset(dataset) as ds:
        names = list(ds.attrs["cameras"])
        wanted = ring_camera_names(env_id, encoder.input_views)
        missing = [n for n in wanted if n not in names]
        if missing:
            raise ValueError(f"dataset: {dataset} has cameras {names}, the encoder needs {wanted} (collect with "
                             f"--views {encoder.ring_views} --ring-subset {','.join(map(str, encoder.input_views))})")
        cols = [names.index(n) for n in wanted]
        for i in range(len(ds)):
            ep = ds.episode(i)
            steps = {k: ep[k][:, cols] for k in ("rgb", "depth", "K", "cam2world")}
            if "object" in ep:
                steps["object"] = ep["object"]
            scene = encoder.prepare_steps(steps)
            episodes.append({"obs": np.concatenate([scene, ep["proprio"]], 1).astype(np.float32), "actions": ep["actions"].astype(np.float32),
                             "rewards": ep["rewards"].astype(np.float32), "dones": ep["terminated"] | ep["success"],
                             "success": bool(ep["success"].any())})
    if cache is not None:  # tensors, so that it loads without unpickling arrays
        atomic_save({"key": key, "episodes": [{k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in ep.items()}
                                              for ep in episodes]}, cache)
    return episodes


def _make_env(cfg: RLConfig, encoder, seed: int):
    from qsgf.rl.envs import LatentEnv

    return LatentEnv(cfg.env.id, encoder, cfg.env.size, cfg.env.size, seed=seed, horizon=cfg.env.horizon or None,
                     control_mode=cfg.env.control_mode)


def train_rl(cfg: RLConfig, progress: bool = True) -> dict:
    """Every seed of `cfg`; returns the summary also written to out/results.json."""
    from qsgf.rl.offline import train_offline
    from qsgf.rl.offline_data import Transitions

    if cfg.algorithm not in (*OFFLINE, "dapg"):
        raise ValueError(f"algorithm must be one of {['dapg', *OFFLINE]}, got {cfg.algorithm!r}")
    if not cfg.dataset:
        raise ValueError("dataset: give the qsgf dataset to learn from (offline data, or DAPG's demonstrations)")
    if cfg.threads < 0:
        raise ValueError(f"threads must be >= 0 (0: torch's default), got {cfg.threads}")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=2))
    object_dim = dataset_object_dim(cfg.dataset)
    encoder = load_scene_encoder(cfg.encoder, cfg.env.size, cfg.env.size, object_dim)
    episodes = encode_dataset(cfg.dataset, encoder, cfg.env.id, out / "encoder-inputs.pt")
    finals, curves = {}, {}
    for seed in cfg.seeds:
        run = out / f"seed_{seed}"
        done_file = run / "final.json"
        if done_file.exists():
            stored = json.loads(done_file.read_text())
            finals[seed], curves[seed] = stored["final"], stored["curve"]
            continue
        torch.manual_seed(seed)
        encoder = load_scene_encoder(cfg.encoder, cfg.env.size, cfg.env.size, object_dim)  # every seed from the pretrained weights
        if cfg.algorithm == "dapg":
            demo_obs = np.concatenate([e["obs"][:-1] for e in episodes])
            demo_act = np.concatenate([e["actions"] for e in episodes])
            algo_cfg = dapg.DAPGConfig(**{**asdict(cfg.dapg), "seed": seed})
            r = dapg.train(algo_cfg, lambda s: _make_env(cfg, encoder, s), run, (demo_obs, demo_act), progress=progress, encoder=encoder)
            curve = [{"steps": c["env_steps"], "success_rate": c["success_rate"]} for c in r["curve"]]
            env = _make_env(cfg, encoder, 50_000 + seed)
            final = rollout_success(r["agent"], env, cfg.eval.episodes, seed)
            if r["curve"] and r["curve"][0]["env_steps"] == 0:
                final["warm_start"] = r["curve"][0]["success_rate"]  # behaviour cloning alone, before PPO
            env.close()
        else:
            algo_cfg = type(getattr(cfg, cfg.algorithm))(**{**asdict(getattr(cfg, cfg.algorithm)), "seed": seed})
            env = _make_env(cfg, encoder, 50_000 + seed)
            r = train_offline(cfg.algorithm, algo_cfg, Transitions.from_episodes(episodes), run, encoder=encoder,
                              evaluate=lambda agent: rollout_success(agent, env, cfg.eval.episodes, seed), eval_every=cfg.eval.every,
                              checkpoint_every=cfg.eval.every, progress=progress)
            curve = [{"steps": c["gradient_steps"], "success_rate": c["success_rate"]} for c in r["curve"]]
            final = r["curve"][-1]
            env.close()
        finals[seed], curves[seed] = final, curve
        done_file.write_text(json.dumps({"final": final, "curve": curve}))
    rates = [finals[s]["success_rate"] for s in cfg.seeds]
    summary = {"algorithm": cfg.algorithm, "env": cfg.env.id, "task": cfg.env.id, "method": encoder.method, "seeds": list(cfg.seeds),
               "success_rates": rates, "mean": float(np.mean(rates)), "std": float(np.std(rates)), "episodes": cfg.eval.episodes,
               "horizon": finals[cfg.seeds[0]].get("horizon"), "dataset_success": float(np.mean([e["success"] for e in episodes])),
               "curve_png": str(plot_curves(curves, out / "curve.png", f"{cfg.algorithm} on {cfg.env.id}",
                                            "env steps" if cfg.algorithm == "dapg" else "gradient steps"))}
    if all("warm_start" in finals[s] for s in cfg.seeds):
        warm = [finals[s]["warm_start"] for s in cfg.seeds]
        summary.update(warm_start_rates=warm, warm_start_mean=float(np.mean(warm)), warm_start_std=float(np.std(warm)))
    (out / "results.json").write_text(json.dumps(summary, indent=2))
    return summary


def plot_curves(curves: dict[int, list[dict]], path: Path, title: str, xlabel: str) -> Path:
    """Success rate vs steps: mean over seeds, shaded min..max."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120)
    steps = sorted({c["steps"] for cs in curves.values() for c in cs})
    table = np.full((len(curves), len(steps)), np.nan)
    for i, cs in enumerate(curves.values()):
        for c in cs:
            table[i, steps.index(c["steps"])] = c["success_rate"]
    mean = np.nanmean(table, 0)
    ax.plot(steps, mean, marker="o", label=f"mean of {len(curves)} seed(s)")
    ax.fill_between(steps, np.nanmin(table, 0), np.nanmax(table, 0), alpha=0.25)
    ax.set(xlabel=xlabel, ylabel="success rate", title=title, ylim=(-0.05, 1.05))
    ax.legend(loc="lower right")
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:  # savefig picks the format by extension
        fig.savefig(tmp)
    plt.close(fig)
    return path


def evaluate_checkpoint(run_dir: str | os.PathLike, episodes: int = 10, seed: int = 0) -> dict[str, float]:
    """`qsgf eval RUN/seed_S`: load the agent of one seed's run and roll it out."""
    from qsgf import config as config_io
    from qsgf.rl.offline import ALGORITHMS, StatePolicy
    from qsgf.rl.state import ObservationState

    run = Path(run_dir)
    cfg_file = run.parent / "config.json"
    ckpt = run / "checkpoint.pt"
    if not ckpt.exists() or not cfg_file.exists():
        raise FileNotFoundError(f"{run} is not a seed folder of a `qsgf train-rl` run (needs checkpoint.pt and ../config.json)")
    cfg = config_io.from_dict(RLConfig, json.loads(cfg_file.read_text()))
    stored = load_checkpoint(ckpt, "run")
    encoder = load_scene_encoder(cfg.encoder, cfg.env.size, cfg.env.size, dataset_object_dim(cfg.dataset))
    state = ObservationState(stored["obs_dim"], encoder)
    if cfg.algorithm == "dapg":
        c = dapg.DAPGConfig(**stored["config"])
        agent = dapg.Agent(state, stored["act_dim"], c.hidden, c.init_log_std)
        agent.load_state_dict(stored["agent"])
    else:
        config_cls, agent_cls = ALGORITHMS[cfg.algorithm]
        trained = agent_cls(state.dim, stored["act_dim"], config_io.from_dict(config_cls, stored["config"]))
        trained.load_state_dict(stored["agent"])
        state.load_state_dict(stored["state"])  # the encoder as trained, if it learnt
        agent = StatePolicy(trained, state)
    env = _make_env(cfg, encoder, 90_000 + seed)
    try:
        return rollout_success(agent, env, episodes, seed)
    finally:
        env.close()
