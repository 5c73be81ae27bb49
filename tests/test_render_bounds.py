"""qsgf.rasterize refuses a call whose tile-Gaussian pair buffers exceed the limit
(QSGF_MAX_RENDER_BYTES, 8 GiB by default) with a ValueError, before allocating them, and the
process goes on."""

import pytest
import torch

from qsgf import _splat, rasterize

LIMIT_VAR = "QSGF_MAX_RENDER_BYTES"


def large(n, size, C=3):
    """n Gaussians that each cover all of a size x size image: n * (size / 16)^2 pairs."""
    f = size / 2
    return dict(
        means=torch.tensor([0.0, 0.0, 2.0]).expand(1, n, 3).clone(),
        quats=torch.tensor([1.0, 0.0, 0.0, 0.0]).expand(1, n, 4).clone(),
        scales=torch.full((1, n, 3), 50.0),
        opacities=torch.full((1, n), 0.5),
        features=torch.rand(1, n, C),
        viewmats=torch.eye(4)[None],
        Ks=torch.tensor([[[f, 0.0, f], [0.0, f, f], [0.0, 0.0, 1.0]]]),
        width=size,
        height=size,
    )


def test_a_call_over_a_small_limit_is_refused_and_the_process_goes_on(monkeypatch):
    monkeypatch.setenv(LIMIT_VAR, str(1 << 20))
    with pytest.raises(ValueError, match=r"above the limit of 1\.0 MiB \(QSGF_MAX_RENDER_BYTES\)") as refused:
        rasterize(**large(100_000, 512))
    message = str(refused.value)
    assert message.startswith("rasterize: image 0 needs 102400000 tile-Gaussian pairs"), message
    assert "render fewer or smaller Gaussians or a smaller image, or raise the limit" in message
    assert "\n" not in message
    assert isinstance(refused.value, MemoryError) and isinstance(refused.value, _splat.RenderTooLarge)
    # Alive: a small scene renders under the same limit (100 x 16 tiles x ~250 bytes).
    out = rasterize(**large(100, 64))
    assert out.alpha.shape == (1, 64, 64) and torch.isfinite(out.features).all()


def test_the_reported_scene_is_refused_at_the_default_limit(monkeypatch):
    """100 000 large Gaussians at 512 x 512 aborted the process; ~24 GiB of pair buffers."""
    monkeypatch.delenv(LIMIT_VAR, raising=False)
    with pytest.raises(ValueError, match=r"GiB of work lists, above the limit of 8\.0 GiB \(QSGF_MAX_RENDER_BYTES\)"):
        rasterize(**large(100_000, 512))


def test_raising_the_limit_lets_the_call_through(monkeypatch):
    scene = large(200, 128)  # 200 x 64 pairs, a few MB
    monkeypatch.setenv(LIMIT_VAR, "100000")
    with pytest.raises(ValueError, match="limit of 97.7 KiB"):
        rasterize(**scene)
    monkeypatch.setenv(LIMIT_VAR, str(1 << 30))
    assert rasterize(**scene).alpha.shape == (1, 128, 128)


def test_a_bad_limit_is_named(monkeypatch):
    monkeypatch.setenv(LIMIT_VAR, "8GB")
    with pytest.raises(ValueError, match="QSGF_MAX_RENDER_BYTES must be a whole number of bytes"):
        rasterize(**large(10, 64))
