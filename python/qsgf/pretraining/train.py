"""`qsgf pretrain CONFIG`: the training loop of every pretraining method (paper,
"Implementation details": Adam, lr 5e-5, 10 epochs; the HSE autoencoder is trained beforehand
by `qsgf semantics`).

The loop is written so that a run can be killed at any moment and resumed exactly: the batch
of step k is a function of (seed, k) only, and a checkpoint (weights, optimiser, step) is
written atomically every `checkpoint_every` steps and at the end. Under torchrun every process
takes its own slice of each batch and DDP averages the gradients.

Outputs in `train.out`: the resolved config `config.json`, `checkpoints/last.pt`, `model.pt`
(weights and config, for `qsgf render`, `qsgf.load_encoder` and the RL encoders),
`metrics.csv`, TensorBoard scalars in `tb/`, and PNG grids in `images/`.

The model and every batch live on `train.device` (qsgf.devices; "auto" = CUDA when torch sees
a GPU); under torchrun with CUDA each process takes the GPU of its LOCAL_RANK and NCCL. The
weights are initialised on the CPU whatever the device, so a seed gives the same start.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from qsgf import config as config_io
from qsgf.atomic import PRETRAINING_CHECKPOINT, atomic_path, atomic_save, check_no_links, exclusive, load_checkpoint
from qsgf.devices import cpu_bf16_units, resolve_device
from qsgf.memory import retain_freed_memory
from qsgf.pretraining.checkpoint import inputs_of, run_identity, save_model
from qsgf.pretraining.config import PretrainConfig, input_positions, resolve
from qsgf.pretraining.methods import METHODS, build_model
from qsgf.pretraining.samples import PretrainSamples
from qsgf.progress import bar as progress_bar
from qsgf.provenance import check_made_from
from qsgf.runs import check_same_run, tensorboard


def collate(items: list[dict[str, torch.Tensor]], device: torch.device | None = None) -> dict[str, torch.Tensor]:
    """The samples stacked into one batch, on `device` when given."""
    batch = {k: torch.stack([it[k] for it in items]) for k in items[0]}
    return batch if device is None else {k: v.to(device) for k, v in batch.items()}


def batch_indices(step: int, steps_per_epoch: int, num_samples: int, batch_size: int, seed: int, rank: int, world: int) -> list[int]:
    """This process's sample indices for global step `step` (a fresh permutation per epoch)."""
    epoch, k = divmod(step, steps_per_epoch)
    perm = torch.randperm(num_samples, generator=torch.Generator().manual_seed(seed * 100_003 + epoch))
    start = (k * world + rank) * batch_size
    return perm[start : start + batch_size].tolist()


RUN_FILES = ("config.json", "metrics.csv", "model.pt", "checkpoints", "images", "tb")


def check_run_folder(out: Path) -> None:
    """Refuses, in one line naming train.out, a folder whose run files are links (a run writes
    only inside its folder, never through a link) or that holds run files but no run of qsgf's
    (no config.json: the user's own metrics.csv or images, which a run would replace)."""
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"train.out: {out} is a file; give a folder for the run")
    check_no_links(out, "train.out")
    found = [name for name in RUN_FILES[1:] if (out / name).exists()]
    if found and not (out / "config.json").exists():
        raise FileExistsError(f"train.out: {out} holds {found} but no qsgf run (no config.json); give a new or empty folder")


class _Logger:
    """metrics.csv and TensorBoard scalars. A run resumed at step k keeps what was logged up to
    k and drops the rest (it is logged again); a run from step 0 starts both afresh."""

    def __init__(self, out: Path, step: int):
        self.csv_path = out / "metrics.csv"
        if step == 0:
            self.csv_path.unlink(missing_ok=True)
            shutil.rmtree(out / "tb", ignore_errors=True)
        elif self.csv_path.exists():
            rows = list(csv.reader(self.csv_path.read_text().splitlines()))
            kept = [rows[0], *(r for r in rows[1:] if int(r[0]) <= step)] if rows else []
            with atomic_path(self.csv_path) as tmp:
                with open(tmp, "w", newline="") as f:
                    csv.writer(f).writerows(kept)
        self.tb = tensorboard(out, purge_step=step + 1 if step else None)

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

    def hparams(self, cfg: PretrainConfig, summary: dict) -> None:
        """The run's settings beside its final metrics, in TensorBoard's HParams tab."""
        flat = {k: v for k, v in _flat(config_io.to_dict(cfg)).items() if isinstance(v, (int, float, str, bool))}
        metrics = {k: float(v) for k, v in summary.items() if "/" in k and isinstance(v, (int, float))}
        self.tb.add_hparams(flat, metrics or {"steps": float(summary["steps"])}, run_name="hparams")

    def close(self) -> None:
        self.tb.close()


def _flat(values: dict, prefix: str = "") -> dict:
    """{"train": {"lr": 1e-3}} -> {"train.lr": 1e-3}."""
    out = {}
    for k, v in values.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def render_sample_grid(model: nn.Module, batch: dict[str, torch.Tensor], path: Path, count: int = 4) -> np.ndarray:
    """The method's pictures of `count` samples of the batch (`picture_rows`) as one grid, saved
    to `path`; the grid, for TensorBoard."""
    from qsgf.viz import grid_image, save_image

    canvas = grid_image(model.picture_rows({k: v[:count] for k, v in batch.items()}))
    save_image(canvas, path)
    return canvas


def evaluate(model: nn.Module, samples: PretrainSamples, count: int, device: torch.device | None = None) -> dict[str, float]:
    """The method's metrics on up to `count` held-out samples, evenly spread, as one batch on
    `device` (QGFS: novel-view PSNR / SSIM; CNN-AE: reconstruction PSNR; CURL: matching accuracy)."""
    if len(samples) == 0:
        return {}
    picks = np.linspace(0, len(samples) - 1, min(count, len(samples))).round().astype(int)
    batch = collate([samples[int(i)] for i in sorted(set(picks.tolist()))], device)
    if len(batch["rgb"]) < 2 and getattr(model, "needs_pairs", False):
        return {}
    return {f"eval/{k}": v for k, v in model.metrics(batch).items()}


def pretrain(cfg: PretrainConfig, resume: bool = True, progress: bool = True) -> dict:
    """Train (or resume) the run described by `cfg`; returns a summary. One run per `train.out`
    at a time (under torchrun, rank 0 holds the folder)."""
    if cfg.method not in METHODS:  # before the dataset is opened or anything written
        raise ValueError(f"method must be one of {list(METHODS)}, got {cfg.method!r}")
    if not str(cfg.train.out).strip():
        raise ValueError("train.out: give the run's folder, e.g. runs/pretrain (an empty path would write into the current folder)")
    if int(os.environ.get("RANK", "0")) != 0:
        return _pretrain(cfg, resume, progress)
    with exclusive(Path(cfg.train.out), "train.out", folder=True):
        return _pretrain(cfg, resume, progress)


def _pretrain(cfg: PretrainConfig, resume: bool, progress: bool) -> dict:
    from qsgf._splat import set_num_threads

    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    device = resolve_device(cfg.train.device, "train.device")
    if world > 1 and device.type == "cuda" and device.index is None:  # torchrun: one GPU per process
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")) % torch.cuda.device_count())
    if device.type == "cuda" and device.index is not None:
        torch.cuda.set_device(device)
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    # 0: the threads this process was given (torch's intra-op count: all cores for a command,
    # a worker's share under `qsgf experiment --set workers=N`), split among DDP processes.
    threads = cfg.train.threads or max(1, torch.get_num_threads() // world)
    set_num_threads(threads)
    torch.set_num_threads(threads)
    if cfg.train.retain_freed_memory:
        retain_freed_memory()

    resolved = resolve(cfg)
    cfg, semantics = resolved.config, resolved.semantics
    dataset = Path(cfg.data.dataset)
    inputs = inputs_of(resolved)
    own_teacher = METHODS[cfg.method].teacher
    teacher = own_teacher(cfg) if own_teacher is not None else None
    train_set = PretrainSamples(
        dataset, resolved.train_episodes, cfg.data.inputs, cfg.data.input_views, semantics, cfg.model.workspace, teacher, cfg.data.wrist
    )
    eval_set = (
        PretrainSamples(
            dataset, resolved.eval_episodes, cfg.data.inputs, cfg.data.input_views, semantics, cfg.model.workspace, teacher, cfg.data.wrist
        )
        if resolved.eval_episodes
        else None
    )

    global_batch = cfg.train.batch_size * world
    steps_per_epoch = len(train_set) // global_batch
    if steps_per_epoch == 0:
        raise ValueError(f"train.batch_size: {global_batch} samples per step, but the training split has only {len(train_set)}")
    total_steps = cfg.train.max_steps if cfg.train.max_steps > 0 else cfg.train.epochs * steps_per_epoch

    if cfg.train.precision == "bf16" and device.type == "cpu" and not cpu_bf16_units():
        warnings.warn(
            "train.precision = bf16 on a CPU without bfloat16 units (AMX / AVX-512 BF16): autocast then runs slower than fp32 "
            "(about 5x on an AMD EPYC, benches/RESULTS-pretrain.md); use fp32 here",
            stacklevel=2,
        )
    torch.manual_seed(cfg.train.seed)
    model = build_model(cfg).to(device)  # initialised on the CPU, then moved
    optimiser = torch.optim.Adam(model.parameters(), lr=cfg.train.lr)
    out = Path(cfg.train.out)
    check_run_folder(out)
    ckpt_path = out / "checkpoints" / "last.pt"
    step = 0
    if resume and ckpt_path.exists():
        state = load_checkpoint(ckpt_path, "resume checkpoint", (PRETRAINING_CHECKPOINT,))
        check_same_run(
            run_identity(state["config"]),
            run_identity(config_io.to_dict(cfg)),
            ckpt_path,
            "config",
            "use another train.out, or --restart to start over",
        )
        check_made_from(ckpt_path, state.get("inputs", {}), inputs, "use another train.out, or --restart to start over")
        model.load_state_dict(state["model"])
        optimiser.load_state_dict(state["optimizer"])
        step = state["step"]
    if world > 1:
        train_model = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    else:
        train_model = model
    is_main = rank == 0
    probe_data = None
    if is_main and cfg.train.probe_dataset:
        if model.encoder is None:
            raise ValueError(f"train.probe_dataset: method {cfg.method!r} has no encoder z to probe")
        from qsgf.linear_probe import ProbeData

        probe_data = ProbeData(cfg.train.probe_dataset, input_positions(cfg.data), int(cfg.data.ring_views), argument="train.probe_dataset")

    def probe_scalars() -> dict[str, float]:
        if probe_data is None:
            return {}
        result = probe_data.score(model.encoder, device)
        return {f"probe/{k}": v for k, v in result.items() if k != "alpha"}

    logger = None
    if is_main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps(config_io.to_dict(cfg), indent=2))
        logger = _Logger(out, step)

    def checkpoint() -> None:
        bad = [name for name, p in model.named_parameters() if not torch.isfinite(p).all()]
        if bad:
            raise RuntimeError(
                f"train: parameters {', '.join(bad[:3])} became NaN or infinite by step {step}; the run stops, "
                f"keeping the last good checkpoint ({ckpt_path}); check the data for non-finite values or lower train.lr"
            )
        if is_main:
            atomic_save(
                {
                    "model": model.state_dict(),
                    "optimizer": optimiser.state_dict(),
                    "step": step,
                    "config": config_io.to_dict(cfg),
                    "inputs": inputs,
                },
                ckpt_path,
                PRETRAINING_CHECKPOINT,
            )

    bar = progress_bar(total_steps, f"pretrain {cfg.method}", progress if is_main else False, initial=step)
    start_step, t0, last = step, time.perf_counter(), {}
    while step < total_steps:
        idx = batch_indices(step, steps_per_epoch, len(train_set), cfg.train.batch_size, cfg.train.seed, rank, world)
        batch = collate([train_set[i] for i in idx], device)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.train.precision == "bf16"):
            losses = train_model(batch, step)
        if not torch.isfinite(losses["total"]):
            bad = [k for k, v in losses.items() if not torch.isfinite(v).all()]
            raise RuntimeError(
                f"train: the loss is {float(losses['total'].detach())} at step {step + 1} ({', '.join(bad)}); the run stops, "
                f"keeping the last good checkpoint ({ckpt_path}); check the data for non-finite values or lower train.lr"
            )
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
            logger.tb.add_image(
                "samples", render_sample_grid(model, batch, out / "images" / f"step_{step:07d}.png"), step, dataformats="HWC"
            )
        if step % cfg.train.eval_every == 0 or step == total_steps:
            logger.scalars(
                step, {**(evaluate(model, eval_set, cfg.train.eval_samples, device) if eval_set is not None else {}), **probe_scalars()}
            )
        if step % cfg.train.checkpoint_every == 0 or step == total_steps:
            checkpoint()
    bar.close()
    summary = {
        "out": str(out),
        "steps": step,
        "resumed_from": start_step,
        "semantics": str(semantics) if semantics else None,
        "device": str(device),
        "train_samples": len(train_set),
        "seconds": time.perf_counter() - t0,
        **last,
    }
    if is_main:
        if eval_set is not None:
            summary.update(evaluate(model, eval_set, cfg.train.eval_samples, device))
        summary.update(probe_scalars())
        save_model(model, cfg, out / "model.pt", inputs, (train_set.height, train_set.width))
        logger.hparams(cfg, summary)
        logger.close()
    if world > 1:
        torch.distributed.destroy_process_group()
    return summary
