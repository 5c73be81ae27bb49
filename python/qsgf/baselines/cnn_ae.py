"""CNN-AE baseline: the deep spatial autoencoder of Finn et al. 2016 ("Deep Spatial Autoencoders
for Visuomotor Learning"), the CNN-AE the paper compares with, in its multi-view form.

Per view, three convolutions (7x7 stride 2, then 5x5, 5x5; ReLU) give C feature maps; a
spatial softmax turns each map into the expected image position of its activation, a
feature point (x, y) in [-1, 1]:

    s_cij = exp(a_cij / alpha) / sum_i'j' exp(a_ci'j' / alpha),   f_c = (sum_ij s_cij x_j, sum_ij s_cij y_i)

with a learned temperature alpha. z, the RL state, is the feature points of every view, (x, y)
of channel 0, 1, ... of view 0, then view 1, ...: `latent` = 2 * C * views numbers. A single
linear layer decodes z to each view's image, downsampled (area averaging) to `target_size`
square and in grayscale, and the loss is the squared reconstruction error (Finn's L_rec).

Departures, each for a reason:
  * the views share one convolution stack (the same feature detectors in every camera);
  * the input is RGB only, as in Finn's paper; depth and cameras are not used;
  * Finn's smoothness penalty on the points' acceleration needs three consecutive frames per
    sample; the pretraining samples are single time steps, so it is left out;
  * Finn prunes feature points of low presence after training; all are kept here (the RL
    networks standardise and weigh them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import torch
import torch.nn.functional as F
from torch import nn

from qsgf.config import Range
from qsgf.model.encoder import EncoderConfig, feature_point_maps, spatial_softmax
from qsgf.model.losses import downsampled_gray, psnr


@dataclass
class CNNAEConfig:
    channels: Annotated[int, Range(ge=1, le=4096)] = 32  # width of the first two convolutions (Finn: 64, 32)
    # The reconstruction target's side in pixels (Finn: 60, from 240): at most the largest view a
    # camera renders (env.size <= 2048); the linear decoder has points x side^2 weights.
    target_size: Annotated[int, Range(ge=1, le=2048)] = 32


class SpatialEncoder(nn.Module):
    """(rgb (B,V,H,W,3), depth, K, cam2world) -> z (B, latent): the feature points of every
    view. depth, the cameras and a segmentation are accepted (the interface every scene encoder
    has) and unused."""

    def __init__(self, encoder: EncoderConfig, channels: int = 32):
        super().__init__()
        points = encoder.latent // (2 * encoder.views)
        if points < 1 or points * 2 * encoder.views != encoder.latent:
            raise ValueError(
                f"model.encoder.latent: CNN-AE's z is 2 numbers per feature point per view; "
                f"{encoder.latent} is not a multiple of 2 x {encoder.views} views"
            )
        self.config = encoder
        self.points = points
        self.convs = feature_point_maps(3, channels, points)
        self.log_temperature = nn.Parameter(torch.zeros(()))

    def forward(
        self, rgb: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, cam2world: torch.Tensor, segmentation: torch.Tensor | None = None
    ) -> torch.Tensor:
        B, V, H, W, _ = rgb.shape
        if V != self.config.views:
            raise ValueError(f"rgb: the encoder was built for {self.config.views} views, got {V}")
        maps = self.convs(rgb.reshape(B * V, H, W, 3).permute(0, 3, 1, 2))
        return spatial_softmax(maps, self.log_temperature.exp()).reshape(B, V * self.points * 2)


class CNNAE(nn.Module):
    def __init__(self, encoder: EncoderConfig, config: CNNAEConfig = CNNAEConfig()):
        super().__init__()
        self.encoder = SpatialEncoder(encoder, config.channels)
        self.config = config
        self.decoder = nn.Linear(encoder.latent, encoder.views * config.target_size**2)

    def target(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, V, s, s), s = target_size: each input view in grayscale, area-averaged to s x s."""
        return downsampled_gray(batch["rgb"], self.config.target_size)

    def reconstruct(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, V, s, s) decoded from z by one linear layer."""
        B, V = batch["rgb"].shape[:2]
        s = self.config.target_size
        z = self.encoder(batch["rgb"], batch["depth"], batch["K"], batch["cam2world"])
        return self.decoder(z).reshape(B, V, s, s)

    def forward(self, batch: dict[str, torch.Tensor], step: int) -> dict[str, torch.Tensor]:
        rec, target = self.reconstruct(batch), self.target(batch)
        loss = ((rec - target) ** 2).mean()
        return {"total": loss, "rec": loss, "psnr": torch.tensor(psnr(rec.detach().clamp(0, 1), target))}

    @torch.no_grad()
    def metrics(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        """PSNR of the downsampled grayscale reconstruction of the input views."""
        rec, target = self.reconstruct(batch).clamp(0, 1), self.target(batch)
        return {"psnr": sum(psnr(rec[i], target[i]) for i in range(len(rec))) / len(rec)}

    @torch.no_grad()
    def picture_rows(self, batch: dict[str, torch.Tensor]) -> list[list[torch.Tensor]]:
        """Per sample: the input views, their grayscale targets, then their reconstructions,
        the last two enlarged (nearest) to the input size so that every picture has one size."""
        rec, target = self.reconstruct(batch).clamp(0, 1), self.target(batch)
        H, W = batch["rgb"].shape[2:4]

        def gray(t: torch.Tensor) -> torch.Tensor:  # (V, s, s) -> (V, H, W, 3)
            return F.interpolate(t[:, None], size=(H, W), mode="nearest")[:, 0, ..., None].expand(-1, H, W, 3)

        return [[*batch["rgb"][i], *gray(target[i]), *gray(rec[i])] for i in range(len(rec))]
