"""QGFS as a pretraining method: the paper's losses on a batch of (input views, target view)
samples, held-out metrics and the pictures of `qsgf pretrain`. Every method of `qsgf
pretrain` (QGFS and the baselines) has this shape: `encoder`, `forward(batch, step)` ->
losses with "total", `metrics(batch)`, `picture_rows(batch)`."""

from __future__ import annotations

import torch
from torch import nn

from qsgf.model.losses import LossWeights, psnr, ssim, total_loss
from qsgf.model.qgfs import QGFS, QGFSConfig
from qsgf.model.views import Views


def batch_views(batch: dict[str, torch.Tensor]) -> Views:
    """The input views of a collated batch of pretraining samples."""
    return Views.of_steps(batch)


class QGFSObjective(nn.Module):
    def __init__(self, config: QGFSConfig, weights: LossWeights):
        super().__init__()
        self.qgfs = QGFS(config)
        self.weights = weights

    @property
    def encoder(self) -> nn.Module:
        """Omega (a property, so that its weights are stored once, under qgfs.encoder)."""
        return self.qgfs.encoder

    def render_target(self, batch: dict[str, torch.Tensor]):
        H, W = batch["target_rgb"].shape[1:3]
        return self.qgfs(batch_views(batch), batch["target_K"], batch["target_cam2world"], W, H)[1]

    @property
    def semantic(self) -> bool:
        """Whether the Gaussians carry semantic codes (not for GSRL, whose config has none)."""
        return self.qgfs.config.decoder.feature_dim > 0

    def forward(self, batch: dict[str, torch.Tensor], step: int) -> dict[str, torch.Tensor]:
        out = self.render_target(batch)
        target_semantics = batch.get("target_semantics") if self.semantic else None
        losses = total_loss(batch["target_rgb"], out.features[..., :3], target_semantics, out.features[..., 3:], step, self.weights)
        losses["psnr"] = torch.tensor(psnr(out.features[..., :3].detach().clamp(0, 1), batch["target_rgb"]))
        return losses

    @torch.no_grad()
    def metrics(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        """Novel-view PSNR and SSIM of the rendered target RGB, averaged over samples."""
        rgb = self.render_target(batch).features[..., :3].clamp(0, 1)
        p = [psnr(rgb[i], batch["target_rgb"][i]) for i in range(len(rgb))]
        s = [float(ssim(rgb[i : i + 1], batch["target_rgb"][i : i + 1])) for i in range(len(rgb))]
        return {"psnr": sum(p) / len(p), "ssim": sum(s) / len(s)}

    @torch.no_grad()
    def picture_rows(self, batch: dict[str, torch.Tensor]) -> list[list[torch.Tensor]]:
        """Per sample: inputs | target | rendered RGB | target semantics | rendered semantics | depth."""
        from qsgf.viz import codes_to_rgb, depth_to_gray

        out = self.render_target(batch)
        rows = []
        for i in range(len(batch["rgb"])):
            row = [*batch["rgb"][i], batch["target_rgb"][i], out.features[i, ..., :3].clamp(0, 1)]
            if self.semantic:
                if "target_semantics" in batch:
                    row.append(codes_to_rgb(batch["target_semantics"][i]))
                row.append(codes_to_rgb(out.features[i, ..., 3:]))
            row.append(depth_to_gray(out.depth[i], out.alpha[i]))
            rows.append(row)
        return rows
