"""GSRL (Wang et al. 2024, "Reinforcement Learning with Generalizable Gaussian Splatting"): the
RGBD observation of every step is turned into 3-D Gaussians, and a point-based encoder over
those Gaussians is the RL state.

GSRL has no public code; from its paper and the QGFS paper's description of it:
  * Gaussians: every RGBD pixel is unprojected to a Gaussian centre with the pixel's colour,
    and a generalizable per-pixel network predicts its rotation, scale and opacity. Here that
    network is QGFS's query decoder and heads with no latent code and no semantic head
    (`gsrl_model_config`): the QGFS paper contrasts GSRL exactly by "no geometrical latent code
    and no semantic enhancement", so the two differ in nothing else. It is pretrained by
    `qsgf pretrain` (method "gsrl") with the rendering loss L_gs at a novel view.
  * State: a PointNet (shared per-point MLP, max pooling, a linear map; Qi et al. 2017) over a
    fixed number of the Gaussians (centre in workspace coordinates, colour, opacity, log
    scale, quaternion: 14 numbers each), trained from scratch by the RL loss, as in GSRL.
    The Gaussian network stays frozen during RL, so the Gaussians of a stored observation are
    computed once (`gaussian_points`) and the PointNet learns on them.
  * Decisions: the points are drawn uniformly among the Gaussians inside the workspace (with
    replacement when fewer exist), from a generator seeded per call so that an observation's
    sample is reproducible; the PointNet output passes LayerNorm and tanh (as the encoders of
    SAC-AE / DrQ) so that its scale stays fixed while it learns. GSRL's refinement of the
    Gaussians across time steps is left out (the paper's comparison does not depend on it).
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from qsgf.model.qgfs import QGFS, QGFSConfig
from qsgf.model.views import Views

POINT_FEATURES = 14  # centre 3, colour 3, opacity 1, log scale 3, quaternion 4


def gsrl_model_config(model: QGFSConfig) -> QGFSConfig:
    """QGFS's configuration without the latent code and the semantic head."""
    return dataclasses.replace(
        model, encoder=dataclasses.replace(model.encoder, latent=0), decoder=dataclasses.replace(model.decoder, feature_dim=0)
    )


@torch.no_grad()
def gaussian_points(qgfs: QGFS, views: Views, count: int, seed: int = 0) -> torch.Tensor:
    """(B, count, 14) Gaussians of each sample's views: centres as (x - scene_center) /
    scene_scale, colours, opacities, log scales, quaternions. Padding Gaussians (no depth, or
    outside the workspace) are never drawn; a sample without any gives zeros."""
    splats = qgfs.splats(views, qgfs.encode(views))
    per_point = torch.cat(
        [
            (splats.means - qgfs.scene_center) / qgfs.config.scene_scale,
            splats.colours,
            splats.opacities[..., None],
            splats.scales.log(),
            splats.quats,
        ],
        dim=-1,
    )
    out = per_point.new_zeros(len(per_point), count, POINT_FEATURES)
    generator = torch.Generator().manual_seed(seed)
    for b in range(len(per_point)):
        candidates = torch.nonzero(splats.opacities[b] > 0).squeeze(-1)
        if len(candidates) == 0:
            continue
        pick = (
            torch.randint(len(candidates), (count,), generator=generator)
            if len(candidates) < count
            else torch.randperm(len(candidates), generator=generator)[:count]
        )
        out[b] = per_point[b, candidates[pick.to(candidates.device)]]
    return out


class PointNetEncoder(nn.Module):
    """(B, N, 14) Gaussians -> (B, latent): shared MLP, max over points, linear, LayerNorm, tanh."""

    def __init__(self, latent: int, hidden: tuple[int, ...] = (64, 128, 256)):
        super().__init__()
        layers: list[nn.Module] = []
        width = POINT_FEATURES
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU(inplace=True)]  # in place: nothing else reads a Linear's output
            width = h
        self.per_point = nn.Sequential(*layers)
        self.head = nn.Sequential(nn.Linear(width, latent), nn.LayerNorm(latent), nn.Tanh())

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """head(max over points of per_point(points)), with the last layer's bias and ReLU
        taken after the max: max_n relu(W x_n + b) = relu(max_n (W x_n) + b), since adding b
        and ReLU are monotone. The same function (to float rounding) without a bias copy, a
        ReLU and their backward over every point's widest features, the largest tensors of
        an RL step (2-3x faster forward+backward at batch 100 x 512 points). Where points tie
        for the max, `max` sends the gradient to one of them instead of sharing it; tied
        points have the same features, so the parameters' gradients are the same."""
        *lead, n, f = points.shape
        last = self.per_point[-2]
        x = self.per_point[:-2](points.reshape(-1, f))
        h = torch.nn.functional.linear(x, last.weight).view(*lead, n, -1)
        return self.head(torch.relu(h.max(dim=-2).values + last.bias))
