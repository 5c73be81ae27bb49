"""The dense PyTorch twin of `qsgf.rasterize` (the renderer contract of docs/DESIGN.md): every
pixel against every Gaussian, blended one Gaussian at a time in depth order. Slow and plainly
correct: the tests differentiate it with torch autograd and compare it with the Rust
rasterizer's images and gradients; benches/bench_rasterizer.py times it beside the rasterizer."""

from __future__ import annotations

import torch

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """(N, 4) unit quaternions (w, x, y, z) -> (N, 3, 3)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(-1, 3, 3)


def render_dense(means, quats, scales, opacities, features, viewmats, Ks, width, height, near=0.01, background=None, eps2d=0.3):
    B, N, _ = means.shape
    C = features.shape[-1]
    dtype = means.dtype
    bg = torch.zeros(C, dtype=dtype) if background is None else torch.as_tensor(background, dtype=dtype)
    ys, xs = torch.meshgrid(torch.arange(height, dtype=dtype), torch.arange(width, dtype=dtype), indexing="ij")
    pix = torch.stack([xs.reshape(-1) + 0.5, ys.reshape(-1) + 0.5], dim=-1)  # (P, 2)
    outs, alphas, depths = [], [], []
    for b in range(B):
        W = viewmats[b].to(dtype)
        K = Ks[b].to(dtype)
        p = means[b] @ W[:3, :3].T + W[:3, 3]
        qnorm = quats[b].norm(dim=-1)
        in_front = p[:, 2] >= near
        valid = in_front & (qnorm > 0) & (opacities[b] >= ALPHA_MIN)
        # Keep invalid Gaussians numerically harmless; they are masked out below.
        z = torch.where(in_front, p[:, 2], torch.ones_like(p[:, 2]))
        q = quats[b] / torch.where(qnorm > 0, qnorm, torch.ones_like(qnorm))[:, None]
        M = quat_to_rotmat(q) * scales[b][:, None, :]
        cov_cam = W[:3, :3] @ (M @ M.transpose(1, 2)) @ W[:3, :3].T
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        zero = torch.zeros_like(z)
        J = torch.stack([fx / z, zero, -fx * p[:, 0] / z**2, zero, fy / z, -fy * p[:, 1] / z**2], dim=-1).reshape(-1, 2, 3)
        cov2d = J @ cov_cam @ J.transpose(1, 2) + eps2d * torch.eye(2, dtype=dtype)
        det = torch.linalg.det(cov2d)
        valid = valid & (det > 0)
        cov2d = torch.where(valid[:, None, None], cov2d, torch.eye(2, dtype=dtype))
        conic = torch.linalg.inv(cov2d)
        mean2d = torch.stack([fx * p[:, 0] / z + cx, fy * p[:, 1] / z + cy], dim=-1)
        d = pix[None, :, :] - mean2d[:, None, :]  # (N, P, 2)
        sigma = 0.5 * torch.einsum("npi,nij,npj->np", d, conic, d)
        a_raw = opacities[b][:, None] * torch.exp(-sigma)
        used = valid[:, None] & (a_raw >= ALPHA_MIN)
        a = torch.where(used, a_raw.clamp(max=ALPHA_MAX), torch.zeros_like(a_raw))
        order = torch.argsort(z, stable=True).tolist()
        P = pix.shape[0]
        T = torch.ones(P, dtype=dtype)
        F = torch.zeros(P, C, dtype=dtype)
        D = torch.zeros(P, dtype=dtype)
        done = torch.zeros(P, dtype=torch.bool)
        for i in order:
            if not bool(valid[i]):
                continue
            t_next = T * (1 - a[i])
            done = done | (used[i] & (t_next < T_MIN))
            blend = used[i] & ~done
            w = torch.where(blend, a[i] * T, torch.zeros_like(T))
            F = F + w[:, None] * features[b, i]
            D = D + w * z[i]
            T = torch.where(blend, t_next, T)
        outs.append((F + T[:, None] * bg).reshape(height, width, C))
        alphas.append((1 - T).reshape(height, width))
        depths.append(D.reshape(height, width))
    return torch.stack(outs), torch.stack(alphas), torch.stack(depths)
