"""CURL baseline (Srinivas, Laskin and Abbeel 2020), in the multi-view adaptation the paper uses:
a contrastive objective between two random crops of the same multi-view observation.

    q = Omega(aug1(o)),  k = Omega_key(aug2(o)),  logits = q W k^T,  loss = CE(logits, diagonal)

The key encoder is a momentum (EMA, tau = 0.05 as CURL's code) copy of the query encoder,
W a learnt bilinear similarity; the other states of the batch are the negatives.
CURL is defined by this loss trained *during RL*, beside the critic's: `contrastive_loss` and
`momentum_update` are shared by this pretraining module (the warm start) and the RL encoder
`qsgf.rl.encoders.CURLSceneEncoder`.
Decisions: the crop is CURL's random crop written as a random shift (pad by `shift` pixels
with the border, crop back to the input size; 84 of 100 px in CURL, +-4 of 64 px here), drawn
for every view independently with the camera's principal point moved with it; the encoder is
QGFS's Omega; augmentation draws come from (seed, step), so that a resumed run repeats them.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Annotated

import torch
import torch.nn.functional as F
from torch import nn

from qsgf.config import Range
from qsgf.model.encoder import EncoderConfig, MultiViewEncoder

# The largest random shift, in pixels: CURL crops 84 of 100 px (+-8); a shift of a view's whole
# width (64-128 px here) would leave crops of nothing but its replicated border.
MAX_SHIFT = 64


@dataclass
class CURLConfig:
    shift: Annotated[int, Range(ge=0, le=MAX_SHIFT)] = 4  # pixels each way; 0: no augmentation
    momentum: Annotated[float, Range(gt=0, le=1)] = 0.05  # the key encoder's EMA rate, a share (key <- key + momentum (query - key))
    seed: Annotated[int, Range(ge=0, le=2**32 - 1)] = 0  # each step's draws are seeded with seed * 1_000_003 + step, in 64 bits


def random_shift(batch: dict[str, torch.Tensor], shift: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
    """Each view shifted by (dx, dy) in [-shift, shift] pixels, content moving with K."""
    rgb, depth, K = batch["rgb"], batch["depth"], batch["K"]
    B, V, H, W, _ = rgb.shape
    x = torch.cat([rgb, depth[..., None]], -1).reshape(B * V, H, W, 4).permute(0, 3, 1, 2)
    x = F.pad(x, (shift, shift, shift, shift), mode="replicate")
    offsets = torch.randint(0, 2 * shift + 1, (B * V, 2), generator=generator)
    crops = torch.stack([x[i, :, oy : oy + H, ox : ox + W] for i, (ox, oy) in enumerate(offsets.tolist())])
    crops = crops.permute(0, 2, 3, 1).reshape(B, V, H, W, 4)
    K = K.clone()
    offsets = offsets.to(K.device)  # drawn on the CPU (its generator), whatever the device
    K[..., 0, 2] -= (offsets[:, 0] - shift).view(B, V).to(K.dtype)
    K[..., 1, 2] -= (offsets[:, 1] - shift).view(B, V).to(K.dtype)
    return {**batch, "rgb": crops[..., :3], "depth": crops[..., 3], "K": K}


def contrastive_logits(
    encoder: nn.Module,
    key_encoder: nn.Module,
    W: torch.Tensor,
    batch: dict[str, torch.Tensor],
    shift: int,
    generator: torch.Generator,
    query: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict | None, dict]:
    """CURL's bilinear similarities q W k^T (B, B) between the query encoder's latents q of one
    random shift of each sample (the anchor) and the key encoder's k (no gradient) of another,
    shifted by their row maximum (CURL's code; the loss is unchanged), with the two augmented
    batches. `query`: q when the caller has it (in RL, the latents of the shift the critic
    learns on); the anchor is then not drawn here and comes back as None."""
    if query is None:
        anchor = random_shift(batch, shift, generator)
        q = encoder(anchor["rgb"], anchor["depth"], anchor["K"], anchor["cam2world"])
    else:
        anchor, q = None, query
    positive = random_shift(batch, shift, generator)
    with torch.no_grad():
        k = key_encoder(positive["rgb"], positive["depth"], positive["K"], positive["cam2world"])
    logits = q @ W @ k.T
    return logits - logits.max(dim=1, keepdim=True).values.detach(), anchor, positive


def contrastive_loss(logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """InfoNCE: cross-entropy of each row's own sample (the diagonal) against the batch's others;
    and the top-1 matching accuracy."""
    labels = torch.arange(len(logits), device=logits.device)
    return F.cross_entropy(logits, labels), (logits.argmax(1) == labels).float().mean()


@torch.no_grad()
def momentum_update(encoder: nn.Module, key_encoder: nn.Module, momentum: float) -> None:
    """key <- (1 - momentum) key + momentum query, parameter by parameter."""
    for p, kp in zip(encoder.parameters(), key_encoder.parameters()):
        kp.lerp_(p, momentum)


class CURL(nn.Module):
    needs_pairs = True  # its matching accuracy needs >= 2 samples (each is the others' negative)

    def __init__(self, encoder: EncoderConfig, config: CURLConfig = CURLConfig()):
        super().__init__()
        self.encoder = MultiViewEncoder(encoder)
        self.key_encoder = copy.deepcopy(self.encoder).requires_grad_(False)
        self.W = nn.Parameter(torch.randn(encoder.latent, encoder.latent) * 0.01)
        self.config = config

    def logits(self, batch: dict[str, torch.Tensor], generator: torch.Generator) -> tuple[torch.Tensor, dict, dict]:
        return contrastive_logits(self.encoder, self.key_encoder, self.W, batch, self.config.shift, generator)

    def forward(self, batch: dict[str, torch.Tensor], step: int) -> dict[str, torch.Tensor]:
        if len(batch["rgb"]) < 2:
            raise ValueError("train.batch_size: CURL needs at least 2 samples per batch (the others are its negatives)")
        momentum_update(self.encoder, self.key_encoder, self.config.momentum)  # with the last optimiser step's weights
        g = torch.Generator().manual_seed(self.config.seed * 1_000_003 + step)
        logits, _, _ = self.logits(batch, g)
        loss, accuracy = contrastive_loss(logits)
        return {"total": loss, "contrastive": loss, "accuracy": accuracy}

    @torch.no_grad()
    def metrics(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        """Top-1 accuracy of matching each crop to its own state among the batch's states."""
        logits, _, _ = self.logits(batch, torch.Generator().manual_seed(12345))
        return {"accuracy": float(contrastive_loss(logits)[1])}

    @torch.no_grad()
    def picture_rows(self, batch: dict[str, torch.Tensor]) -> list[list[torch.Tensor]]:
        """Per sample: the anchor crops of the views, then the positive crops."""
        _, a, p = self.logits(batch, torch.Generator().manual_seed(0))
        return [[*a["rgb"][i], *p["rgb"][i]] for i in range(len(batch["rgb"]))]
