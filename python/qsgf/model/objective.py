"""QGFS as a pretraining method: the paper's losses on a batch of (input views, target view)
samples, held-out metrics and the pictures of `qsgf pretrain`. Every method of `qsgf
pretrain` (QGFS and the baselines) has this shape: `encoder`, `forward(batch, step)` ->
losses with "total", `metrics(batch)`, `picture_rows(batch)`."""

from __future__ import annotations

import torch
from torch import nn

from qsgf.model.losses import LossWeights, away_from, downsampled_gray, psnr, ssim, total_loss
from qsgf.model.qgfs import QGFS, QGFSConfig, Splats
from qsgf.model.views import Views


def batch_views(batch: dict[str, torch.Tensor]) -> Views:
    """The input views of a collated batch of pretraining samples."""
    return Views.of_steps(batch)


class QGFSObjective(nn.Module):
    def __init__(self, config: QGFSConfig, weights: LossWeights):
        super().__init__()
        self.qgfs = QGFS(config)
        self.weights = weights
        if weights.point_reconstruction > 0:
            if self.qgfs.encoder is None or not config.encoder.keypoints:
                raise ValueError("loss.point_reconstruction: needs feature points in z (model.encoder.keypoints > 0)")
            s = weights.point_target_size
            self.point_decoder = nn.Linear(self.qgfs.encoder.point_numbers, config.encoder.views * s * s)

    @property
    def encoder(self) -> nn.Module:
        """Omega (a property, so that its weights are stored once, under qgfs.encoder)."""
        return self.qgfs.encoder

    def render_target(self, batch: dict[str, torch.Tensor], views: Views | None = None, z: torch.Tensor | None = None):
        """The target view splatted with the Gaussians of the input views (`batch_views(batch)`
        when not given), decoded with z (encoded here when not given)."""
        views = batch_views(batch) if views is None else views
        z = self.qgfs.encode(views) if z is None else z
        H, W = batch["target_rgb"].shape[1:3]
        return self.qgfs.render(self.qgfs.splats(views, z), batch["target_K"], batch["target_cam2world"], W, H)

    def point_reconstruction(self, views: Views, z: torch.Tensor) -> torch.Tensor:
        """L_points = mean squared error of the input views (grayscale, point_target_size square)
        decoded by one linear layer from z's feature points (Finn et al.'s L_rec)."""
        B, V = views.rgb.shape[:2]
        s = self.weights.point_target_size
        decoded = self.point_decoder(z[:, : self.qgfs.encoder.point_numbers].float()).reshape(B, V, s, s)
        return ((decoded - downsampled_gray(views.rgb.float(), s)) ** 2).mean()

    @property
    def semantic(self) -> bool:
        """Whether the Gaussians carry semantic codes (not for GSRL, whose config has none)."""
        return self.qgfs.config.decoder.feature_dim > 0

    def render_with_distractors(self, batch: dict[str, torch.Tensor], views: Views, z: torch.Tensor):
        """The target view of each scene splatted with its own Gaussians and, beside them, those
        of the next scene of the batch, every Gaussian decoded with this scene's z; and which
        foreign Gaussians lie away from this scene's surfaces (`away_from`), with their opacities.

        A departure from the paper, `loss.distractors`. In the paper's objective the decoder
        sees each point's position and colour, which already say what the point is (a red
        point at the table's height is the cube), so z need not say where anything is. A
        foreign scene's points are true surfaces somewhere else (the cube where it lay in
        another episode, the arm in another pose); the rendering loss is only met when they
        turn transparent, and only z can tell them apart from this scene's own.
        """
        other = views.apply(lambda t: t.roll(1, dims=0))
        (p, pv), (q, qv) = self.qgfs.surface_points(views), self.qgfs.surface_points(other)
        own, foreign = self.qgfs.splats(views, z, (p, pv)), self.qgfs.splats(other, z, (q, qv))
        splats = Splats(*(torch.cat(pair, dim=1) for pair in zip(own, foreign)))
        H, W = batch["target_rgb"].shape[1:3]
        away = away_from(q.flatten(1, -2), qv.flatten(1), p.flatten(1, -2), pv.flatten(1), self.weights.distractor_gap)
        return self.qgfs.render(splats, batch["target_K"], batch["target_cam2world"], W, H), foreign.opacities[away]

    def forward(self, batch: dict[str, torch.Tensor], step: int) -> dict[str, torch.Tensor]:
        """L of the paper (`total_loss`); with `loss.distractors`, the render includes the next
        scene's Gaussians and, after the warm-up (like L_feat: the geometry is learnt first),
        L_away = mean -log(1 - o) over those away from this scene's surfaces is added with
        weight `distractor_weight`; with `loss.point_reconstruction`, that weight times
        L_points (`point_reconstruction`) from the first step."""
        views = batch_views(batch)
        z = self.qgfs.encode(views)
        distract = self.weights.distractors and len(batch["rgb"]) > 1
        out, away = self.render_with_distractors(batch, views, z) if distract else (self.render_target(batch, views, z), None)
        target_semantics = batch.get("target_semantics") if self.semantic else None
        with torch.autocast(out.features.device.type, enabled=False):  # SSIM's windows in float32 under bf16 training
            losses = total_loss(batch["target_rgb"], out.features[..., :3], target_semantics, out.features[..., 3:], step, self.weights)
            if away is not None and step >= self.weights.warmup_iterations:
                losses["away"] = -torch.log1p(-away.float().clamp(max=1 - 1e-6)).mean() if away.numel() else away.new_zeros(())
                losses["total"] = losses["total"] + self.weights.distractor_weight * losses["away"]
            if self.weights.point_reconstruction > 0:
                losses["points"] = self.point_reconstruction(views, z)
                losses["total"] = losses["total"] + self.weights.point_reconstruction * losses["points"]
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
