"""qsgf.rasterize against the dense PyTorch reference, finite differences and closed forms."""

import pytest
import torch

import qsgf
from qsgf import rasterize
from qsgf.render_dense import render_dense

GAUSSIANS = ("means", "quats", "scales", "opacities", "features")


def render_both(scene, width, height, background=None):
    ours_in = {k: v.clone().requires_grad_(k in GAUSSIANS) for k, v in scene.items()}
    ref_in = {k: v.clone().requires_grad_(k in GAUSSIANS) for k, v in scene.items()}
    ours = rasterize(**ours_in, width=width, height=height, background=background)
    ref = render_dense(**ref_in, width=width, height=height, background=background)
    return ours_in, ours, ref_in, ref


def weighted_loss(outputs, seed=1):
    g = torch.Generator().manual_seed(seed)
    return sum((o * torch.rand(o.shape, generator=g, dtype=o.dtype)).sum() for o in outputs)


def assert_close_rel(actual, expected, rtol, what):
    scale = expected.abs().max().item() if expected.numel() else 0.0
    torch.testing.assert_close(actual, expected, rtol=rtol, atol=rtol * max(scale, 1e-3), msg=lambda m: f"{what}: {m}")


@pytest.mark.parametrize(
    "dtype, rtol, B, N, C",
    [
        (torch.float64, 1e-9, 1, 40, 3),
        (torch.float64, 1e-9, 2, 60, 8),
        (torch.float64, 1e-9, 3, 25, 1),
        (torch.float32, 1e-4, 2, 50, 3),
        (torch.float32, 1e-4, 1, 30, 16),
    ],
)
def test_forward_and_gradients_match_dense_reference(scene_factory, dtype, rtol, B, N, C):
    width, height = 37, 29
    scene = scene_factory(B, N, C, width, height, dtype=dtype, seed=B * 100 + N)
    bg = [0.2 + 0.05 * i for i in range(C)]
    ours_in, ours, ref_in, ref = render_both(scene, width, height, background=bg)
    for name, a, b in zip(("features", "alpha", "depth"), ours, ref):
        assert a.dtype == dtype and a.shape == b.shape
        assert_close_rel(a, b.detach(), rtol, name)
    assert ours.alpha.max() > 0.5, "scene should cover part of the image"
    weighted_loss(ours).backward()
    weighted_loss(ref).backward()
    for name in GAUSSIANS:
        assert ours_in[name].grad.dtype == dtype
        assert_close_rel(ours_in[name].grad, ref_in[name].grad, rtol, f"d/d{name}")
    # The edge cases are inert where they must be.
    for b in range(B):
        for i in (0, 1, 5):  # behind the camera, outside the image, opacity < 1/255
            assert torch.all(ours_in["means"].grad[b, i] == 0)
            assert torch.all(ours_in["features"].grad[b, i] == 0)


def test_large_channel_count(scene_factory):
    scene = scene_factory(1, 30, 64, 20, 24, seed=5)
    ours_in, ours, ref_in, ref = render_both(scene, 20, 24)
    assert_close_rel(ours.features, ref[0].detach(), 1e-9, "features")
    weighted_loss(ours).backward()
    weighted_loss(ref).backward()
    for name in GAUSSIANS:
        assert_close_rel(ours_in[name].grad, ref_in[name].grad, 1e-9, f"d/d{name}")


def test_empty_scene_gives_background():
    B, C, w, h = 2, 3, 8, 6
    scene = dict(
        means=torch.zeros(B, 0, 3, requires_grad=True),
        quats=torch.zeros(B, 0, 4),
        scales=torch.zeros(B, 0, 3),
        opacities=torch.zeros(B, 0),
        features=torch.zeros(B, 0, C, requires_grad=True),
        viewmats=torch.eye(4).expand(B, 4, 4),
        Ks=torch.tensor([[5.0, 0, 4], [0, 5, 3], [0, 0, 1]]).expand(B, 3, 3),
    )
    out = rasterize(**scene, width=w, height=h, background=[0.1, 0.2, 0.3])
    assert torch.equal(out.features, torch.tensor([0.1, 0.2, 0.3]).expand(B, h, w, C))
    assert torch.equal(out.alpha, torch.zeros(B, h, w)) and torch.equal(out.depth, torch.zeros(B, h, w))
    out.features.sum().backward()
    assert scene["means"].grad.shape == (B, 0, 3)


def test_single_gaussian_closed_form():
    """An isotropic Gaussian on the optical axis: Sigma' = (f s / z)^2 I + eps2d I."""
    f, z, s, o, eps, w, h = 30.0, 2.0, 0.1, 0.6, 0.3, 15, 11
    cx, cy = 7.2, 5.9
    out = rasterize(
        torch.tensor([[[0.0, 0.0, z]]], dtype=torch.float64),
        torch.tensor([[[2.0, 0.0, 0.0, 0.0]]], dtype=torch.float64),
        torch.full((1, 1, 3), s, dtype=torch.float64),
        torch.tensor([[o]], dtype=torch.float64),
        torch.ones(1, 1, 1, dtype=torch.float64),
        torch.eye(4, dtype=torch.float64)[None],
        torch.tensor([[[f, 0, cx], [0, f, cy], [0, 0, 1]]], dtype=torch.float64),
        w,
        h,
        eps2d=eps,
    )
    var = (f * s / z) ** 2 + eps
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64) + 0.5, torch.arange(w, dtype=torch.float64) + 0.5, indexing="ij")
    a = o * torch.exp(-0.5 * ((xs - cx) ** 2 + (ys - cy) ** 2) / var)
    a = torch.where(a >= 1 / 255, a, torch.zeros_like(a))
    torch.testing.assert_close(out.alpha[0], a, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(out.features[0, ..., 0], a, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(out.depth[0], a * z, rtol=1e-12, atol=1e-14)


def _stack(opacity, n=4):
    """n coincident Gaussians whose mean projects onto the centre of pixel (2, 2)."""
    return rasterize(
        torch.tensor([[[0.0, 0.0, 1.0 + 0.1 * i] for i in range(n)]], dtype=torch.float64),
        torch.tensor([[[1.0, 0, 0, 0]] * n], dtype=torch.float64),
        torch.full((1, n, 3), 0.05, dtype=torch.float64),
        torch.full((1, n), opacity, dtype=torch.float64),
        torch.tensor([[[10.0**i] for i in range(n)]], dtype=torch.float64),
        torch.eye(4, dtype=torch.float64)[None],
        torch.tensor([[[4.0, 0, 2.5], [0, 4, 2.5], [0, 0, 1]]], dtype=torch.float64),
        5,
        5,
    )


def test_opaque_stack_stops_at_transmittance_floor():
    """alpha 0.95 at the centre: T = 1, 0.05, 0.0025, 1.25e-4; the fourth Gaussian would take
    T to 6.25e-6 < 1e-4, so it is not blended and T stays 1.25e-4."""
    out = _stack(0.95)
    assert out.features[0, 2, 2, 0].item() == pytest.approx(0.95 * (1 + 0.05 * 10 + 0.0025 * 100), rel=1e-12)
    assert out.alpha[0, 2, 2].item() == pytest.approx(1 - 1.25e-4, rel=1e-12)


def test_alpha_clamps_at_099():
    out = _stack(1.0, n=1)
    assert out.alpha[0, 2, 2].item() == pytest.approx(0.99, rel=1e-12)


def test_gradcheck_float64(scene_factory):
    scene = scene_factory(2, 6, 2, 9, 7, seed=11, edge_cases=False)
    inputs = tuple(scene[k].clone().requires_grad_() for k in GAUSSIANS)

    def fn(*gaussians):
        return tuple(rasterize(*gaussians, scene["viewmats"], scene["Ks"], 9, 7, background=[0.3, 0.6]))

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-7, rtol=1e-5)


def test_deterministic_across_runs_and_threads(scene_factory):
    scene = scene_factory(2, 400, 6, 64, 48, dtype=torch.float32, seed=3)

    def grads(threads):
        qsgf.set_num_threads(threads)
        inputs = {k: v.clone().requires_grad_(k in GAUSSIANS) for k, v in scene.items()}
        out = rasterize(**inputs, width=64, height=48)
        weighted_loss(out).backward()
        return [out.features.detach()] + [inputs[k].grad for k in GAUSSIANS]

    before = qsgf.get_num_threads()
    try:
        one, two_a, two_b = grads(1), grads(2), grads(2)
    finally:
        qsgf.set_num_threads(before)
    for a, b, c in zip(one, two_a, two_b):
        assert torch.equal(a, b) and torch.equal(b, c)
    assert qsgf.get_num_threads() == before


def test_unused_outputs_get_zero_gradient(scene_factory):
    scene = scene_factory(1, 20, 3, 16, 16, seed=2)
    means = scene["means"].clone().requires_grad_()
    out = rasterize(means, *(scene[k] for k in GAUSSIANS[1:]), scene["viewmats"], scene["Ks"], 16, 16)
    out.depth.sum().backward()
    ref_means = scene["means"].clone().requires_grad_()
    ref = render_dense(ref_means, *(scene[k] for k in GAUSSIANS[1:]), scene["viewmats"], scene["Ks"], 16, 16)
    ref[2].sum().backward()
    assert_close_rel(means.grad, ref_means.grad, 1e-9, "d depth / d means")
