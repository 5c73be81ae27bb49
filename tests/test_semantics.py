"""HSE: masked average pooling against hand-computed maps, and the autoencoder."""

import math

import pytest
import torch

from qsgf.semantics import Level, hierarchical_feature_map, load_autoencoder, save_autoencoder, train_autoencoder
from qsgf.semantics.autoencoder import AutoencoderConfig, TrainConfig


def _masks(*rows):
    return torch.tensor(rows, dtype=torch.bool)


def test_map_assigns_normalised_embedding_to_each_mask():
    # 2 x 3 image; object A covers the left two columns, object B the right column.
    masks = torch.stack([_masks([1, 1, 0], [1, 1, 0]), _masks([0, 0, 1], [0, 0, 0])])
    emb = torch.tensor([[3.0, 4.0], [0.0, -2.0]])
    levels = torch.tensor([Level.OBJECT, Level.OBJECT])
    f, valid = hierarchical_feature_map(masks, emb, levels, "clip+mask")
    assert torch.equal(valid, _masks([1, 1, 1], [1, 1, 0]))
    assert torch.allclose(f[0, 0], torch.tensor([0.6, 0.8]))
    assert torch.allclose(f[1, 1], torch.tensor([0.6, 0.8]))
    assert torch.allclose(f[0, 2], torch.tensor([0.0, -1.0]))
    assert torch.equal(f[1, 2], torch.zeros(2))


def test_pixel_in_object_and_part_averages_then_normalises():
    masks = torch.stack([_masks([1, 1]), _masks([0, 1])])  # 1 x 2: object, and its part
    emb = torch.tensor([[1.0, 0.0], [0.0, 5.0]])
    levels = torch.tensor([Level.OBJECT, Level.PART])
    f, _ = hierarchical_feature_map(masks, emb, levels, "clip+mask+part")
    assert torch.allclose(f[0, 0], torch.tensor([1.0, 0.0]))
    # mean of (1, 0) and (0, 1) is (0.5, 0.5), normalised to (1, 1) / sqrt(2).
    assert torch.allclose(f[0, 1], torch.tensor([1.0, 1.0]) / math.sqrt(2))
    # Without parts the part is ignored.
    f_obj, _ = hierarchical_feature_map(masks, emb, levels, "clip+mask")
    assert torch.allclose(f_obj[0, 1], torch.tensor([1.0, 0.0]))


def test_clip_mode_uses_the_scene_embedding_everywhere():
    masks = torch.stack([torch.ones(2, 2, dtype=torch.bool), _masks([1, 0], [0, 0])])
    emb = torch.tensor([[0.0, 2.0, 0.0], [1.0, 0.0, 0.0]])
    f, valid = hierarchical_feature_map(masks, emb, torch.tensor([Level.SCENE, Level.OBJECT]), "clip")
    assert valid.all()
    assert torch.allclose(f, torch.tensor([0.0, 1.0, 0.0]).expand(2, 2, 3))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(mode="parts"), "mode"),
        (dict(masks=torch.ones(2, 2, 2)), "masks"),
        (dict(embeddings=torch.ones(3, 4)), "embeddings"),
        (dict(levels=torch.tensor([1])), "levels"),
        (dict(embeddings=torch.tensor([[1.0, float("nan")], [1.0, 0.0]])), "non-finite"),
    ],
)
def test_map_bad_input(kwargs, match):
    args = dict(masks=torch.ones(2, 2, 2, dtype=torch.bool), embeddings=torch.ones(2, 2), levels=torch.tensor([1, 2]), mode="clip+mask")
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        hierarchical_feature_map(**args)


def clustered_features(clusters=6, per=300, dim=64, noise=0.05, seed=0):
    g = torch.Generator().manual_seed(seed)
    centres = torch.nn.functional.normalize(torch.randn(clusters, dim, generator=g), dim=-1)
    x = centres.repeat_interleave(per, 0) + noise * torch.randn(clusters * per, dim, generator=g) / math.sqrt(dim)
    return torch.nn.functional.normalize(x, dim=-1), centres


def test_autoencoder_reconstructs_clustered_features(tmp_path):
    x, centres = clustered_features()
    model, history = train_autoencoder(x, AutoencoderConfig(dim=64), TrainConfig(epochs=60, lr=2e-3, batch_size=256))
    assert history[-1] < 0.1 * history[0]
    with torch.no_grad():
        codes = model.encode(x)
        recon = model(centres)
    assert codes.shape == (len(x), 3) and codes.abs().max() <= 1.0
    # Each cluster centre comes back close to itself (cosine > 0.95) and far from the others.
    cos = torch.nn.functional.normalize(recon, dim=-1) @ centres.T
    assert torch.all(cos.diagonal() > 0.95), cos.diagonal()
    assert torch.all(cos.argmax(1) == torch.arange(len(centres)))
    path = save_autoencoder(model, tmp_path / "ae.pt")
    again = load_autoencoder(path)
    with torch.no_grad():
        assert torch.equal(again.encode(x[:5]), model.encode(x[:5]))


def test_autoencoder_bad_input(tmp_path):
    with pytest.raises(ValueError, match="features"):
        train_autoencoder(torch.zeros(0, 8))
    with pytest.raises(ValueError, match="expects 512"):
        train_autoencoder(torch.zeros(4, 8), AutoencoderConfig())
    with pytest.raises(FileNotFoundError, match="no autoencoder"):
        load_autoencoder(tmp_path / "missing.pt")
