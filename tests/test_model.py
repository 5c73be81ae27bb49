"""QGFS modules: positional encoding, unprojection against the renderer, shapes and
activations of the encoder, decoder and heads, and the losses against hand-computed values."""

import math

import numpy as np
import pytest
import torch

from qsgf import rasterize
from qsgf.geometry import inside_box, intrinsics, look_at, positional_encoding, unproject_depth
from qsgf.model.decoder import DecoderConfig, QueryDecoder
from qsgf.model.encoder import EncoderConfig, MultiViewEncoder
from qsgf.model.losses import LossWeights, feature_loss, gs_loss, ssim, total_loss
from qsgf.model.qgfs import QGFS, QGFSConfig
from qsgf.model.views import Views


def test_positional_encoding_by_hand():
    x = torch.tensor([[0.25, -0.5, 0.0]], dtype=torch.float64)
    pe = positional_encoding(x, 2)
    expected = [
        math.sin(math.pi / 4),
        math.sin(-math.pi / 2),
        0.0,
        math.cos(math.pi / 4),
        math.cos(-math.pi / 2),
        1.0,
        math.sin(math.pi / 2),
        math.sin(-math.pi),
        0.0,
        math.cos(math.pi / 2),
        math.cos(-math.pi),
        1.0,
    ]
    torch.testing.assert_close(pe[0], torch.tensor(expected, dtype=torch.float64))
    assert positional_encoding(torch.zeros(5, 7, 3), 4).shape == (5, 7, 24)


def test_unprojection_round_trip_through_the_renderer():
    """A plane of Gaussians facing a tilted camera at 0.8 m (all at the same camera depth, so
    the renderer's expected depth is exact): its rendered depth, unprojected to world
    coordinates, lies back on the plane, and every covered pixel's point is where that
    pixel's ray meets the plane."""
    viewmat = look_at((0.6, -0.4, 0.7), (0.0, 0.0, 0.1))
    cam2world = torch.linalg.inv(viewmat)
    n = 50
    u = (torch.arange(n, dtype=torch.float64) + 0.5) / n - 0.5
    xs, ys = torch.meshgrid(u * 0.8, u * 0.6, indexing="ij")
    cam_points = torch.stack([xs.reshape(-1), ys.reshape(-1), torch.full((n * n,), 0.8, dtype=torch.float64)], -1)
    means = (cam2world[:3, :3] @ cam_points.T).T + cam2world[:3, 3]
    N = len(means)
    K = intrinsics(48, 40, 50.0)
    out = rasterize(
        means[None],
        torch.tensor([1.0, 0, 0, 0], dtype=torch.float64).expand(1, N, 4),
        torch.full((1, N, 3), 0.02, dtype=torch.float64),
        torch.full((1, N), 0.99, dtype=torch.float64),
        torch.ones(1, N, 1, dtype=torch.float64),
        viewmat[None],
        K[None],
        48,
        40,
    )
    solid = out.alpha[0] > 0.99
    assert solid.float().mean() > 0.5
    depth = torch.where(solid, out.depth[0] / out.alpha[0], torch.zeros_like(out.depth[0]))
    points, valid = unproject_depth(depth, K, cam2world)
    assert torch.equal(valid, solid)
    normal, origin = cam2world[:3, 2], cam2world[:3, 3] + 0.8 * cam2world[:3, 2]
    assert ((points[valid] - origin) @ normal).abs().max() < 1e-9
    # Back into the camera: the pixel centre at depth 0.8.
    cam = (viewmat[:3, :3] @ points[valid].T).T + viewmat[:3, 3]
    pix = (K @ cam.T).T
    vs, us = torch.nonzero(valid, as_tuple=True)
    torch.testing.assert_close(pix[:, 0] / pix[:, 2], us.double() + 0.5)
    torch.testing.assert_close(pix[:, 1] / pix[:, 2], vs.double() + 0.5)
    box = (*(origin - 1).tolist(), *(origin + 1).tolist())
    assert bool(inside_box(points[valid], box).all())
    assert not bool(inside_box(points[valid], (9, 9, 9, 10, 10, 10)).any())


def _views(B=2, V=2, H=24, W=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    depth = 0.5 + torch.rand(B, V, H, W, generator=g)
    depth[:, :, :3, :5] = 0.0  # no surface there
    c2w = torch.stack([torch.linalg.inv(look_at((0.8 * math.cos(a), 0.8 * math.sin(a), 0.6), (0, 0, 0))) for a in (0.3, 1.1)][:V])
    return Views(torch.rand(B, V, H, W, 3, generator=g), depth, intrinsics(W, H, 50.0).float().expand(B, V, 3, 3), c2w.expand(B, V, 4, 4))


def test_encoder_shapes_and_camera_dependence():
    v = _views()
    enc = MultiViewEncoder(EncoderConfig(views=2, latent=48, channels=16))
    z = enc(*v)
    assert z.shape == (2, 48)
    moved = v.cam2world.clone()
    moved[..., 0, 3] += 0.1
    assert not torch.allclose(enc(v.rgb, v.depth, v.K, moved), z)
    with pytest.raises(ValueError, match="rgb"):
        enc(v.rgb[:, :1], v.depth[:, :1], v.K[:, :1], v.cam2world[:, :1])


def test_encoder_keypoints_are_the_image_position_of_what_each_view_shows():
    """With hand-set weights the first keypoint map of every view is that view's red channel, so
    the first feature point of view 0 (z[0:2]) must sit on a red square placed in view 0, and the
    first of view 1 (z[8:10], after view 0's 4 points) on another placed elsewhere in view 1;
    z keeps its size. Stacking the views into one map, or pooling, fails this. When the points
    fill the latent, z is the points alone."""
    torch.manual_seed(0)
    enc = MultiViewEncoder(EncoderConfig(views=2, latent=48, channels=16, keypoints=4))
    with torch.no_grad():
        for i in (0, 2, 4):
            enc.keypoint_maps[i].weight.zero_()
            enc.keypoint_maps[i].bias.zero_()
        enc.keypoint_maps[0].weight[0, 0] = 1.0  # channel 0: how many red pixels a 7x7 window (stride 2) holds
        enc.keypoint_maps[2].weight[0, 0, 2, 2] = 1.0
        enc.keypoint_maps[4].weight[0, 0, 2, 2] = 20.0  # a sharp softmax at temperature 1
    H = W = 32
    v = _views(B=1, V=2, H=H, W=W)

    def expected(row: int, col: int) -> tuple[float, float]:
        # cell i of the 16-cell half-resolution grid is centred on pixel 2i, so the square's
        # centre, pixel row + 1.5, is cell (row + 1.5) / 2 (up to half a cell: the cells that
        # hold all 16 red pixels are two), mapped to [-1, 1]
        return (col + 1.5) / 2 / 15 * 2 - 1, (row + 1.5) / 2 / 15 * 2 - 1

    for (r0, c0), (r1, c1) in [((4, 6), (20, 26)), ((20, 26), (8, 2))]:
        rgb = torch.zeros(1, 2, H, W, 3)
        rgb[0, 0, r0 : r0 + 4, c0 : c0 + 4, 0] = 1.0
        rgb[0, 1, r1 : r1 + 4, c1 : c1 + 4, 0] = 1.0
        z = enc(rgb, v.depth, v.K, v.cam2world)
        assert z.shape == (1, 48)
        for got, want in [(z[0, 0:2], expected(r0, c0)), (z[0, 8:10], expected(r1, c1))]:
            assert abs(got[0].item() - want[0]) < 0.08 and abs(got[1].item() - want[1]) < 0.08
    points_only = MultiViewEncoder(EncoderConfig(views=2, latent=16, channels=16, keypoints=4))
    points_only.keypoint_maps.load_state_dict(enc.keypoint_maps.state_dict())
    assert not hasattr(points_only, "fc")
    torch.testing.assert_close(points_only(rgb, v.depth, v.K, v.cam2world), z[:, :16])
    with pytest.raises(ValueError, match="model.encoder.keypoints"):
        MultiViewEncoder(EncoderConfig(views=2, latent=12, channels=16, keypoints=4))


def test_decoder_heads_activations_and_initialisation():
    B, V, H, W = 2, 2, 10, 12
    dec = QueryDecoder(latent=8, config=DecoderConfig(frequencies=3, hidden=16, head_hidden=8, init_scale=0.01, init_opacity=0.2))
    valid = torch.ones(B, V, H, W, dtype=torch.bool)
    valid[0, 0, 0, 0] = False
    maps = dec(torch.rand(B, V, H, W, 3) * 2 - 1, torch.rand(B, V, H, W, 3), valid, torch.randn(B, 8))
    assert maps.quats.shape == (B, V, H, W, 4) and maps.scales.shape == (B, V, H, W, 3)
    assert maps.opacities.shape == (B, V, H, W, 1) and maps.features.shape == (B, V, H, W, 3)
    torch.testing.assert_close(maps.quats.norm(dim=-1), torch.ones(B, V, H, W))
    # At initialisation: identity rotation, the configured scale and opacity, features near 0.
    assert (maps.quats[..., 0] > 0.99).all()
    assert ((maps.scales / 0.01 - 1).abs() < 0.2).all()
    assert ((maps.opacities[valid] - 0.2).abs() < 0.05).all()
    assert maps.opacities[0, 0, 0, 0] == 0  # pixels without depth are padding Gaussians
    assert (maps.features.abs() < 0.2).all()


@pytest.mark.parametrize("feature_dim, colour_head", [(3, False), (0, False), (3, True)])
def test_decoder_heads_run_together_as_each_head_alone(feature_dim, colour_head):
    """`QueryDecoder.heads` runs the heads as one stacked and one grouped convolution; each head
    called on its own (its two convolutions in nn.Sequential) is the reference, in value and in
    the gradients of every head's weights and of the input. In float64: in float32 the two
    summation orders differ by up to ~2e-5 in a weight's gradient (seen once in CI), which a
    tolerance loose enough for that would not tell from a small mistake."""
    torch.manual_seed(0)
    config = DecoderConfig(frequencies=2, hidden=16, head_hidden=8, feature_dim=feature_dim, colour_head=colour_head)
    dec = QueryDecoder(latent=8, config=config).double()
    for p in dec.parameters():  # away from the near-zero initialisation of the last layers
        p.data.normal_(0, 0.3)
    f_local = torch.randn(3, 16, 9, 11, dtype=torch.float64, requires_grad=True)
    heads = [h for h in (dec.rotation, dec.scale, dec.opacity, dec.colour, dec.feature) if h is not None]
    together = dec.heads(f_local)
    alone = [h(f_local) for h in heads]
    widths = [4, 3, 1] + [3] * colour_head + [feature_dim] * (feature_dim > 0)
    assert [t.shape for t in together] == [a.shape for a in alone] == [(3, n, 9, 11) for n in widths]
    for t, a in zip(together, alone):
        torch.testing.assert_close(t, a, rtol=1e-12, atol=1e-12)
    weights = torch.randn(sum(a.numel() for a in alone), dtype=torch.float64)
    loss = lambda outs: (torch.cat([o.flatten() for o in outs]) * weights).sum()
    params = [f_local, *(p for h in heads for p in h.parameters())]
    reference = torch.autograd.grad(loss(alone), params)
    for g, r in zip(torch.autograd.grad(loss(together), params), reference):
        torch.testing.assert_close(g, r, rtol=1e-10, atol=1e-12)


def _small_qgfs() -> QGFS:
    return QGFS(
        QGFSConfig(
            EncoderConfig(views=2, latent=16, channels=16),
            DecoderConfig(frequencies=2, hidden=16, head_hidden=8),
            scene_center=(0, 0, 0),
            scene_scale=1.0,
            workspace=(-5, -5, -5, 5, 5, 5),
        )
    )


def test_qgfs_renders_rgb_and_semantics_in_one_call():
    v = _views()
    model = _small_qgfs()
    z, out = model(v, v.K[:, 0], v.cam2world[:, 0], 32, 24)
    assert z.shape == (2, 16)
    assert out.features.shape == (2, 24, 32, 6) and out.alpha.shape == (2, 24, 32)
    splats = model.splats(v, z)
    assert splats.means.shape == (2, 2 * 24 * 32, 3)
    # The Gaussians sit at the unprojected depth and carry the pixels' colours.
    points, valid = unproject_depth(v.depth, v.K, v.cam2world)
    torch.testing.assert_close(splats.means, points.reshape(2, -1, 3).float())
    torch.testing.assert_close(splats.colours, v.rgb.reshape(2, -1, 3))
    assert (splats.opacities.reshape(valid.shape)[~valid] == 0).all()
    # A workspace that excludes everything leaves no Gaussian and an empty image.
    empty = QGFS(
        QGFSConfig(model.config.encoder, model.config.decoder, scene_center=(0, 0, 0), scene_scale=1.0, workspace=(9, 9, 9, 10, 10, 10))
    )
    with torch.no_grad():
        assert float(empty(v, v.K[:, 0], v.cam2world[:, 0], 32, 24)[1].alpha.max()) == 0.0


def test_decoder_output_depends_on_z():
    """The query decoder reads z (Eq. 2-3: the Gaussian parameters at a query point are a
    function of the point and z): two different z give different rotations, scales, opacities
    and semantic codes at the same query points, and a different render; the render's gradient
    reaches z."""
    torch.manual_seed(0)
    v = _views()
    model = _small_qgfs()
    z = model.encode(v).detach()
    other = z + torch.randn_like(z)
    a, b = model.splats(v, z), model.splats(v, other)
    torch.testing.assert_close(a.means, b.means)  # the query points themselves come from the depth
    # Relative, and small at initialisation (the heads start near their biases), but far above
    # float32 rounding (1e-7): z enters every head.
    for name in ("quats", "scales", "opacities", "features"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x - y).abs().max() / x.abs().max() > 1e-5, name
    render = lambda splats: model.render(splats, v.K[:, 0], v.cam2world[:, 0], 32, 24).features  # noqa: E731
    assert (render(a) - render(b)).abs().max() > 1e-4
    torch.testing.assert_close(render(model.splats(v, z)), render(a))  # and the same z, the same render
    z_grad = z.clone().requires_grad_(True)
    render(model.splats(v, z_grad)).sum().backward()
    assert z_grad.grad.abs().max() > 0


def test_semantic_field_codes_are_a_function_of_position_and_z_alone():
    """`decoder.semantic_field` (a departure, off by default): each point's semantic code is
    tanh(MLP([x, gamma(x)], z)) of its own position and z, computed here by hand point by point;
    it does not change when the colours change or when a neighbouring pixel's point moves,
    and it does change with z. The other heads still read colour."""
    torch.manual_seed(0)
    B, V, H, W = 2, 2, 6, 5
    dec = QueryDecoder(7, DecoderConfig(frequencies=2, hidden=8, head_hidden=4, semantic_field=True))
    with torch.no_grad():
        dec.field.body[-1].weight.normal_()  # away from the near-zero start, so the codes vary
    points = torch.rand(B, V, H, W, 3) - 0.5
    colours, valid, z = torch.rand(B, V, H, W, 3), torch.ones(B, V, H, W, dtype=torch.bool), torch.randn(B, 7)
    out = dec(points, colours, valid, z)
    f = dec.field
    for b, v, i, j in [(0, 0, 0, 0), (1, 1, 5, 4), (1, 0, 2, 3)]:
        x = torch.cat([points[b, v, i, j], positional_encoding(points[b, v, i, j], 2)])
        h = torch.relu(f.point.weight[:, :, 0, 0] @ x + f.point.bias + f.latent.weight @ z[b])
        h = torch.relu(f.body[1].weight[:, :, 0, 0] @ h + f.body[1].bias)
        code = torch.tanh(f.body[3].weight[:, :, 0, 0] @ h + f.body[3].bias)
        torch.testing.assert_close(out.features[b, v, i, j], code)
    recoloured = dec(points, torch.rand(B, V, H, W, 3), valid, z)
    torch.testing.assert_close(recoloured.features, out.features)
    assert (recoloured.opacities - out.opacities).abs().max() > 0  # the paper's heads read colour
    moved = points.clone()
    moved[:, :, 3, 3] += 0.2  # a neighbour of (2, 3): only (3, 3) itself may change
    changed = (dec(moved, colours, valid, z).features - out.features).abs().amax(-1) > 0
    assert changed[:, :, 3, 3].all() and changed.sum() == B * V
    assert (dec(points, colours, valid, z + 1).features - out.features).abs().max() > 1e-3
    with pytest.raises(ValueError, match="semantic_field"):
        QueryDecoder(0, DecoderConfig(semantic_field=True))


def test_main_text_reading_queries_gamma_of_x_and_z_alone():
    """`decoder.point_input = "main-text"` (paper eq. "query decoder", f_local = Q_d(gamma(x) (+) z)):
    f_local at a pixel is Q_d's two 1x1 layers applied by hand to [sin, cos of 2^k pi x] and z,
    with no x and no colour; so no Gaussian parameter changes when the colours change (in the
    appendix's reading they do), and they do change with z. The Gaussians keep their pixels'
    colours, as the paper says of both readings."""
    torch.manual_seed(0)
    B, V, H, W, F = 2, 2, 5, 6, 2
    dec = QueryDecoder(7, DecoderConfig(frequencies=F, hidden=8, head_hidden=4, point_input="main-text"))
    assert dec.query_point.in_channels == 2 * 3 * F
    points, colours = torch.rand(B, V, H, W, 3) - 0.5, torch.rand(B, V, H, W, 3)
    valid, z = torch.ones(B, V, H, W, dtype=torch.bool), torch.randn(B, 7)
    seen = []
    dec.query.register_forward_hook(lambda module, args, out: seen.append(out))
    out = dec(points, colours, valid, z)
    f_local = seen[0].reshape(B, V, 8, H, W)
    for b, v, i, j in [(0, 0, 0, 0), (1, 1, 4, 5), (1, 0, 2, 3)]:
        x = points[b, v, i, j]
        angles = torch.stack([2.0**k * math.pi * x for k in range(F)])  # (F, 3)
        gamma = torch.stack([angles.sin(), angles.cos()], 1).flatten()  # [sin k=0, cos k=0, sin k=1, ...]
        h = torch.relu(dec.query_point.weight[:, :, 0, 0] @ gamma + dec.query_point.bias + dec.query_latent.weight @ z[b])
        h = torch.relu(dec.query[1].weight[:, :, 0, 0] @ h + dec.query[1].bias)
        torch.testing.assert_close(f_local[b, v, :, i, j], h)
    recoloured = dec(points, torch.rand(B, V, H, W, 3), valid, z)
    for a, r in zip(out, recoloured):
        if a is not None:
            torch.testing.assert_close(a, r)
    assert out.colours is None and (dec(points, colours, valid, z + 1).opacities - out.opacities).abs().max() > 1e-5
    appendix = QueryDecoder(7, DecoderConfig(frequencies=F, hidden=8, head_hidden=4))
    assert appendix.query_point.in_channels == 2 * 3 * F + 6
    assert (appendix(points, torch.rand(B, V, H, W, 3), valid, z).opacities - appendix(points, colours, valid, z).opacities).abs().max() > 0
    with pytest.raises(ValueError, match="point_input"):
        QueryDecoder(7, DecoderConfig(point_input="main"))
    with pytest.raises(ValueError, match="main-text.*latent"):
        QueryDecoder(0, DecoderConfig(point_input="main-text"))


def test_colour_head_gives_the_gaussians_their_colour_and_the_image_its_gradient_to_z():
    """`decoder.colour_head` (a departure): the Gaussians' colours are sigmoid of a fifth head (grey
    at the start), not their pixels'; with the main-text reading the rendered image then does
    not depend on the input colours at all once z is given, and its gradient reaches z."""
    torch.manual_seed(0)
    v = _views()
    model = QGFS(
        QGFSConfig(
            EncoderConfig(views=2, latent=16, channels=16),
            DecoderConfig(frequencies=2, hidden=16, head_hidden=8, point_input="main-text", colour_head=True),
            scene_center=(0, 0, 0),
            scene_scale=1.0,
            workspace=(-5, -5, -5, 5, 5, 5),
        )
    )
    z = model.encode(v).detach()
    splats = model.splats(v, z)
    assert ((splats.colours - 0.5).abs() < 0.05).all()  # the head's last layer starts near zero
    assert (splats.colours - v.rgb.reshape(2, -1, 3)).abs().max() > 0.1
    with torch.no_grad():
        model.decoder.colour[2].weight.normal_()
    render = lambda views, code: model.render(model.splats(views, code), v.K[:, 0], v.cam2world[:, 0], 32, 24).features[..., :3]  # noqa: E731
    recoloured = Views(torch.rand_like(v.rgb), v.depth, v.K, v.cam2world)
    torch.testing.assert_close(render(recoloured, z), render(v, z))
    z_grad = z.clone().requires_grad_(True)
    render(v, z_grad).sum().backward()
    assert z_grad.grad.abs().max() > 0


def _ssim_at(a: np.ndarray, b: np.ndarray, r: int, c: int) -> float:
    """SSIM of one 11x11 window (top-left corner r, c) of 2-d images, from the definition."""
    x = np.arange(11) - 5
    g = np.exp(-(x**2) / (2 * 1.5**2))
    w = np.outer(g, g) / np.outer(g, g).sum()
    pa, pb = a[r : r + 11, c : c + 11], b[r : r + 11, c : c + 11]
    ma, mb = (w * pa).sum(), (w * pb).sum()
    va, vb = (w * pa**2).sum() - ma**2, (w * pb**2).sum() - mb**2
    cov = (w * pa * pb).sum() - ma * mb
    c1, c2 = 0.01**2, 0.03**2
    return ((2 * ma * mb + c1) * (2 * cov + c2)) / ((ma**2 + mb**2 + c1) * (va + vb + c2))


def test_ssim_against_the_definition():
    rng = np.random.default_rng(0)
    a = rng.random((11, 11))
    b = np.clip(a + rng.normal(0, 0.1, a.shape), 0, 1)
    got = float(ssim(torch.from_numpy(a)[None, :, :, None], torch.from_numpy(b)[None, :, :, None]))
    assert got == pytest.approx(_ssim_at(a, b, 0, 0), rel=1e-10)
    big_a, big_b = rng.random((14, 13)), rng.random((14, 13))
    windows = [_ssim_at(big_a, big_b, r, c) for r in range(4) for c in range(3)]
    got = float(ssim(torch.from_numpy(big_a)[None, :, :, None], torch.from_numpy(big_b)[None, :, :, None]))
    assert got == pytest.approx(np.mean(windows), rel=1e-10)
    same = torch.rand(2, 16, 16, 3)
    assert float(ssim(same, same)) == pytest.approx(1.0)


def test_ssim_of_constant_images_by_hand():
    # Constant images: variances and covariance vanish, SSIM = (2ab + C1) / (a^2 + b^2 + C1).
    a, b = 0.3, 0.7
    expected = (2 * a * b + 1e-4) / (a * a + b * b + 1e-4)
    got = float(ssim(torch.full((1, 12, 12, 3), a, dtype=torch.float64), torch.full((1, 12, 12, 3), b, dtype=torch.float64)))
    assert got == pytest.approx(expected, rel=1e-9)


def test_gs_and_feature_losses_by_hand():
    a = torch.full((1, 12, 12, 3), 0.3, dtype=torch.float64)
    b = torch.full((1, 12, 12, 3), 0.7, dtype=torch.float64)
    s = (2 * 0.21 + 1e-4) / (0.09 + 0.49 + 1e-4)
    assert float(gs_loss(a, b, lam=0.8)) == pytest.approx(0.8 * 0.4 + 0.2 * (1 - s), rel=1e-9)
    assert float(gs_loss(a, a)) == pytest.approx(0.0, abs=1e-12)
    # Features: target (1, 0, 0) everywhere but a background pixel (0); rendered (0, 1, 0).
    t = torch.zeros(1, 2, 2, 3, dtype=torch.float64)
    t[..., 0] = 1.0
    t[0, 0, 0] = 0.0
    r = torch.zeros_like(t)
    r[..., 1] = 1.0
    l1 = (t - r).abs().mean()  # (3 pixels * 2 + 1 pixel * 1) / 12
    assert float(l1) == pytest.approx(7 / 12)
    # cos = 0 on the 3 pixels with a target feature: 1 - cos = 1.
    assert float(feature_loss(t, r, eta=0.99)) == pytest.approx(0.99 * 7 / 12 + 0.01 * 1.0)
    assert float(feature_loss(t, t, eta=0.5)) == pytest.approx(0.0, abs=1e-12)


def test_total_loss_warm_up_leaves_out_the_feature_term():
    a, b = torch.rand(1, 12, 12, 3), torch.rand(1, 12, 12, 3)
    fa, fb = torch.rand(1, 12, 12, 3), torch.rand(1, 12, 12, 3)
    w = LossWeights(warmup_iterations=10)
    warm = total_loss(a, b, fa, fb, 9, w)
    after = total_loss(a, b, fa, fb, 10, w)
    assert float(warm["total"]) == pytest.approx(0.4 * float(warm["gs"]))
    assert float(after["total"]) == pytest.approx(0.4 * float(after["gs"]) + 0.6 * float(after["feat"]))
    fb.requires_grad_(True)
    b.requires_grad_(True)
    total_loss(a, b, fa, fb, 9, w)["total"].backward()
    assert fb.grad is None and b.grad is not None


def test_distractors_are_the_next_scene_decoded_with_this_scene_z():
    """`loss.distractors`: each scene's target is splatted with the next scene's Gaussians
    beside its own, every one decoded with this scene's z. Scene 0 has surfaces only in the
    left half of its input images and scene 1 only in the right half (both input views and the
    target share one camera): scene 0's plain render is empty on the right, its render with
    distractors is not, and what appears there changes when only scene 0's own images (hence
    its z) change."""
    from qsgf.model.objective import QGFSObjective, batch_views

    torch.manual_seed(0)
    v = _views()
    W = v.depth.shape[-1]
    depth = v.depth.clone()
    depth[0, :, :, W // 2 :] = 0.0
    depth[1, :, :, : W // 2] = 0.0
    cam2world = v.cam2world[:, :1].expand(-1, 2, -1, -1)
    model = _small_qgfs()
    objective = QGFSObjective(model.config, LossWeights(distractors=True, warmup_iterations=0))
    objective.qgfs.load_state_dict(model.state_dict())

    def batch(rgb):
        cams = {"K": v.K, "cam2world": cam2world, "target_K": v.K[:, 0], "target_cam2world": cam2world[:, 0]}
        return {"rgb": rgb, "depth": depth, **cams, "target_rgb": torch.rand(2, 24, 32, 3)}

    def distract(b):
        views = batch_views(b)
        return objective.render_with_distractors(b, views, objective.qgfs.encode(views))[0]

    with torch.no_grad():
        plain = objective.render_target(batch(v.rgb))
        distracted = distract(batch(v.rgb))
    right = (slice(6, None), slice(W // 2 + 2, None))  # away from the halves' border
    assert float(plain.alpha[0][right].max()) < 1e-3
    assert float(distracted.alpha[0][right].min()) > 0.05
    changed = v.rgb.clone()
    changed[0, :, :, : W // 2] = 1.0 - changed[0, :, :, : W // 2]
    with torch.no_grad():
        moved = distract(batch(changed))
    assert (moved.features[0][right] - distracted.features[0][right]).abs().max() > 1e-5
    # Without distractors the same change leaves scene 0's right half empty.
    with torch.no_grad():
        assert float(objective.render_target(batch(changed)).alpha[0][right].max()) < 1e-3
    # The training loss runs through them, and back to the encoder.
    objective(batch(v.rgb), step=1)["total"].backward()
    assert all(p.grad is not None and p.grad.abs().max() > 0 for p in objective.qgfs.encoder.parameters())


def test_point_reconstruction_is_finn_l_rec_of_the_input_views_from_z_points():
    """`loss.point_reconstruction`: L_points by hand on a known case. Input views of one grey
    (0.25, 0.5, 0.75) have luma 0.299 / 4 + 0.587 / 2 + 0.114 * 3 / 4 everywhere, so with the
    point decoder's weights zeroed and its bias 0.2 the error is (0.2 - luma)^2 exactly, and the
    objective's total is the paper's total plus the weight times it. Only z's feature points
    feed the decoder: its input is 2 x 3 points x 2 views wide. Without points in z the
    option is refused, naming it."""
    from qsgf.model.objective import QGFSObjective

    torch.manual_seed(0)
    v = _views()
    config = QGFSConfig(
        EncoderConfig(views=2, latent=16, channels=16, keypoints=3),
        DecoderConfig(frequencies=2, hidden=16, head_hidden=8),
        scene_center=(0, 0, 0),
        scene_scale=1.0,
        workspace=(-5, -5, -5, 5, 5, 5),
    )
    paper = QGFSObjective(config, LossWeights(warmup_iterations=0))
    finn = QGFSObjective(config, LossWeights(warmup_iterations=0, point_reconstruction=0.5, point_target_size=8))
    finn.qgfs.load_state_dict(paper.qgfs.state_dict())
    assert finn.point_decoder.in_features == 12 and finn.point_decoder.out_features == 2 * 8 * 8
    with torch.no_grad():
        finn.point_decoder.weight.zero_()
        finn.point_decoder.bias.fill_(0.2)
    rgb = torch.tensor([0.25, 0.5, 0.75]).expand_as(v.rgb).clone()
    batch = {
        "rgb": rgb,
        "depth": v.depth,
        "K": v.K,
        "cam2world": v.cam2world,
        "target_K": v.K[:, 0],
        "target_cam2world": v.cam2world[:, 0],
        "target_rgb": torch.rand(2, 24, 32, 3),
    }
    luma = 0.299 * 0.25 + 0.587 * 0.5 + 0.114 * 0.75
    with torch.no_grad():
        with_points, without = finn(batch, step=1), paper(batch, step=1)
    assert abs(float(with_points["points"]) - (0.2 - luma) ** 2) < 1e-6
    assert abs(float(with_points["total"] - without["total"]) - 0.5 * (0.2 - luma) ** 2) < 1e-6
    with pytest.raises(ValueError, match="loss.point_reconstruction"):
        QGFSObjective(_small_qgfs().config, LossWeights(point_reconstruction=1.0))


def test_away_from_marks_points_beyond_the_gap_from_every_surface_point():
    """`away_from` against the brute-force distances: points nearer than the gap to some valid
    surface point are never away, points farther than 2 * sqrt(3) gaps always are, invalid
    points never are, and invalid surface points do not count."""
    from qsgf.model.losses import away_from

    g = torch.Generator().manual_seed(0)
    gap = 0.01
    surface = torch.rand(2, 300, 3, generator=g) * 0.3
    surface_valid = torch.rand(2, 300, generator=g) > 0.2
    points = torch.rand(2, 500, 3, generator=g) * 0.4 - 0.05
    valid = torch.rand(2, 500, generator=g) > 0.1
    away = away_from(points, valid, surface, surface_valid, gap)
    for b in range(2):
        d = torch.cdist(points[b], surface[b][surface_valid[b]]).min(dim=1).values
        assert not away[b][d < gap].any()
        assert away[b][(d > 2 * math.sqrt(3) * gap) & valid[b]].all()
        assert not away[b][~valid[b]].any()
        assert away[b].any() and (~away[b] & valid[b]).any()  # both kinds occur in this draw
    # A point on an invalid surface point is away when nothing valid is near.
    lone = torch.tensor([[[5.0, 5.0, 5.0]]])
    assert away_from(lone, torch.tensor([[True]]), lone.clone(), torch.tensor([[False]]), gap).item()


def test_distractors_add_the_away_term_on_foreign_opacities():
    """L_away = mean -log(1 - o) over the foreign Gaussians away from this scene's surfaces;
    with two identical scenes none is away and the term is zero."""
    from qsgf.model.objective import QGFSObjective, batch_views

    torch.manual_seed(0)
    v = _views()
    model = _small_qgfs()
    objective = QGFSObjective(model.config, LossWeights(distractors=True, warmup_iterations=0))
    batch = {"rgb": v.rgb, "depth": v.depth, "K": v.K, "cam2world": v.cam2world, "target_K": v.K[:, 0]}
    batch |= {"target_cam2world": v.cam2world[:, 0], "target_rgb": torch.rand(2, 24, 32, 3)}
    losses = objective(batch, step=1)
    views = batch_views(batch)
    _, away = objective.render_with_distractors(batch, views, objective.qgfs.encode(views))
    assert away.numel() > 0
    torch.testing.assert_close(losses["away"], -torch.log1p(-away).mean())
    plain = QGFSObjective(model.config, LossWeights(warmup_iterations=0))
    plain.load_state_dict(objective.state_dict())
    rest = float((losses["total"] - losses["away"]).detach())
    assert rest != pytest.approx(float(plain(batch, step=1)["total"].detach()))  # the render itself includes the distractors too
    same = {k: (t[:1].expand_as(t).clone() if k != "target_rgb" else t) for k, t in batch.items()}
    assert float(objective(same, step=1)["away"].detach()) == 0.0


@pytest.mark.parametrize("scale", [1, 2])
def test_world_points_project_back_onto_where_the_softmax_looks(scale):
    """A world point is projected by hand (x = K [R | t] X) into a camera; softmax weights split
    bilinearly over the four map cells around that pixel (maps at 1/`scale` of the image, cell j
    covering pixels [j scale, (j + 1) scale)) and a depth image whose blocks average to the
    point's depth must give the point back (`world_points`, keypoint_space = "world")."""
    from qsgf.model.encoder import spatial_softmax, world_points

    H = W = 32
    h, w = H // scale, W // scale
    K = intrinsics(W, H, 60.0)
    world2cam = look_at((0.9, -0.6, 1.4), (0.0, 0.1, 0.8))
    cam2world = torch.linalg.inv(world2cam)
    P = torch.tensor([0.05, 0.12, 0.86], dtype=torch.float64)
    cam = world2cam[:3, :3] @ P + world2cam[:3, 3]
    u, v = (K @ cam)[:2] / cam[2]
    # The map's continuous coordinates of (u, v): cell j's centre is pixel (j + 1/2) scale.
    mu, mv = u / scale - 0.5, v / scale - 0.5
    j, i = int(mu), int(mv)
    a, b = mu - j, mv - i
    weights = torch.zeros(1, 1, h, w, dtype=torch.float64)
    weights[0, 0, i, j], weights[0, 0, i, j + 1] = (1 - a) * (1 - b), a * (1 - b)
    weights[0, 0, i + 1, j], weights[0, 0, i + 1, j + 1] = (1 - a) * b, a * b
    points, again = spatial_softmax(weights.log(), torch.tensor(1.0, dtype=torch.float64), with_weights=True)
    torch.testing.assert_close(again, weights)
    depth = torch.full((1, H, W), float(cam[2]), dtype=torch.float64)
    if scale == 2:  # within each 2x2 block the depths differ, their mean is the point's
        depth[0, 0::2, 0::2] += 0.3
        depth[0, 1::2, 1::2] -= 0.3
    got = world_points(weights, points, depth, K[None], cam2world[None], (H, W))
    torch.testing.assert_close(got[0, 0], P, atol=1e-9, rtol=0)


def test_world_keypoints_fill_z_with_three_numbers_a_point():
    torch.manual_seed(0)
    v = _views(B=2, V=2, H=16, W=16)
    enc = MultiViewEncoder(EncoderConfig(views=2, latent=24, channels=16, keypoints=4, keypoint_space="world"))
    z = enc(v.rgb, v.depth, v.K, v.cam2world)
    assert z.shape == (2, 24) and enc.point_numbers == 24 and not hasattr(enc, "fc") and torch.isfinite(z).all()
    moved = v.cam2world.clone()
    moved[..., 2, 3] += 0.25  # every camera 25 cm higher, seeing the same images: every point 25 cm higher
    torch.testing.assert_close(enc(v.rgb, v.depth, v.K, moved).reshape(2, 8, 3), z.reshape(2, 8, 3) + torch.tensor([0.0, 0.0, 0.25]))
    with pytest.raises(ValueError, match=r"model.encoder.keypoints: 3 x 4 feature points x 2 views do not fit in a latent of 16"):
        MultiViewEncoder(EncoderConfig(views=2, latent=16, channels=16, keypoints=4, keypoint_space="world"))
