"""The z swap: does a pretrained QGFS decoder use its latent z?

A decoder that ignores z renders as well with another scene's z. Held-out target views are
rendered three ways, each from the sample's own input views (the Gaussians' positions and
colours are its unprojected pixels) at its own target camera; only the z of the query decoder
f_local = Q_d(gamma(x) (+) z) (paper eq. "query decoder"; the rotation, scale, opacity and
semantic code of every Gaussian are read off f_local) changes: the sample's own z, the z of
another held-out state (`partners`), and z = 0. Each is scored by the held-out metrics of
pretraining (novel-view PSNR and SSIM, `qsgf.model.losses`) and, where the model renders
semantic codes and the samples have HSE maps, the L1 of the rendered against the target
semantic maps; the drops own - swapped and own - zero say how much of the rendering z decides.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch import nn

from qsgf.model.losses import psnr, ssim
from qsgf.model.objective import QGFSObjective, batch_views

CONDITIONS = ("own", "swapped", "zero")


def z_decoder(model: nn.Module, method: str = "") -> QGFSObjective:
    """`model` when it is QGFS's objective with an encoder (its decoder reads z), else a
    one-line ValueError naming the method (`method`, or the model's class)."""
    if isinstance(model, QGFSObjective) and model.qgfs.encoder is not None:
        return model
    why = "has no latent z (model.encoder.latent = 0)" if isinstance(model, QGFSObjective) else "has no Gaussian decoder conditioned on z"
    raise ValueError(f"z swap: method {method or type(model).__name__!r} {why}; the test is for QGFS")


def spread_picks(length: int, count: int) -> list[int]:
    """Up to `count` of `length` sample indices, evenly spread: the samples that
    `qsgf.pretraining.train.evaluate` scores, so that the own-z figures are the held-out
    PSNR and SSIM that pretraining logs."""
    if length == 0:
        return []
    return sorted(set(np.linspace(0, length - 1, min(count, length)).round().astype(int).tolist()))


def partners(states: Sequence[tuple[int, int]]) -> list[int]:
    """For each of n samples, given by its (episode, step), the sample whose z it is rendered
    with: the first of i + n // 2, i + n // 2 + 1, ... (mod n) from another episode, or where
    none is, from another step of the same episode."""
    n = len(states)
    if len(set(states)) < 2:
        raise ValueError(f"z swap: the {n} held-out samples show {len(set(states))} state(s); another scene's z needs two at least")
    out = []
    for i, state in enumerate(states):
        order = [(i + n // 2 + k) % n for k in range(n)]
        out.append(([j for j in order if states[j][0] != state[0]] or [j for j in order if states[j] != state])[0])
    return out


def _scores(features: torch.Tensor, batch: dict[str, torch.Tensor], semantic: bool) -> dict[str, float]:
    """Mean per-sample PSNR and SSIM of the rendered RGB (as QGFSObjective.metrics) and, with
    `semantic`, the mean L1 of the rendered semantic codes against target_semantics."""
    rgb, target = features[..., :3].clamp(0, 1), batch["target_rgb"]
    p = [psnr(rgb[i], target[i]) for i in range(len(rgb))]
    s = [float(ssim(rgb[i : i + 1], target[i : i + 1])) for i in range(len(rgb))]
    out = {"psnr": sum(p) / len(p), "ssim": sum(s) / len(s)}
    if semantic:
        errors = [float((features[i, ..., 3:] - batch["target_semantics"][i]).abs().mean()) for i in range(len(rgb))]
        out["semantic_l1"] = sum(errors) / len(errors)
    return out


@torch.no_grad()
def z_swap(model: nn.Module, samples, count: int = 16, method: str = "") -> dict:
    """The z swap on up to `count` of `samples` (a PretrainSamples, or anything with its items
    and its `index` of (episode, step, group)), evenly spread (`spread_picks`), as one batch on
    the model's device. Returns per condition of CONDITIONS {psnr, ssim[, semantic_l1]}, `drop_swapped`
    and `drop_zero` (own minus that condition, per metric: for semantic_l1, an error, a
    decoder that uses z gives a negative drop), how many samples and how many of their
    partners came from another episode, and the mean |z_own - z_swapped| / |z_own|."""
    objective = z_decoder(model, method)
    picks = spread_picks(len(samples), count)
    states = [tuple(int(v) for v in samples.index[i][:2]) for i in picks]
    other = partners(states)
    device = next(objective.parameters()).device
    items = [samples[i] for i in picks]
    batch = {k: torch.stack([item[k] for item in items]).to(device) for k in items[0]}
    views = batch_views(batch)
    z = objective.qgfs.encode(views)
    swapped = z[torch.tensor(other, device=z.device)]
    semantic = objective.semantic and "target_semantics" in batch
    result = {
        name: _scores(objective.render_target(batch, views, latent).features, batch, semantic)
        for name, latent in zip(CONDITIONS, (z, swapped, torch.zeros_like(z)))
    }
    for name in CONDITIONS[1:]:
        result[f"drop_{name}"] = {k: result["own"][k] - result[name][k] for k in result["own"]}
    distance = (z - swapped).float().norm(dim=1) / z.float().norm(dim=1).clamp_min(1e-12)
    return {
        "samples": len(picks),
        "pairs_across_episodes": sum(states[i][0] != states[j][0] for i, j in enumerate(other)),
        "z_relative_distance": float(distance.mean()),
        **result,
    }
