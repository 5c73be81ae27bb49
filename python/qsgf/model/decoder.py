"""The query decoder Q_d and the four Gaussian heads of QGFS (paper eqs. "query decoder" and
"regression gs param"):

    f_local = Q_d(gamma(x) (+) z)
    q = norm(H_r(f_local)),  s = exp(H_s(f_local)),  o = sigmoid(H_o(f_local)),  f = tanh(H_f(f_local))

Every valid pixel of every input view is one query (its unprojected surface point x). The
paper gives the per-point input twice, and `point_input` picks the reading: "appendix" (the
default; its "Positional Encoding" paragraph) concatenates gamma(x) with x itself and the
pixel's colour; "main-text" is the equation as written, gamma(x) alone beside z, so that
nothing but z and the positions of a point and its neighbours tells the heads what the point
is. The decoder is two 1x1 convolutions over the views' pixel grids and each head is two 3x3
convolutions (the linear map W, b of the equation is the first of them). In both readings the
position and colour of each Gaussian stay those of its RGBD point ("we keep the original color
and coordinate from RGBD projection").

`colour_head` (off by default) is a departure from both: each Gaussian's colour comes from a
fifth head, sigmoid(H_c(f_local)), instead of its pixel, so that the image loss too is met only
through what f_local (and so z) says.

Decisions: x enters gamma normalised by the scene centre and scale (so that the frequencies
span the workspace); the last layer of every head starts near zero with biases giving identity
rotations, scales of `init_scale` metres and opacities of `init_opacity`; pixels without depth
become padding Gaussians (opacity 0). `latent = 0` (no z) and `feature_dim = 0` (no semantic
head) give the per-pixel Gaussians of the GSRL baseline (qsgf.baselines.gsrl).

`semantic_field` (off by default) is a departure from the paper: the semantic code comes from
its own per-point MLP of gamma(x), x and z alone, pixel by pixel, instead of the feature head
over f_local. In the paper's decoder a point's colour and its 3x3 neighbourhood already say what
the point is (a red point is the cube), so the losses are met without z saying where anything
is; when the code at x may depend only on x and z, the semantic loss is met only if z says which
object is at x, i.e. where the movable objects are (docs/RESULTS.md, "What z carries").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, NamedTuple

import torch
from torch import nn

from qsgf.config import Range
from qsgf.geometry import MAX_FREQUENCIES, positional_encoding


@dataclass
class DecoderConfig:
    frequencies: Annotated[int, Range(ge=0, le=MAX_FREQUENCIES)] = 6
    # Channels of the 1x1 decoder and of each head's 3x3 convolutions: every input pixel of the
    # batch carries that many numbers, so 4096 at a batch of 4 two-view 64x64 samples is 512 MiB a layer.
    hidden: Annotated[int, Range(ge=1, le=4096)] = 128
    head_hidden: Annotated[int, Range(ge=1, le=4096)] = 64
    feature_dim: Annotated[int, Range(ge=1, le=4096)] = 3  # the semantic code's length (the HSE maps')
    init_scale: Annotated[float, Range(gt=0)] = 0.01
    init_opacity: Annotated[float, Range(gt=0, lt=1)] = 0.5
    # Which of the paper's two per-point inputs (module docstring): "appendix" or "main-text".
    point_input: str = "appendix"
    # Departures from the paper (module docstring): the semantic code as a field of (x, z), and
    # the Gaussians' colours from a head.
    semantic_field: bool = False
    colour_head: bool = False


POINT_INPUTS = ("appendix", "main-text")


class GaussianMaps(NamedTuple):
    """Per input pixel Gaussian parameters, each (B, V, H, W, k), already activated; `colours`
    only with `colour_head` (otherwise the pixels' colours are the Gaussians')."""

    quats: torch.Tensor
    scales: torch.Tensor
    opacities: torch.Tensor
    features: torch.Tensor
    colours: torch.Tensor | None = None


def _head(hidden: int, head_hidden: int, out: int, bias: list[float]) -> nn.Sequential:
    last = nn.Conv2d(head_hidden, out, 3, padding=1)
    with torch.no_grad():
        last.weight.mul_(0.01)
        last.bias.copy_(torch.tensor(bias))
    return nn.Sequential(nn.Conv2d(hidden, head_hidden, 3, padding=1), nn.ReLU(), last)


class SemanticField(nn.Module):
    """The semantic code of `semantic_field`: a per-point MLP (1x1 convolutions) of the point's
    position features [x, gamma(x)] and z, before tanh; its last layer starts near zero."""

    def __init__(self, inputs: int, latent: int, hidden: int, out: int):
        super().__init__()
        self.inputs = inputs
        self.point = nn.Conv2d(inputs, hidden, 1)
        self.latent = nn.Linear(latent, hidden, bias=False)
        self.body = nn.Sequential(nn.ReLU(), nn.Conv2d(hidden, hidden, 1), nn.ReLU(), nn.Conv2d(hidden, out, 1))
        with torch.no_grad():
            self.body[-1].weight.mul_(0.01)
            self.body[-1].bias.zero_()

    def forward(self, position: torch.Tensor, z: torch.Tensor, views: int) -> torch.Tensor:
        """position (B*V, inputs, H, W), z (B, latent) -> (B*V, out, H, W)."""
        return self.body(self.point(position) + self.latent(z).repeat_interleave(views, dim=0)[:, :, None, None])


class QueryDecoder(nn.Module):
    def __init__(self, latent: int, config: DecoderConfig = DecoderConfig()):
        super().__init__()
        self.config = config
        c = config
        if c.point_input not in POINT_INPUTS:
            raise ValueError(f"model.decoder.point_input must be one of {list(POINT_INPUTS)}, got {c.point_input!r}")
        if c.point_input == "main-text" and latent <= 0:
            raise ValueError(
                'model.decoder.point_input = "main-text": the decoder then reads gamma(x) and z alone; it needs a latent z (encoder.latent > 0)'
            )
        self.appendix = c.point_input == "appendix"
        # The first 1x1 convolution of Q_d over [point features (+) z] is split into its point
        # columns and its z columns: z is the same at every pixel, so its product is computed
        # once per sample and broadcast (the same function, without a (B,V,H,W,latent) tensor).
        self.query_point = nn.Conv2d(2 * 3 * c.frequencies + (6 if self.appendix else 0), c.hidden, 1)
        self.query_latent = nn.Linear(latent, c.hidden, bias=False) if latent > 0 else None
        self.query = nn.Sequential(nn.ReLU(), nn.Conv2d(c.hidden, c.hidden, 1), nn.ReLU())
        self.rotation = _head(c.hidden, c.head_hidden, 4, [1.0, 0.0, 0.0, 0.0])
        self.scale = _head(c.hidden, c.head_hidden, 3, [math.log(c.init_scale)] * 3)
        self.opacity = _head(c.hidden, c.head_hidden, 1, [math.log(c.init_opacity / (1 - c.init_opacity))])
        self.colour = _head(c.hidden, c.head_hidden, 3, [0.0] * 3) if c.colour_head else None  # grey (0.5) at the start
        self.feature = None
        self.field = None
        if c.semantic_field:
            if latent <= 0 or c.feature_dim <= 0:
                raise ValueError(
                    "model.decoder.semantic_field: needs a latent z (encoder.latent > 0) and a semantic code (feature_dim > 0)"
                )
            self.field = SemanticField(3 + 2 * 3 * c.frequencies, latent, c.hidden, c.feature_dim)
        elif c.feature_dim > 0:
            self.feature = _head(c.hidden, c.head_hidden, c.feature_dim, [0.0] * c.feature_dim)

    def forward(self, points: torch.Tensor, colours: torch.Tensor, valid: torch.Tensor, z: torch.Tensor) -> GaussianMaps:
        """points (B,V,H,W,3) normalised scene coordinates, colours (B,V,H,W,3), valid (B,V,H,W), z (B,L)."""
        B, V, H, W, _ = points.shape
        gamma = positional_encoding(points, self.config.frequencies)
        per_point = torch.cat([points, gamma, colours], dim=-1) if self.appendix else gamma
        x = self.query_point(per_point.reshape(B * V, H, W, -1).permute(0, 3, 1, 2))
        if self.query_latent is not None:
            x = x + self.query_latent(z).repeat_interleave(V, dim=0)[:, :, None, None]
        f_local = self.query(x)

        def grid(t: torch.Tensor) -> torch.Tensor:  # activated in the points' precision, whatever autocast ran the heads in
            return t.permute(0, 2, 3, 1).reshape(B, V, H, W, -1).to(points.dtype)

        rotation, scale, opacity, *rest = self.heads(f_local)
        quats = torch.nn.functional.normalize(grid(rotation), dim=-1)
        scales = torch.exp(grid(scale))
        opacities = torch.sigmoid(grid(opacity)) * valid[..., None].to(points.dtype)
        colour = torch.sigmoid(grid(rest.pop(0))) if self.colour is not None else None
        if self.field is not None:
            position = torch.cat([points, gamma], dim=-1)
            rest = [self.field(position.reshape(B * V, H, W, -1).permute(0, 3, 1, 2), z, V)]
        features = torch.tanh(grid(rest[0])) if rest else points.new_zeros(B, V, H, W, 0)
        return GaussianMaps(quats, scales, opacities, features, colour)

    def heads(self, f_local: torch.Tensor) -> list[torch.Tensor]:
        """The heads' outputs on `f_local` (rotation, scale, opacity, then the colour head's and
        the feature head's where they exist) through two convolutions instead of one pair per head: the heads' first
        layers read the same input, so their filters are stacked into one convolution; each
        second layer reads only its own head's hidden channels, so they run as one grouped
        convolution, each head's filters padded with zero filters (constants, never trained) to
        the widest head's outputs. The same function as running the heads one by one (to
        float rounding), faster on a CPU, where narrow convolutions leave the vector and matrix
        units idle (benches/RESULTS-pretrain.md)."""
        heads = [h for h in (self.rotation, self.scale, self.opacity, self.colour, self.feature) if h is not None]
        first = torch.cat([h[0].weight for h in heads]), torch.cat([h[0].bias for h in heads])
        hidden = torch.relu(torch.nn.functional.conv2d(f_local, *first, padding=1))
        sizes = [h[2].out_channels for h in heads]
        widest = max(sizes)

        def padded(t: torch.Tensor, n: int) -> torch.Tensor:  # zero filters (or biases) up to `widest`
            return torch.nn.functional.pad(t, [0, 0] * (t.dim() - 1) + [0, widest - n])

        second = (
            torch.cat([padded(h[2].weight, n) for h, n in zip(heads, sizes)]),
            torch.cat([padded(h[2].bias, n) for h, n in zip(heads, sizes)]),
        )
        out = torch.nn.functional.conv2d(hidden, *second, padding=1, groups=len(heads))
        return [o[:, :n] for o, n in zip(out.split(widest, dim=1), sizes)]
