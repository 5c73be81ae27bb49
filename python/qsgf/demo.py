"""The renderer demo (`qsgf demo`): a procedural tabletop of Gaussians rendered from a ring
of cameras, then recovered by gradient descent through the rasterizer.

It exercises what QGFS needs from the renderer: RGB and a 3-d semantic map blended in one
call (C = 6), batched views, and gradients to every Gaussian parameter. Positions start
where the true surface points are, as QGFS's depth-unprojected queries do; colours,
semantics, scales, rotations and opacities start random and are fitted.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from qsgf._splat import get_num_threads
from qsgf.geometry import intrinsics, ring_cameras
from qsgf.model.losses import psnr
from qsgf.render import rasterize
from qsgf.viz import depth_to_gray, features_to_rgb, save_grid


@dataclass
class DemoConfig:
    out: Path = Path("runs/demo")
    size: int = 128
    views: int = 4
    steps: int = 150
    lr: float = 0.05
    seed: int = 0


def tabletop(seed: int = 0, dtype: torch.dtype = torch.float32) -> dict[str, torch.Tensor]:
    """A checkered table (z = 0) with a red cube, a green ball and a blue peg, as surface
    Gaussians with RGB + 3-d semantic features (one direction per object)."""
    g = torch.Generator().manual_seed(seed)
    parts, colours, semantics, flat = [], [], [], []

    n = 40
    u = (torch.arange(n, dtype=dtype) + 0.5) / n - 0.5
    xs, ys = torch.meshgrid(u, u, indexing="ij")
    table = torch.stack([xs.reshape(-1), ys.reshape(-1), torch.zeros(n * n, dtype=dtype)], -1)
    checker = ((torch.floor(xs * 8) + torch.floor(ys * 8)) % 2).reshape(-1, 1)
    parts.append(table)
    colours.append(0.55 + 0.3 * checker.expand(-1, 3))
    semantics.append(torch.tensor([0.0, 0.0, -0.8], dtype=dtype).expand(n * n, 3))
    flat.append(torch.ones(n * n, dtype=torch.bool))

    def add(points, rgb, sem):
        parts.append(points)
        colours.append(torch.tensor(rgb, dtype=dtype).expand(len(points), 3))
        semantics.append(torch.tensor(sem, dtype=dtype).expand(len(points), 3))
        flat.append(torch.zeros(len(points), dtype=torch.bool))

    # Cube of side 0.16: points on its five visible faces.
    side, m = 0.16, 700
    p = torch.rand(m, 3, generator=g, dtype=dtype) - 0.5
    axis = torch.randint(0, 3, (m,), generator=g)
    sign = torch.where(torch.rand(m, generator=g) < 0.5, -0.5, 0.5).to(dtype)
    p[torch.arange(m), axis] = sign
    p = p * side + torch.tensor([0.15, -0.12, side / 2], dtype=dtype)
    add(p[p[:, 2] > 1e-3], (0.85, 0.15, 0.1), (0.8, 0.0, 0.0))
    # Ball of radius 0.09.
    d = torch.randn(900, 3, generator=g, dtype=dtype)
    add(d / d.norm(dim=1, keepdim=True) * 0.09 + torch.tensor([-0.15, 0.1, 0.09], dtype=dtype), (0.15, 0.7, 0.2), (0.0, 0.8, 0.0))
    # Peg: a cylinder of radius 0.035 and height 0.22.
    t = torch.rand(500, generator=g, dtype=dtype) * 2 * math.pi
    h = torch.rand(500, generator=g, dtype=dtype) * 0.22
    add(torch.stack([0.035 * t.cos() + 0.12, 0.035 * t.sin() + 0.2, h], -1), (0.15, 0.3, 0.9), (0.0, 0.0, 0.8))

    means = torch.cat(parts)
    flat = torch.cat(flat)
    count = len(means)
    scales = torch.where(flat[:, None], torch.tensor([0.016, 0.016, 0.002], dtype=dtype), torch.full((3,), 0.011, dtype=dtype))
    return dict(
        means=means,
        quats=torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=dtype).expand(count, 4).clone(),
        scales=scales,
        opacities=torch.full((count,), 0.9, dtype=dtype),
        features=torch.cat([torch.cat(colours), torch.cat(semantics)], dim=1),
    )


def render_views(scene: dict[str, torch.Tensor], viewmats: torch.Tensor, Ks: torch.Tensor, size: int):
    views = viewmats.shape[0]
    batch = {k: v.unsqueeze(0).expand(views, *v.shape) for k, v in scene.items()}
    return rasterize(**batch, viewmats=viewmats, Ks=Ks, width=size, height=size, background=[1.0, 1.0, 1.0, 0.0, 0.0, 0.0])


def run(cfg: DemoConfig = DemoConfig()) -> dict[str, float]:
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out: {out} is a file; give a folder for the pictures (scene.png, fit.png)")
    torch.manual_seed(cfg.seed)
    truth = tabletop(cfg.seed)
    viewmats = ring_cameras(cfg.views, radius=0.9, height=0.65, target=(0.0, 0.0, 0.05))
    Ks = intrinsics(cfg.size, cfg.size, 50.0).expand(cfg.views, 3, 3)
    with torch.no_grad():
        target = render_views(truth, viewmats, Ks, cfg.size)

    # Parameters in unconstrained form; positions start on the true surface.
    count = truth["means"].shape[0]
    params = {
        "offset": torch.zeros(count, 3, requires_grad=True),
        "quat": torch.randn(count, 4).requires_grad_(),
        "log_scale": torch.full((count, 3), math.log(0.008)).requires_grad_(),
        "opacity_logit": torch.zeros(count, requires_grad=True),
        "feature_logit": torch.randn(count, 6).mul_(0.5).requires_grad_(),
    }
    groups = [{"params": [params["offset"]], "lr": cfg.lr * 0.02}] + [
        {"params": [params[k]], "lr": cfg.lr} for k in ("quat", "log_scale", "opacity_logit", "feature_logit")
    ]
    opt = torch.optim.Adam(groups)

    def current() -> dict[str, torch.Tensor]:
        f = params["feature_logit"]
        return dict(
            means=truth["means"] + params["offset"],
            quats=params["quat"],
            scales=params["log_scale"].exp(),
            opacities=torch.sigmoid(params["opacity_logit"]),
            features=torch.cat([torch.sigmoid(f[:, :3]), torch.tanh(f[:, 3:])], dim=1),
        )

    with torch.no_grad():
        start = render_views(current(), viewmats, Ks, cfg.size)
    forward_ms, backward_ms, losses = [], [], []
    for _ in range(cfg.steps):
        t0 = time.perf_counter()
        out = render_views(current(), viewmats, Ks, cfg.size)
        t1 = time.perf_counter()
        loss = (out.features - target.features).abs().mean()
        opt.zero_grad()
        loss.backward()
        t2 = time.perf_counter()
        opt.step()
        forward_ms.append(1e3 * (t1 - t0))
        backward_ms.append(1e3 * (t2 - t1))
        losses.append(loss.item())
    with torch.no_grad():
        fitted = render_views(current(), viewmats, Ks, cfg.size)

    rgb = lambda o, v: o.features[v, ..., :3]
    rows = [
        [rgb(target, v), features_to_rgb(target.features[v, ..., 3:]), target.alpha[v], depth_to_gray(target.depth[v], target.alpha[v])]
        for v in range(cfg.views)
    ]
    scene_png = save_grid(rows, cfg.out / "scene.png")
    fit_rows = [[rgb(start, v), rgb(fitted, v), rgb(target, v), features_to_rgb(fitted.features[v, ..., 3:])] for v in range(cfg.views)]
    fit_png = save_grid(fit_rows, cfg.out / "fit.png")
    median = lambda xs: sorted(xs)[len(xs) // 2]
    return {
        "gaussians": count,
        "views": cfg.views,
        "size": cfg.size,
        "threads": get_num_threads(),
        "forward_ms": median(forward_ms),
        "backward_ms": median(backward_ms),
        "loss_first": losses[0],
        "loss_last": losses[-1],
        "psnr_start": psnr(rgb(start, slice(None)), rgb(target, slice(None))),
        "psnr_fitted": psnr(rgb(fitted, slice(None)), rgb(target, slice(None))),
        "scene_png": str(scene_png),
        "fit_png": str(fit_png),
    }
