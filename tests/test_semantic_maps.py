"""HSE on datasets: names, per-id pooling against hand-computed values, the offline text
embedder, and `compute_maps` end to end on a small synthetic dataset."""

import numpy as np
import pytest

from qsgf.data import DatasetWriter
from qsgf.semantics.autoencoder import TrainConfig
from qsgf.semantics.embedders import NameEmbedder, readable
from qsgf.semantics.maps import compute_maps, id_features
from synthetic_data import blank_episode

TABLE = {0: ("background", "background"), 1: ("cube", "cube_main"), 2: ("robot", "link1"), 3: ("robot", "finger")}


def fake_embed(names):
    """A fixed random unit vector per name."""
    out = []
    for n in names:
        v = np.random.default_rng(abs(hash(n)) % 2**32).normal(size=8)
        out.append(v / np.linalg.norm(v))
    return np.asarray(out, dtype=np.float32)


def unit(v):
    return v / np.linalg.norm(v)


def test_readable_names():
    assert readable("panda_leftfinger") == "panda leftfinger"
    assert readable("cubeA") == "cube a"
    assert readable("robot0_link3") == "robot link 3"
    assert readable("table-workspace") == "table workspace"


@pytest.mark.parametrize("mode", ["clip", "clip+mask", "clip+mask+part"])
def test_id_features_follow_the_hierarchy(mode):
    f = id_features(TABLE, fake_embed, mode)
    e = dict(zip(["cube", "robot", "cube_main", "link1", "finger"], fake_embed(["cube", "robot", "cube_main", "link1", "finger"])))
    assert np.all(f[0] == 0)
    if mode == "clip":
        scene = fake_embed(["a scene with cube, robot"])[0]
        for i in (1, 2, 3):
            np.testing.assert_allclose(f[i], scene, atol=1e-6)
    elif mode == "clip+mask":
        np.testing.assert_allclose(f[2], e["robot"], atol=1e-6)
        np.testing.assert_allclose(f[3], e["robot"], atol=1e-6)
    else:
        np.testing.assert_allclose(f[1], unit(e["cube"] + e["cube_main"]), atol=1e-6)
        np.testing.assert_allclose(f[3], unit(e["robot"] + e["finger"]), atol=1e-6)
        assert not np.allclose(f[2], f[3])


def test_text_embedder_runs_offline_and_separates_names(capfd):
    from transformers.utils import logging as transformers_logging

    capfd.readouterr()
    emb = NameEmbedder()
    # Loading writes no bar of its own between the runner's progress lines, and leaves
    # transformers' bars as they were.
    assert capfd.readouterr().err == "" and transformers_logging.is_progress_bar_enabled()
    v = emb.embed_names(["cube", "cubeA", "panda_leftfinger"])
    assert v.shape == (3, 384)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-5)
    assert v[0] @ v[1] > v[0] @ v[2]
    # Through the embedder interface: one vector per named mask; unnamed (SAM) masks are refused.
    from qsgf.semantics.simulator_masks import SimulatorMasks

    h = SimulatorMasks(TABLE).hierarchy(None, np.array([[0, 1, 2, 3]]))
    np.testing.assert_allclose(emb.embed(None, h), emb.embed_names(h.names), atol=1e-6)
    h.names = None
    with pytest.raises(ValueError, match="mask names"):
        emb.embed(None, h)


def _dataset(path, table=TABLE):
    meta = {
        "env_id": "test:Toy",
        "seed": 0,
        "cameras": ["a"],
        "width": 4,
        "height": 3,
        "segmentation_table": {str(k): list(v) for k, v in table.items()},
        "versions": {},
    }
    w = DatasetWriter(path, meta)
    for ep in range(2):
        n = 3
        seg = np.random.default_rng(ep).integers(0, len(table), (n, 1, 3, 4)).astype(np.int32)
        w.write_episode(ep, blank_episode(n, 1, 3, 4, segmentation=seg))
    return w.finalize(2)


def test_compute_maps_writes_consistent_codes(tmp_path):
    import h5py

    data = _dataset(tmp_path / "toy.h5")
    r = compute_maps(data, train=TrainConfig(epochs=5, batch_size=512), samples=2000, progress=False)
    with h5py.File(r["path"]) as f:
        codes = f["id_codes"][()]
        assert codes.shape == (4, 3) and np.all(codes[0] == 0) and np.abs(codes).max() <= 1
        maps = f["episodes/ep_000001"][()]
    from qsgf.data import MultiViewDataset

    with MultiViewDataset(data) as ds:
        seg = ds.episode(1)["segmentation"]
    assert maps.shape == seg.shape + (3,)
    np.testing.assert_allclose(maps.astype(np.float32), codes[seg], atol=1e-3)
    same = TrainConfig(epochs=5, batch_size=512)
    assert compute_maps(data, train=same, samples=2000, progress=False)["cached"]
    # Other training of the autoencoder makes other codes: the maps are not reused for it.
    with pytest.raises(FileExistsError, match="autoencoder_samples, autoencoder_training"):
        compute_maps(data, progress=False)
    with pytest.raises(FileExistsError, match="\\(autoencoder_training\\)"):
        compute_maps(data, train=TrainConfig(epochs=6, batch_size=512), samples=2000, progress=False)
    with pytest.raises(ValueError, match="mode"):
        compute_maps(data, mode="parts", progress=False)
    bare = _dataset(tmp_path / "bare.h5", table={0: ("background", "background")})
    with pytest.raises(ValueError, match="no segmentation ids"):
        compute_maps(bare, progress=False)
