"""The multi-view RGBD encoder Omega of the paper (eq. "multi-view encoder"): z = Omega(o^{1:V}, K^{1:V}).

Architecture as the paper's appendix describes it: the V views' RGB and depth are concatenated
along channels and fed to a 4x4 convolution, a feature-extraction block, two residual blocks and
a fully connected layer. Decisions where the paper is silent:
  * depth enters as metres / `depth_scale`, 0 where there is no surface;
  * the feature-extraction block is two stride-2 3x3 convolutions with GroupNorm and ReLU;
  * an adaptive average pool to 4x4 before the fully connected layer makes the encoder work at
    any image size (64-128 px here, larger on a GPU);
  * the cameras ("K^i" in the paper, a 3x4 projection) enter the fully connected layer as each
    view's world->camera rotation and translation (12 numbers) and its intrinsics normalised by
    the image size (fx/W, fy/H, cx/W, cy/H), so that z knows where every view was taken from;
  * z is the output of the last linear layer, unbounded (RL heads normalise it themselves).

`keypoints` (0, the paper's encoder, by default) is a departure: the first 2 * keypoints * views
numbers of z become feature points, per view the expected image position (x, y) in [-1, 1] of
each of `keypoints` maps, under a spatial softmax with a learned temperature (Finn et al.'s
points, `spatial_softmax`). The maps come from Finn's three convolutions (`feature_point_maps`),
which every view goes through on its own, with the same weights (each camera's RGB-D alone: a
position in one view's map is a position in that camera's image, which a map over the stacked
views would not be). The paper's pooled head gives the remaining latent - 2 * keypoints * views
numbers; when the points fill the latent there is no pooled head and z is the points alone
(the cameras then do not enter z: the views must come from the cameras the encoder was
trained with). The paper's head averages the last maps over a 4x4 grid before its linear
layer, so where an object lies in the image reaches z only as far as a coarse pool keeps it; a
feature point is an image position by construction (docs/RESULTS.md, "What z carries").

`keypoint_space = "world"` (a further departure) lifts every feature point into the world: its
expected depth under the same softmax, d_c = sum_ij s_cij D_ij (D the view's metric depth at the
maps' resolution), unprojects its image position through the view's camera,
X_c = cam2world (d_c K^-1 (u_c, v_c, 1)), and z holds (X, Y, Z) metres of each point instead of
(x, y): 3 * keypoints * views numbers. Two views' image positions determine a point's place only
through a nonlinear triangulation; the world point is where it is, so that one point on the can
is the can's position, linearly (`world_points`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

import torch
from torch import nn

from qsgf.config import Range


@dataclass
class EncoderConfig:
    views: Annotated[int, Range(ge=1, le=64)] = 2
    # Beyond these a layer's weights alone take gigabytes (the decoder's widths stop at 4096 too).
    latent: Annotated[int, Range(ge=1, le=8192)] = 256
    channels: Annotated[int, Range(ge=1, le=4096)] = 32
    depth_scale: Annotated[float, Range(gt=0)] = 2.0
    # Whether the views' depth enters the network; False: RGB only (the NeRF baselines, as
    # their papers), and the depth given is not read.
    depth: bool = True
    # An extra input channel per view, a mask (NeRF-RL's per-object encoder).
    mask: bool = False
    # A departure from the paper (module docstring): feature points per view at the front of z.
    keypoints: Annotated[int, Range(ge=0, le=4096)] = 0
    # Where those points are: "image", (x, y) in [-1, 1]; "world", (X, Y, Z) metres (module docstring).
    keypoint_space: Literal["image", "world"] = "image"


def spatial_softmax(maps: torch.Tensor, temperature: torch.Tensor, with_weights: bool = False):
    """(B, C, H, W) activations -> (B, C, 2) expected (x, y) of each channel's softmax over
    pixels, x from -1 (left column) to 1 (right), y from -1 (top row) to 1 (bottom):
    s_cij = exp(a_cij / T) / sum_i'j' exp(a_ci'j' / T), f_c = (sum_ij s_cij x_j, sum_ij s_cij y_i);
    with `with_weights`, also the softmax s (B, C, H, W)."""
    B, C, H, W = maps.shape
    weights = torch.softmax(maps.reshape(B, C, H * W) / temperature, dim=-1).reshape(B, C, H, W)
    xs = torch.linspace(-1.0, 1.0, W, dtype=maps.dtype, device=maps.device)
    ys = torch.linspace(-1.0, 1.0, H, dtype=maps.dtype, device=maps.device)
    points = torch.stack([(weights.sum(2) * xs).sum(-1), (weights.sum(3) * ys).sum(-1)], dim=-1)
    return (points, weights) if with_weights else points


def world_points(
    weights: torch.Tensor, points: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, cam2world: torch.Tensor, size: tuple[int, int]
) -> torch.Tensor:
    """(N, C, 3) world position of each feature point: `weights` (N, C, h, w) its softmax over
    the maps' pixels, `points` (N, C, 2) its expected (x, y) in [-1, 1] (`spatial_softmax`),
    `depth` (N, H, W) the view's metric depth (0 where no surface), `K` (N, 3, 3) and
    `cam2world` (N, 4, 4, OpenCV axes) its camera, `size` (H, W) its image. The expected depth
    d = sum_ij s_ij D_ij reads D area-averaged to the maps' resolution; x = -1 / 1 are the
    centres of the maps' first and last columns, map column j covering image columns
    [j W/w, (j + 1) W/w) with pixel edges at whole numbers (qsgf.geometry.unproject_depth's
    convention); the point is d K^-1 (u, v, 1) in the camera, moved into the world."""
    N, C, h, w = weights.shape
    H, W = size
    coarse = torch.nn.functional.adaptive_avg_pool2d(depth[:, None], (h, w))[:, 0]
    d = (weights * coarse[:, None]).sum((2, 3))  # (N, C)
    u = ((points[..., 0] + 1) / 2 * (w - 1) + 0.5) * (W / w)  # map column j's centre: (j + 1/2) W/w
    v = ((points[..., 1] + 1) / 2 * (h - 1) + 0.5) * (H / h)
    K = K.to(d.dtype)
    camera = torch.stack([(u - K[:, None, 0, 2]) / K[:, None, 0, 0] * d, (v - K[:, None, 1, 2]) / K[:, None, 1, 1] * d, d], dim=-1)
    c2w = cam2world.to(d.dtype)
    return torch.einsum("nij,ncj->nci", c2w[:, :3, :3], camera) + c2w[:, None, :3, 3]


def feature_point_maps(inputs: int, channels: int, points: int) -> nn.Sequential:
    """Finn et al.'s convolutions before the spatial softmax: (B, inputs, H, W) -> (B, points,
    H/2, W/2) through a 7x7 stride-2 convolution of 2 * channels, then 5x5 of channels and 5x5
    of points, ReLU between them."""
    return nn.Sequential(
        nn.Conv2d(inputs, 2 * channels, 7, stride=2, padding=3),
        nn.ReLU(),
        nn.Conv2d(2 * channels, channels, 5, padding=2),
        nn.ReLU(),
        nn.Conv2d(channels, points, 5, padding=2),
    )


class ResidualBlock(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(channels, channels, 3, padding=1),
            nn.GroupNorm(8, channels),
            nn.ReLU(),
            nn.Conv2d(channels, channels, 3, padding=1),
            nn.GroupNorm(8, channels),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(x + self.body(x))


def camera_features(K: torch.Tensor, cam2world: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """(B, V, 16): world->camera [R | t] flattened, then fx/W, fy/H, cx/W, cy/H."""
    viewmat = torch.linalg.inv(cam2world)
    size = K.new_tensor([width, height])
    intr = torch.cat([K[..., [0, 1], [0, 1]] / size, K[..., :2, 2] / size], dim=-1)
    return torch.cat([viewmat[..., :3, :].flatten(-2), intr], dim=-1)


class MultiViewEncoder(nn.Module):
    """(rgb (B,V,H,W,3) in [0,1], depth (B,V,H,W) metres, K (B,V,3,3), cam2world (B,V,4,4)) -> z (B, latent)."""

    def __init__(self, config: EncoderConfig = EncoderConfig()):
        super().__init__()
        self.config = config
        c = config.channels
        self.inputs = 3 + int(config.depth) + int(config.mask)  # channels per view
        points = self.point_numbers
        if points > config.latent:
            raise ValueError(
                f"model.encoder.keypoints: {points // (config.keypoints * config.views)} x {config.keypoints} feature points x "
                f"{config.views} views do not fit in a latent of {config.latent}"
            )
        if config.keypoints:
            self.keypoint_maps = feature_point_maps(self.inputs, c, config.keypoints)
            self.log_temperature = nn.Parameter(torch.zeros(()))
        self.pooled = config.latent - points  # how many numbers of z the paper's pooled head gives
        if self.pooled:
            self.stem = nn.Sequential(nn.Conv2d(self.inputs * config.views, c, 4, stride=2, padding=1), nn.ReLU())
            self.features = nn.Sequential(
                nn.Conv2d(c, 2 * c, 3, stride=2, padding=1),
                nn.GroupNorm(8, 2 * c),
                nn.ReLU(),
                nn.Conv2d(2 * c, 4 * c, 3, stride=2, padding=1),
                nn.GroupNorm(8, 4 * c),
                nn.ReLU(),
            )
            self.residual = nn.Sequential(ResidualBlock(4 * c), ResidualBlock(4 * c))
            self.pool = nn.AdaptiveAvgPool2d(4)
            self.fc = nn.Linear(4 * c * 16 + 16 * config.views, self.pooled)

    @property
    def point_numbers(self) -> int:
        """How many numbers at the front of z are feature point coordinates: 2 (image) or 3
        (world) * keypoints * views."""
        return (3 if self.config.keypoint_space == "world" else 2) * self.config.keypoints * self.config.views

    def forward(
        self,
        rgb: torch.Tensor,
        depth: torch.Tensor,
        K: torch.Tensor,
        cam2world: torch.Tensor,
        segmentation: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """`segmentation` is accepted (every scene encoder's interface) and not read; `mask`
        (B, V, H, W) in [0, 1] is the extra channel of an encoder built with `mask` (NeRF-RL's
        object encoder: the object's pixels)."""
        B, V, H, W, _ = rgb.shape
        if V != self.config.views:
            raise ValueError(f"rgb: the encoder was built for {self.config.views} views, got {V}")
        if (mask is None) == self.config.mask:
            raise ValueError("mask: give it exactly when the encoder was built with a mask channel (EncoderConfig.mask)")
        x = rgb
        if self.config.depth:
            d = torch.where(torch.isfinite(depth) & (depth > 0), depth, torch.zeros_like(depth)) / self.config.depth_scale
            x = torch.cat([rgb, d[..., None]], dim=-1)  # (B, V, H, W, 4)
        if mask is not None:
            x = torch.cat([x, mask[..., None].to(x.dtype)], dim=-1)
        per_view = x.permute(0, 1, 4, 2, 3)  # (B, V, inputs, H, W)
        parts = []
        if self.config.keypoints:
            maps = self.keypoint_maps(per_view.reshape(B * V, self.inputs, H, W))
            points, weights = spatial_softmax(maps, self.log_temperature.exp(), with_weights=True)
            if self.config.keypoint_space == "world":
                seen = torch.where(torch.isfinite(depth) & (depth > 0), depth, torch.zeros_like(depth)).to(points.dtype)
                points = world_points(
                    weights, points, seen.reshape(B * V, H, W), K.reshape(B * V, 3, 3), cam2world.reshape(B * V, 4, 4), (H, W)
                )
            parts.append(points.reshape(B, self.point_numbers))
        if self.pooled:
            x = self.pool(self.residual(self.features(self.stem(per_view.reshape(B, self.inputs * V, H, W)))))
            cams = camera_features(K.to(x.dtype), cam2world.to(x.dtype), W, H).flatten(1)
            parts.append(self.fc(torch.cat([x.flatten(1), cams], dim=1)))
        return torch.cat(parts, dim=1) if len(parts) > 1 else parts[0]
