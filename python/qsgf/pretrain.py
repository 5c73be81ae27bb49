"""`qsgf pretrain CONFIG`: train a scene encoder on a multi-view dataset (paper, "Implementation
details": Adam, lr 5e-5, 10 epochs; the HSE autoencoder is trained beforehand by `qsgf semantics`).

The loop is written so that a run can be killed at any moment and resumed exactly: the batch
of step k is a function of (seed, k) only, and a checkpoint (weights, optimiser, step) is
written atomically every `checkpoint_every` steps and at the end. Under torchrun every process
takes its own slice of each batch and DDP averages the gradients.

Outputs in `train.out`: config.toml-equivalent `config.json`, `checkpoints/last.pt`,
`model.pt` (weights and config, for `qsgf render` and the RL encoders), `metrics.csv`,
TensorBoard scalars in `tb/`, and PNG grids in `images/`.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from qsgf.atomic import atomic_save, load_checkpoint
from qsgf import config as config_io
from qsgf.data.dataset import MultiViewDataset
from qsgf.data.views import PretrainSamples, split_episodes
from qsgf.baselines.cnn_ae import CNNAE, CNNAEConfig
from qsgf.baselines.curl import CURL, CURLConfig
from qsgf.baselines.gsrl import gsrl_model_config
from qsgf.baselines.nerf import NeRFConfig, NeRFRL
from qsgf.model.losses import LossWeights
from qsgf.model.objective import QGFSObjective
from qsgf.model.qgfs import QGFSConfig, Views


@dataclass
class DataSection:
    dataset: str = ""
    # HSE maps: "auto" = the file `qsgf semantics DATASET` writes by default, if present;
    # "" = none (RGB only); or a path.
    semantics: str = "auto"
    inputs: int = 2
    input_views: tuple[int, ...] = ()
    holdout_episodes: int = 1
    # World box (xmin, ymin, zmin, xmax, ymax, zmax) of the scene to represent; () = the
    # dataset's "workspace" attribute (written by `qsgf collect`).
    workspace: tuple[float, ...] = ()
    ring_views: int = 0  # set from the dataset: how many cameras each state has


@dataclass
class TrainSection:
    out: str = "runs/pretrain"
    epochs: int = 10
    max_steps: int = 0  # > 0: stop after this many steps (whatever epochs says)
    lr: float = 5e-5
    batch_size: int = 4
    seed: int = 0
    threads: int = 0  # rasterizer threads per process; 0 = all cores / processes
    log_every: int = 10
    image_every: int = 200
    checkpoint_every: int = 200
    eval_every: int = 200
    eval_samples: int = 16


@dataclass
class PretrainConfig:
    method: str = "qgfs"  # one of METHODS
    data: DataSection = field(default_factory=DataSection)
    # QGFS; its `encoder` section is the encoder Omega of every method.
    model: QGFSConfig = field(default_factory=QGFSConfig)
    loss: LossWeights = field(default_factory=LossWeights)
    cnn_ae: CNNAEConfig = field(default_factory=CNNAEConfig)
    curl: CURLConfig = field(default_factory=CURLConfig)
    nerf: NeRFConfig = field(default_factory=NeRFConfig)  # NeRF-RL
    snerl: NeRFConfig = field(default_factory=NeRFConfig)  # SNeRL (its semantic fields are always on)
    train: TrainSection = field(default_factory=TrainSection)


METHODS = ("qgfs", "cnn-ae", "curl", "nerf-rl", "snerl", "gsrl")


def default_semantics_path(dataset: Path) -> Path:
    return dataset.with_name(f"{dataset.stem}.semantics-text-clip_mask_part.h5")


def resolve_workspace(cfg: DataSection) -> tuple[float, ...]:
    if cfg.workspace:
        box = tuple(float(v) for v in cfg.workspace)
    else:
        with MultiViewDataset(cfg.dataset) as ds:
            box = tuple(float(v) for v in ds.attrs.get("workspace", ()))
        if not box:
            raise ValueError(f"data.workspace: {cfg.dataset} has no workspace attribute (collected by an older qsgf); "
                             "give the box as [xmin, ymin, zmin, xmax, ymax, zmax] in metres")
    if len(box) != 6 or any(lo >= hi for lo, hi in zip(box[:3], box[3:])):
        raise ValueError(f"data.workspace must be [xmin, ymin, zmin, xmax, ymax, zmax] with min < max, got {list(box)}")
    return box


def scene_bounds(workspace: tuple[float, ...]) -> tuple[tuple[float, float, float], float]:
    """Centre and half-diagonal of the workspace box: positions enter gamma(x) within [-1, 1]."""
    lo, hi = np.asarray(workspace[:3]), np.asarray(workspace[3:])
    return tuple(float(c) for c in (lo + hi) / 2), float(np.linalg.norm(hi - lo) / 2)


def train_set_views(dataset: Path) -> int:
    with MultiViewDataset(dataset) as ds:
        return len(ds.attrs["cameras"])


def collate(items: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


def batch_indices(step: int, steps_per_epoch: int, num_samples: int, batch_size: int, seed: int, rank: int, world: int) -> list[int]:
    """This process's sample indices for global step `step` (a fresh permutation per epoch)."""
    epoch, k = divmod(step, steps_per_epoch)
    perm = torch.randperm(num_samples, generator=torch.Generator().manual_seed(seed * 100_003 + epoch))
    start = (k * world + rank) * batch_size
    return perm[start : start + batch_size].tolist()


def _run_identity(cfg: dict) -> dict:
    """The settings a resumed run must share with its checkpoint; how long to train and how
    often to log may change."""
    t = cfg["train"]
    return {k: cfg[k] for k in ("method", "data", "model", "loss", "cnn_ae", "curl", "nerf", "snerl")} | {k: t[k] for k in ("lr", "batch_size", "seed")}


def build_model(cfg: PretrainConfig) -> nn.Module:
    """The method's module: `encoder` (Omega; None for GSRL), `forward(batch, step)` -> losses with "total",
    `metrics(batch)`, `picture_rows(batch)`."""
    cfg.model.encoder.views = cfg.data.inputs if not cfg.data.input_views else len(cfg.data.input_views)
    if cfg.method == "qgfs":
        return QGFSObjective(cfg.model, cfg.loss)
    if cfg.method == "cnn-ae":
        return CNNAE(cfg.model.encoder, cfg.cnn_ae)
    if cfg.method == "curl":
        return CURL(cfg.model.encoder, cfg.curl)
    if cfg.method in ("nerf-rl", "snerl"):
        nerf = cfg.nerf if cfg.method == "nerf-rl" else dataclasses.replace(cfg.snerl, semantic=True)
        return NeRFRL(cfg.model.encoder, nerf, cfg.model.workspace, cfg.model.scene_center, cfg.model.scene_scale)
    if cfg.method == "gsrl":  # QGFS's Gaussians without z and semantics; its PointNet is trained in RL
        return QGFSObjective(gsrl_model_config(cfg.model), cfg.loss)
    raise ValueError(f"method must be one of {list(METHODS)}, got {cfg.method!r}")


def load_model(path: str | os.PathLike) -> tuple[nn.Module, PretrainConfig]:
    """A trained model from `model.pt` or a `checkpoints/last.pt` of a run."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path} (give a run's model.pt or checkpoints/last.pt)")
    state = load_checkpoint(path, "model")
    cfg = config_io.from_dict(PretrainConfig, state["config"])
    model = build_model(cfg)
    model.load_state_dict(state["model"])
    return model.eval(), cfg


class _Logger:
    """metrics.csv (appended, so a resumed run continues it) and TensorBoard scalars."""

    def __init__(self, out: Path):
        from torch.utils.tensorboard import SummaryWriter

        self.csv_path = out / "metrics.csv"
        self.tb = SummaryWriter(str(out / "tb"))

    def scalars(self, step: int, values: dict[str, float]) -> None:
        new = not self.csv_path.exists()
        with open(self.csv_path, "a", newline="") as f:
            w = csv.writer(f)
            if new:
                w.writerow(["step", "name", "value"])
            for k, v in values.items():
                w.writerow([step, k, f"{v:.6g}"])
                self.tb.add_scalar(k, v, step)
        self.tb.flush()

    def close(self) -> None:
        self.tb.close()


def render_sample_grid(model: nn.Module, batch: dict[str, torch.Tensor], path: Path, count: int = 4) -> Path:
    from qsgf.viz import save_grid

    return save_grid(model.picture_rows({k: v[:count] for k, v in batch.items()}), path)


def evaluate(model: nn.Module, samples: PretrainSamples, count: int) -> dict[str, float]:
    """The method's metrics on up to `count` held-out samples, evenly spread, as one batch
    (QGFS: novel-view PSNR / SSIM; CNN-AE: reconstruction PSNR; CURL: matching accuracy)."""
    if len(samples) == 0:
        return {}
    picks = np.linspace(0, len(samples) - 1, min(count, len(samples))).round().astype(int)
    batch = collate([samples[int(i)] for i in sorted(set(picks.tolist()))])
    if len(batch["rgb"]) < 2 and isinstance(model, CURL):
        return {}
    return {f"eval/{k}": v for k, v in model.metrics(batch).items()}


def pretrain(cfg: PretrainConfig, resume: bool = True, progress: bool = True) -> dict:
    """Train (or resume) the run described by `cfg`; returns a summary."""
    from qsgf import set_num_threads

    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("gloo")
    threads = cfg.train.threads or max(1, (os.cpu_count() or 1) // world)
    set_num_threads(threads)
    torch.set_num_threads(threads)

    dataset = Path(cfg.data.dataset)
    if not cfg.data.dataset:
        raise ValueError("data.dataset: give the multi-view dataset to pretrain on (qsgf collect writes one)")
    semantics = default_semantics_path(dataset) if cfg.data.semantics == "auto" else (Path(cfg.data.semantics) if cfg.data.semantics else None)
    if semantics is not None and not semantics.exists():
        if cfg.data.semantics != "auto":
            raise FileNotFoundError(f"data.semantics: {semantics} does not exist (run `qsgf semantics {dataset}`)")
        semantics = None
    with MultiViewDataset(dataset) as ds:
        episodes = len(ds)
    train_eps, eval_eps = split_episodes(episodes, cfg.data.holdout_episodes)
    cfg.data.ring_views = cfg.data.ring_views or train_set_views(dataset)
    if not cfg.model.workspace:
        cfg.model.workspace = resolve_workspace(cfg.data)
    if cfg.model.scene_center is None or cfg.model.scene_scale <= 0:
        cfg.model.scene_center, cfg.model.scene_scale = scene_bounds(cfg.model.workspace)
    if cfg.method == "snerl":
        if semantics is None:
            raise FileNotFoundError(f"data.semantics: SNeRL distils the HSE maps; run `qsgf semantics {dataset}` first")
        if not cfg.snerl.classes:
            with MultiViewDataset(dataset) as ds:
                cfg.snerl.classes = 1 + len({o for i, (o, _) in ds.segmentation_table.items() if i != 0})
    train_set = PretrainSamples(dataset, train_eps, cfg.data.inputs, cfg.data.input_views, semantics, cfg.model.workspace)
    eval_set = PretrainSamples(dataset, eval_eps, cfg.data.inputs, cfg.data.input_views, semantics, cfg.model.workspace) if eval_eps else None

    global_batch = cfg.train.batch_size * world
    steps_per_epoch = len(train_set) // global_batch
    if steps_per_epoch == 0:
        raise ValueError(f"train.batch_size: {global_batch} samples per step, but the training split has only {len(train_set)}")
    total_steps = cfg.train.max_steps if cfg.train.max_steps > 0 else cfg.train.epochs * steps_per_epoch

    torch.manual_seed(cfg.train.seed)
    model = build_model(cfg)
    optimiser = torch.optim.Adam(model.parameters(), lr=cfg.train.lr)
    out = Path(cfg.train.out)
    ckpt_path = out / "checkpoints" / "last.pt"
    step = 0
    if resume and ckpt_path.exists():
        state = load_checkpoint(ckpt_path, "resume checkpoint")
        if _run_identity(state["config"]) != _run_identity(config_io.to_dict(cfg)):
            raise ValueError(f"{ckpt_path} was written with another config (data, model, loss, lr, batch size or seed differ); "
                             "use another train.out, or --restart to start over")
        model.load_state_dict(state["model"])
        optimiser.load_state_dict(state["optimizer"])
        step = state["step"]
    train_model = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model
    is_main = rank == 0
    logger = None
    if is_main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps(config_io.to_dict(cfg), indent=2))
        logger = _Logger(out)

    def checkpoint() -> None:
        if is_main:
            atomic_save({"model": model.state_dict(), "optimizer": optimiser.state_dict(), "step": step,
                          "config": config_io.to_dict(cfg)}, ckpt_path)

    from tqdm import tqdm

    bar = tqdm(total=total_steps, initial=step, desc="pretrain", disable=not (progress and is_main), dynamic_ncols=True)
    start_step, t0, last = step, time.perf_counter(), {}
    while step < total_steps:
        idx = batch_indices(step, steps_per_epoch, len(train_set), cfg.train.batch_size, cfg.train.seed, rank, world)
        batch = collate([train_set[i] for i in idx])
        losses = train_model(batch, step)
        optimiser.zero_grad(set_to_none=True)
        losses["total"].backward()
        optimiser.step()
        step += 1
        bar.update(1)
        if not is_main:
            continue
        if step % cfg.train.log_every == 0 or step == total_steps:
            last = {f"train/{k}": float(v.detach()) for k, v in losses.items()}
            last["train/steps_per_s"] = (step - start_step) / (time.perf_counter() - t0)
            logger.scalars(step, last)
            bar.set_postfix(loss=f"{last['train/total']:.4f}")
        if step % cfg.train.image_every == 0 or step == total_steps:
            render_sample_grid(model, batch, out / "images" / f"step_{step:07d}.png")
        if eval_set is not None and (step % cfg.train.eval_every == 0 or step == total_steps):
            logger.scalars(step, evaluate(model, eval_set, cfg.train.eval_samples))
        if step % cfg.train.checkpoint_every == 0 or step == total_steps:
            checkpoint()
    bar.close()
    summary = {"out": str(out), "steps": step, "resumed_from": start_step, "semantics": str(semantics) if semantics else None,
               "train_samples": len(train_set), "seconds": time.perf_counter() - t0, **last}
    if is_main:
        if eval_set is not None:
            summary.update(evaluate(model, eval_set, cfg.train.eval_samples))
        atomic_save({"model": model.state_dict(), "config": config_io.to_dict(cfg)}, out / "model.pt")
        logger.close()
    if world > 1:
        torch.distributed.destroy_process_group()
    return summary


def render_novel_views(model_path: str | os.PathLike, dataset: str | os.PathLike, out: str | os.PathLike,
                       episode: int = 0, steps: tuple[int, ...] = (0,)) -> list[Path]:
    """`qsgf render`: encode a state's input views (the first group's inputs of the model's
    config) and render every view of the dataset's cameras; one PNG per state with rows
    ground truth | rendered RGB | rendered semantics | rendered depth, one column per view."""
    from qsgf.data.views import view_groups
    from qsgf.viz import codes_to_rgb, depth_to_gray, save_grid

    method, cfg = load_model(model_path)
    if cfg.method != "qgfs":
        raise ValueError(f"qsgf render draws QGFS models; {model_path} was pretrained with method {cfg.method!r}")
    model = method.qgfs
    out = Path(out)
    written = []
    with MultiViewDataset(dataset) as ds:
        if not 0 <= episode < len(ds):
            raise ValueError(f"episode: {dataset} has episodes 0..{len(ds) - 1}, got {episode}")
        ep = ds.episode(episode)
    num_views, H, W = ep["rgb"].shape[1:4]
    inputs = list(view_groups(num_views, cfg.data.inputs, cfg.data.input_views)[0][:-1])
    for t in steps:
        if not 0 <= t < len(ep["rgb"]):
            raise ValueError(f"steps: episode {episode} has observations 0..{len(ep['rgb']) - 1}, got {t}")
        rgb = torch.from_numpy(ep["rgb"][t].astype(np.float32) / 255.0)
        views = Views(rgb[inputs][None], torch.from_numpy(ep["depth"][t][inputs])[None],
                      torch.from_numpy(ep["K"][t][inputs]).float()[None], torch.from_numpy(ep["cam2world"][t][inputs])[None])
        with torch.no_grad():
            z = model.encode(views)
            splats = model.splats(views, z)
            rows = [[], [], [], []]
            for v in range(num_views):
                r = model.render(splats, torch.from_numpy(ep["K"][t][v]).float()[None], torch.from_numpy(ep["cam2world"][t][v])[None], W, H)
                rows[0].append(rgb[v])
                rows[1].append(r.features[0, ..., :3].clamp(0, 1))
                rows[2].append(codes_to_rgb(r.features[0, ..., 3:]))
                rows[3].append(depth_to_gray(r.depth[0], r.alpha[0]))
        written.append(save_grid(rows, out / f"episode{episode:03d}_step{t:04d}.png"))
    return written
