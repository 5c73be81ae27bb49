"""CNN-AE baseline (Finn et al. 2016, as the paper uses it): a convolutional autoencoder that
reconstructs its input views from z.

Decisions: the encoder is QGFS's Omega (same input, same latent size); the decoder mirrors
it: a linear layer to a 4x4 map, transposed convolutions up to the input size, and one
output per input view of RGB (sigmoid) and depth (metres / depth_scale); the loss is the
mean squared error of RGB plus that of depth over pixels with a surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from qsgf.model.encoder import EncoderConfig, MultiViewEncoder
from qsgf.model.losses import psnr


@dataclass
class CNNAEConfig:
    channels: int = 32
    depth_weight: float = 1.0


class CNNAE(nn.Module):
    def __init__(self, encoder: EncoderConfig, config: CNNAEConfig = CNNAEConfig()):
        super().__init__()
        self.encoder = MultiViewEncoder(encoder)
        self.config = config
        c, v = config.channels, encoder.views
        self.fc = nn.Linear(encoder.latent, 4 * c * 16)
        self.up = nn.Sequential(
            nn.ConvTranspose2d(4 * c, 2 * c, 4, stride=2, padding=1),
            nn.ReLU(),
            nn.ConvTranspose2d(2 * c, c, 4, stride=2, padding=1),
            nn.ReLU(),
            nn.ConvTranspose2d(c, c, 4, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(c, 4 * v, 3, padding=1),
        )

    def reconstruct(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """(rgb (B,V,H,W,3), depth (B,V,H,W) metres) decoded from z."""
        rgb = batch["rgb"]
        B, V, H, W, _ = rgb.shape
        z = self.encoder(rgb, batch["depth"], batch["K"], batch["cam2world"])
        x = self.up(self.fc(z).view(B, -1, 4, 4))
        x = F.interpolate(x, size=(H, W), mode="bilinear", align_corners=False).view(B, V, 4, H, W).permute(0, 1, 3, 4, 2)
        return torch.sigmoid(x[..., :3]), x[..., 3] * self.encoder.config.depth_scale

    def forward(self, batch: dict[str, torch.Tensor], step: int) -> dict[str, torch.Tensor]:
        rgb, depth = self.reconstruct(batch)
        valid = torch.isfinite(batch["depth"]) & (batch["depth"] > 0)
        target_depth = torch.where(valid, batch["depth"], torch.zeros_like(batch["depth"]))
        rgb_loss = ((rgb - batch["rgb"]) ** 2).mean()
        depth_loss = (((depth - target_depth) / self.encoder.config.depth_scale) ** 2 * valid).sum() / valid.sum().clamp_min(1)
        return {
            "total": rgb_loss + self.config.depth_weight * depth_loss,
            "rgb": rgb_loss,
            "depth": depth_loss,
            "psnr": torch.tensor(psnr(rgb.detach(), batch["rgb"])),
        }

    @torch.no_grad()
    def metrics(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        """Reconstruction PSNR of the input views' RGB."""
        rgb, _ = self.reconstruct(batch)
        return {"psnr": sum(psnr(rgb[i], batch["rgb"][i]) for i in range(len(rgb))) / len(rgb)}

    @torch.no_grad()
    def picture_rows(self, batch: dict[str, torch.Tensor]) -> list[list[torch.Tensor]]:
        """Per sample: the input views, then their reconstructions."""
        rgb, _ = self.reconstruct(batch)
        return [[*batch["rgb"][i], *rgb[i]] for i in range(len(rgb))]
