"""Query-based Generalizable Feature Splatting (paper section "QGFS"): encode the input views to
z, query z at the input views' unprojected depth points, and splat the resulting Gaussians
(RGB of the points, predicted 3-d semantics) at a target camera with `qsgf.rasterize`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, NamedTuple

import torch
from torch import nn

from qsgf.config import Range
from qsgf.geometry import inside_box, unproject_depth
from qsgf.model.decoder import DecoderConfig, GaussianMaps, QueryDecoder
from qsgf.model.encoder import EncoderConfig, MultiViewEncoder
from qsgf.model.views import Views
from qsgf.render import RenderOutput, rasterize

# Metres from the world origin any position, box or scale of a scene may reach: the distractor
# loss's grid keys hold cells of 1 cm within 10 km (losses.away_from).
WORLD_LIMIT = 10_000.0


@dataclass
class QGFSConfig:
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    # Positions enter gamma(x) as (x - scene_center) / scene_scale; `qsgf pretrain` measures
    # both from the workspace when both are left unset (None / 0), and takes them only together.
    # Metres, within WORLD_LIMIT of the origin (the limit of the distractor loss's grid cells).
    scene_center: Annotated[tuple[float, float, float] | None, Range(ge=-WORLD_LIMIT, le=WORLD_LIMIT)] = None
    scene_scale: Annotated[float, Range(ge=0, le=WORLD_LIMIT)] = 0.0
    # Only points inside this world box (xmin, ymin, zmin, xmax, ymax, zmax) become Gaussians;
    # () = all points. `qsgf pretrain` takes it from the dataset (the adapter's workspace).
    workspace: Annotated[tuple[float, ...], Range(ge=-WORLD_LIMIT, le=WORLD_LIMIT)] = ()
    # What a pixel no Gaussian covers renders as: RGB in [0, 1], then the semantic code (tanh, in
    # [-1, 1]), 3 + decoder.feature_dim values; () = zeros.
    background: Annotated[tuple[float, ...], Range(ge=-1, le=1)] = ()


class Splats(NamedTuple):
    """Flattened Gaussians of a batch, (B, N, k) each, N = V * H * W input pixels."""

    means: torch.Tensor
    quats: torch.Tensor
    scales: torch.Tensor
    opacities: torch.Tensor
    colours: torch.Tensor
    features: torch.Tensor


class QGFS(nn.Module):
    def __init__(self, config: QGFSConfig = QGFSConfig()):
        super().__init__()
        self.config = config
        # latent = 0: no encoder, Gaussians from the pixels alone (the GSRL baseline).
        self.encoder = MultiViewEncoder(config.encoder) if config.encoder.latent > 0 else None
        self.decoder = QueryDecoder(config.encoder.latent, config.decoder)
        if config.scene_center is None or config.scene_scale <= 0:
            raise ValueError("QGFSConfig: scene_center and scene_scale must be set (see qsgf.pretraining.scene_bounds)")
        channels = 3 + config.decoder.feature_dim  # RGB, then the semantic code
        if config.background and len(config.background) != channels:
            raise ValueError(
                f"model.background must hold {channels} values (RGB, then the {config.decoder.feature_dim} of the semantic code, "
                f"model.decoder.feature_dim), got {len(config.background)}: {list(config.background)}"
            )
        self.register_buffer("scene_center", torch.tensor(config.scene_center, dtype=torch.float32))

    def encode(self, views: Views) -> torch.Tensor:
        if self.encoder is None:
            return views.rgb.new_zeros(views.rgb.shape[0], 0)
        return self.encoder(views.rgb, views.depth, views.K, views.cam2world)

    def surface_points(self, views: Views) -> tuple[torch.Tensor, torch.Tensor]:
        """The views' unprojected pixels (B, V, H, W, 3) in the model's precision, and which of
        them become Gaussians (B, V, H, W): a surface there, inside the workspace."""
        points, valid = unproject_depth(views.depth, views.K, views.cam2world)
        if self.config.workspace:
            valid = valid & inside_box(points, self.config.workspace)
        return points.to(self.scene_center.dtype), valid  # the model's precision (z may be bf16 under autocast)

    def splats(self, views: Views, z: torch.Tensor, surface: tuple[torch.Tensor, torch.Tensor] | None = None) -> Splats:
        """The Gaussians of `views` decoded with z; `surface` = `surface_points(views)` when the
        caller has it already."""
        points, valid = surface if surface is not None else self.surface_points(views)
        normalised = torch.where(valid[..., None], (points - self.scene_center) / self.config.scene_scale, torch.zeros_like(points))
        maps: GaussianMaps = self.decoder(normalised, views.rgb, valid, z)

        def flat(t: torch.Tensor) -> torch.Tensor:
            return t.flatten(1, -2)  # (B, V*H*W, k), also for k = 0

        colours = views.rgb if maps.colours is None else maps.colours
        return Splats(flat(points), flat(maps.quats), flat(maps.scales), flat(maps.opacities)[..., 0], flat(colours), flat(maps.features))

    def render(self, splats: Splats, K: torch.Tensor, cam2world: torch.Tensor, width: int, height: int) -> RenderOutput:
        """Splat at one target camera per batch element: K (B,3,3), cam2world (B,4,4).
        features of the output are RGB (3) then the semantic code (feature_dim)."""
        viewmats = torch.linalg.inv(cam2world.to(torch.float64)).to(splats.means.dtype)
        features = torch.cat([splats.colours, splats.features], dim=-1)
        bg = torch.tensor(self.config.background, dtype=features.dtype) if self.config.background else None
        return rasterize(
            splats.means,
            splats.quats,
            splats.scales,
            splats.opacities,
            features,
            viewmats,
            K.to(features.dtype),
            width,
            height,
            background=bg,
        )

    def forward(self, views: Views, K: torch.Tensor, cam2world: torch.Tensor, width: int, height: int) -> tuple[torch.Tensor, RenderOutput]:
        z = self.encode(views)
        return z, self.render(self.splats(views, z), K, cam2world, width, height)
