"""HSE mask sources and embedders: the simulator and SAM hierarchies, masked crops, CLIP and SAM
loaded from checkpoint files (small randomly initialised models of the real architectures: the
mechanics, not the weights), the EfficientNet-Lite0 fallback, the per-view maps and the CLI's
errors for missing checkpoints."""

import json
from functools import partial

import numpy as np
import pytest
import torch

from qsgf.provenance import content_id
from qsgf.semantics.checkpoints import CheckpointError, ModelOptions
from qsgf.semantics.crops import masked_crops
from qsgf.semantics.hierarchy import MaskHierarchy
from qsgf.semantics.pooling import MODES, Level, pooled_regions
from qsgf.semantics.sam import load_sam, nest_masks
from qsgf.semantics.simulator_masks import SimulatorMasks
from synthetic_data import blank_episode

TABLE = {0: ("background", "background"), 1: ("cube", "cube_main"), 2: ("robot", "link1"), 3: ("robot", "finger"), 4: ("robot", "finger")}


def rect(h, w, top, left, bottom, right):
    m = np.zeros((h, w), dtype=bool)
    m[top:bottom, left:right] = True
    return m


def assert_nested(hierarchy: MaskHierarchy):
    """Scene first; objects in the scene; parts inside their objects, pixel for pixel."""
    assert hierarchy.masks.dtype == bool and hierarchy.masks.reshape(len(hierarchy), -1).any(1).all()
    for mask, level, parent in zip(hierarchy.masks, hierarchy.levels, hierarchy.parents):
        if level == Level.SCENE:
            assert parent == -1
            continue
        assert hierarchy.levels[parent] == level - 1
        assert not (mask & ~hierarchy.masks[parent]).any()


# ---------------------------------------------------------------- mask hierarchies


def test_simulator_masks_follow_the_table():
    seg = np.array([[0, 1, 1, 2], [0, 3, 4, 2], [9, 0, 0, 0]])  # id 9 is not in the table: background
    h = SimulatorMasks(TABLE).hierarchy(None, seg)
    assert h.names == ["a scene with cube, robot", "cube", "robot", "cube_main", "finger", "link1"]
    assert list(h.levels) == [Level.SCENE, Level.OBJECT, Level.OBJECT, Level.PART, Level.PART, Level.PART]
    np.testing.assert_array_equal(h.masks[0], np.isin(seg, [1, 2, 3, 4]))
    np.testing.assert_array_equal(h.masks[2], np.isin(seg, [2, 3, 4]))
    np.testing.assert_array_equal(h.masks[4], np.isin(seg, [3, 4]))  # one part over two ids
    assert list(h.parents) == [-1, 0, 0, 1, 2, 2]
    assert_nested(h)
    objects = h.select(MODES["clip+mask"])
    assert objects.names == ["cube", "robot"] and list(objects.parents) == [-1, -1]
    assert len(SimulatorMasks(TABLE).hierarchy(None, np.zeros((2, 2), dtype=np.int32))) == 0


def test_nest_masks_by_containment():
    h, w = 20, 20
    table = rect(h, w, 2, 2, 12, 18)  # object
    handle = rect(h, w, 4, 4, 8, 10)  # inside the table: part
    knob = rect(h, w, 5, 5, 7, 7)  # inside the handle: a part of the table too
    cup = rect(h, w, 14, 2, 19, 8)  # apart: object
    lid = rect(h, w, 10, 10, 14, 13)  # half in the table: below 0.9 contained -> object
    crumb = rect(h, w, 15, 3, 17, 5) | rect(h, w, 17, 3, 18, 4)  # all inside the cup -> part
    floor = np.ones((h, w), dtype=bool)  # > 90 % of the image: the scene stands for it
    masks = np.stack([knob, floor, cup, handle, crumb, lid, table])
    out = nest_masks(masks)
    assert_nested(out)
    assert out.levels[0] == Level.SCENE and out.masks[0].all()
    objects = [m for m, l in zip(out.masks, out.levels) if l == Level.OBJECT]
    assert [int(m.sum()) for m in objects] == [table.sum(), cup.sum(), lid.sum()]  # largest first
    parts = {int(m.sum()): int(p) for m, l, p in zip(out.masks, out.levels, out.parents) if l == Level.PART}
    assert parts == {handle.sum(): 1, crumb.sum(): 2, knob.sum(): 1}
    # A part 95 % inside its object is clipped to it.
    spill = rect(h, w, 3, 3, 12, 13) | rect(h, w, 12, 3, 13, 8)
    out = nest_masks(np.stack([table, spill]), containment=0.9)
    assert out.levels[2] == Level.PART and np.array_equal(out.masks[2], spill & table)
    none = nest_masks(np.zeros((0, h, w), dtype=bool))  # SAM kept no mask: the scene alone
    assert list(none.levels) == [Level.SCENE] and none.masks[0].all()
    with pytest.raises(ValueError, match="bool"):
        nest_masks(masks.astype(np.uint8))


# ---------------------------------------------------------------- pooling and crops


def test_pooled_regions_match_a_per_pixel_loop():
    rng = np.random.default_rng(3)
    masks = rng.random((6, 5, 7)) < 0.4
    emb = rng.normal(size=(6, 4)).astype(np.float32)
    levels = np.array([Level.SCENE, Level.OBJECT, Level.OBJECT, Level.PART, Level.PART, Level.PART])
    for mode, chosen in MODES.items():
        index, features = pooled_regions(torch.from_numpy(masks), torch.from_numpy(emb), torch.from_numpy(levels), mode)
        assert torch.all(features[0] == 0)
        for y in range(5):
            for x in range(7):
                mine = [m for m in range(6) if masks[m, y, x] and Level(levels[m]) in chosen]
                if not mine:
                    assert index[y, x] == 0
                    continue
                mean = np.mean([emb[m] / np.linalg.norm(emb[m]) for m in mine], axis=0)
                np.testing.assert_allclose(features[index[y, x]].numpy(), mean / np.linalg.norm(mean), atol=1e-5)


def test_masked_crop_blacks_out_crops_and_pads_to_a_square():
    rgb = np.arange(4 * 6 * 3, dtype=np.uint8).reshape(4, 6, 3) + 10
    mask = rect(4, 6, 1, 1, 3, 5)  # 2 x 4 box
    mask[1, 1] = False
    h = MaskHierarchy(np.stack([np.ones((4, 6), bool), mask]), np.array([Level.SCENE, Level.PART]), np.array([-1, 0]))
    crops = masked_crops(rgb, h, size=4)
    expected = np.zeros((4, 4, 3), np.float32)
    expected[1:3] = rgb[1:3, 1:5] / 255.0  # centred: one black row above and below
    expected[1, 0] = 0.0  # outside the mask
    np.testing.assert_allclose(crops[1].permute(1, 2, 0).numpy(), expected, atol=1e-6)
    scene = masked_crops(rgb, h, size=6)[0].permute(1, 2, 0).numpy()
    np.testing.assert_allclose(scene[1:5], rgb / 255.0, atol=1e-6)  # whole image, unmasked
    assert np.all(scene[0] == 0) and np.all(scene[5] == 0)


# ---------------------------------------------------------------- CLIP (open_clip)


TINY_CLIP = "qsgf-test-tiny-ViT"


@pytest.fixture(scope="module")
def clip_checkpoint(tmp_path_factory):
    """A randomly initialised open_clip ViT (2 layers, width 64, 512-d embeddings), saved as a state dict."""
    import open_clip

    folder = tmp_path_factory.mktemp("clip")
    (folder / f"{TINY_CLIP}.json").write_text(
        json.dumps(
            {
                "embed_dim": 512,
                "vision_cfg": {"image_size": 64, "layers": 2, "width": 64, "head_width": 32, "patch_size": 16},
                "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 64, "heads": 2, "layers": 1},
            }
        )
    )
    open_clip.add_model_config(folder / f"{TINY_CLIP}.json")
    torch.manual_seed(0)
    model = open_clip.create_model(TINY_CLIP)
    path = folder / "tiny_clip.pt"
    torch.save(model.state_dict(), path)
    return path, model.eval()


def test_clip_embedder_loads_the_checkpoint_and_embeds_crops(clip_checkpoint):
    import open_clip
    from PIL import Image

    from qsgf.semantics.clip import ClipEmbedder

    path, reference = clip_checkpoint
    emb = ClipEmbedder.from_options(ModelOptions(clip_checkpoint=str(path), clip_model=TINY_CLIP))
    for k, v in reference.state_dict().items():
        assert torch.equal(emb.model.state_dict()[k], v), k
    rgb = np.zeros((32, 32, 3), np.uint8)
    rgb[4:20, 6:26] = (220, 40, 40)
    rgb[22:30, 2:12] = (30, 30, 200)
    seg = np.zeros((32, 32), np.int64)
    seg[4:20, 6:26], seg[22:30, 2:12] = 1, 2
    h = SimulatorMasks({0: ("bg", "bg"), 1: ("box", "box"), 2: ("cup", "cup")}).hierarchy(rgb, seg)
    v = emb.embed(rgb, h)
    assert v.shape == (len(h), 512) and v.dtype == np.float32 and emb.dim == 512
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-5)
    # The scene is the whole image: compare with open_clip's own preprocessing of it.
    preprocess = open_clip.image_transform(64, is_train=False, mean=open_clip.OPENAI_DATASET_MEAN, std=open_clip.OPENAI_DATASET_STD)
    with torch.no_grad():
        ref = reference.encode_image(preprocess(Image.fromarray(rgb))[None], normalize=True)[0].numpy()
    assert float(ref @ v[0]) > 0.99
    assert emb.embed(rgb, h.select(frozenset())).shape == (0, 512)


def test_clip_checkpoint_errors(tmp_path, clip_checkpoint):
    from qsgf.semantics.clip import load_clip

    with pytest.raises(CheckpointError, match="--clip-checkpoint PATH"):
        load_clip(None, "ViT-B-32")
    with pytest.raises(CheckpointError, match="no such file"):
        load_clip(tmp_path / "missing.pt", "ViT-B-32")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="does not hold"):
        load_clip(junk, TINY_CLIP)
    with pytest.raises(CheckpointError, match="does not hold ViT-B-32"):
        load_clip(clip_checkpoint[0], "ViT-B-32")  # the tiny model's weights do not fit ViT-B-32
    with pytest.raises(ValueError, match="unknown CLIP architecture"):
        load_clip(clip_checkpoint[0], "ViT-Q-99")


# ---------------------------------------------------------------- SAM (segment-anything)


def tiny_sam(size=64, dim=32):
    """segment_anything's Sam with its real parts (ViT image encoder, prompt encoder, two-way
    mask decoder), shrunk: 64-pixel input, 2 encoder blocks, 32-d prompts. Random weights."""
    from segment_anything.modeling import ImageEncoderViT, MaskDecoder, PromptEncoder, Sam, TwoWayTransformer

    grid = size // 16
    torch.manual_seed(0)
    return Sam(
        image_encoder=ImageEncoderViT(
            img_size=size,
            patch_size=16,
            embed_dim=64,
            depth=2,
            num_heads=2,
            mlp_ratio=2,
            out_chans=dim,
            qkv_bias=True,
            norm_layer=partial(torch.nn.LayerNorm, eps=1e-6),
            use_rel_pos=True,
            window_size=2,
            global_attn_indexes=[1],
        ),
        prompt_encoder=PromptEncoder(embed_dim=dim, image_embedding_size=(grid, grid), input_image_size=(size, size), mask_in_chans=4),
        mask_decoder=MaskDecoder(
            num_multimask_outputs=3,
            transformer=TwoWayTransformer(depth=1, embedding_dim=dim, mlp_dim=64, num_heads=2),
            transformer_dim=dim,
            iou_head_depth=2,
            iou_head_hidden_dim=32,
        ),
        pixel_mean=[123.675, 116.28, 103.53],
        pixel_std=[58.395, 57.12, 57.375],
    ).eval()


def two_boxes(size=48):
    rgb = np.full((size, size, 3), 90, np.uint8)
    rgb[5:25, 8:40] = (210, 40, 40)
    rgb[30:45, 4:20] = (40, 200, 60)
    return rgb


def test_sam_masks_nest_on_a_random_model():
    from qsgf.semantics.sam import SamMasks

    # Quality filters off: a random model's masks would not pass them; the mechanics are the point.
    source = SamMasks(tiny_sam(), points_per_side=4, pred_iou_thresh=0.0, stability_score_thresh=0.0, box_nms_thresh=0.99)
    rgb = two_boxes()
    h = source.hierarchy(rgb, None)
    assert h.masks.shape[1:] == rgb.shape[:2] and h.names is None
    assert h.levels[0] == Level.SCENE and h.masks[0].all()
    assert (h.levels == Level.OBJECT).sum() >= 1
    assert_nested(h)
    with pytest.raises(ValueError, match="RGB"):
        source.hierarchy(None, None)


def test_sam_checkpoint_of_the_real_vit_b_loads(tmp_path):
    from segment_anything import sam_model_registry

    torch.manual_seed(0)
    reference = sam_model_registry["vit_b"]()
    path = tmp_path / "sam_vit_b_random.pth"
    torch.save(reference.state_dict(), path)
    model = load_sam(path, "vit_b")
    assert model.image_encoder.img_size == 1024
    for k, v in reference.state_dict().items():
        assert torch.equal(model.state_dict()[k], v), k
    tiny = tmp_path / "tiny.pth"
    torch.save(tiny_sam().state_dict(), tiny)
    with pytest.raises(CheckpointError, match="does not hold SAM vit_b weights"):
        load_sam(tiny, "vit_b")


def test_sam_checkpoint_errors(tmp_path):
    with pytest.raises(CheckpointError, match=r"sam_vit_b_01ec64\.pth.*--sam-checkpoint PATH"):
        load_sam(None, "vit_b")
    with pytest.raises(CheckpointError, match="no such file"):
        load_sam(tmp_path / "sam.pth", "vit_h")
    with pytest.raises(ValueError, match="vit_b"):
        load_sam(tmp_path / "sam.pth", "vit_x")


# ---------------------------------------------------------------- EfficientNet-Lite0


def test_image_embedder_loads_its_packaged_weights_offline():
    from qsgf.semantics.efficientnet import EfficientNetEmbedder

    emb = EfficientNetEmbedder()
    assert emb.dim == 1280
    # Trained weights, not an initialisation: batch-norm statistics were learned.
    assert not torch.allclose(emb.model._bn0.running_var, torch.ones_like(emb.model._bn0.running_var))
    rgb = two_boxes(64)
    seg = np.zeros((64, 64), np.int64)
    seg[5:25, 8:40], seg[30:45, 4:20] = 1, 2
    h = SimulatorMasks({0: ("bg", "bg"), 1: ("red", "red"), 2: ("green", "green")}).hierarchy(rgb, seg)
    v = emb.embed(rgb, h)
    assert v.shape == (len(h), 1280) and v.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-5)
    # Another red box, of other proportions elsewhere, lands nearer the red box than the green one.
    other = np.full((64, 64, 3), 90, np.uint8)
    other[40:54, 10:60] = (210, 40, 40)
    box = MaskHierarchy(rect(64, 64, 40, 10, 54, 60)[None], np.array([Level.OBJECT]), np.array([-1]))
    red_again = emb.embed(other, box)[0]
    red, green = v[h.names.index("red")], v[h.names.index("green")]
    assert red_again @ red > red_again @ green + 0.05


# ---------------------------------------------------------------- maps and the CLI


def _dataset(path, size=16):
    from qsgf.data import DatasetWriter

    meta = {
        "env_id": "test:Toy",
        "seed": 0,
        "cameras": ["a", "b"],
        "width": size,
        "height": size,
        "segmentation_table": {str(k): list(v) for k, v in TABLE.items()},
        "versions": {},
    }
    w = DatasetWriter(path, meta)
    rng = np.random.default_rng(0)
    n = 2
    seg = np.zeros((n, 2, size, size), np.int32)
    seg[..., 2:8, 2:9], seg[..., 9:14, 3:12], seg[..., 10:13, 10:15] = 1, 2, 3
    rgb = (rng.random((n, 2, size, size, 3)) * 255).astype(np.uint8)
    w.write_episode(0, blank_episode(n, 2, size, size, rgb=rgb, segmentation=seg))
    return w.finalize(1), seg


def test_maps_per_view_with_image_crops(tmp_path):
    import h5py

    from qsgf.semantics.autoencoder import TrainConfig
    from qsgf.semantics.maps import compute_maps

    data, seg = _dataset(tmp_path / "toy.h5")
    r = compute_maps(data, embedder="image", train=TrainConfig(epochs=3, batch_size=512), samples=1000, progress=False)
    assert r["path"].endswith("toy.semantics-image-clip_mask_part.h5") and r["dim"] == 1280
    with h5py.File(r["path"]) as f:
        assert "id_codes" not in f and json.loads(f.attrs["settings"])["masks"] == "sim"
        maps = f["episodes/ep_000000"][()].astype(np.float32)
    assert maps.shape == seg.shape + (3,)
    assert np.all(maps[seg == 0] == 0) and np.all(np.abs(maps[seg > 0]).sum(-1) > 0)
    for t in range(2):
        for v in range(2):
            for i in (1, 2, 3):  # one code per segment id within a view
                codes = maps[t, v][seg[t, v] == i]
                assert np.ptp(codes, axis=0).max() == 0
    assert compute_maps(data, embedder="image", train=TrainConfig(epochs=3, batch_size=512), samples=1000, progress=False)["cached"]


def test_maps_with_sam_masks(tmp_path, monkeypatch):
    import h5py

    from qsgf.semantics import maps
    from qsgf.semantics.autoencoder import TrainConfig
    from qsgf.semantics.sam import SamMasks

    source = SamMasks(tiny_sam(), points_per_side=3, pred_iou_thresh=0.0, stability_score_thresh=0.0)
    monkeypatch.setattr(maps, "make_mask_source", lambda name, table, options: source)
    data, seg = _dataset(tmp_path / "toy.h5")
    weights = tmp_path / "given.pth"  # never read: the mask source is the tiny SAM above
    weights.write_bytes(b"sam weights")
    options = ModelOptions(sam_checkpoint=str(weights))
    r = maps.compute_maps(
        data, masks="sam", embedder="image", models=options, train=TrainConfig(epochs=2, batch_size=512), samples=500, progress=False
    )
    assert r["path"].endswith("toy.semantics-sam-image-clip_mask_part.h5")
    with h5py.File(r["path"]) as f:
        settings = json.loads(f.attrs["settings"])
        assert settings["masks"] == "sam" and settings["sam_checkpoint"] == content_id(weights)  # the weights by content
        assert f["episodes/ep_000000"].shape == seg.shape + (3,)
    with pytest.raises(ValueError, match="SAM masks have none"):
        maps.compute_maps(data, masks="sam", embedder="text", models=options, overwrite=True, progress=False)


@pytest.mark.parametrize(
    "flags, needed",
    [
        (["--embedder", "clip"], "--clip-checkpoint PATH"),
        (
            ["--embedder", "clip", "--clip-checkpoint", "/nonexistent/open_clip_pytorch_model.bin"],
            "/nonexistent/open_clip_pytorch_model.bin: no such file",
        ),
        (["--masks", "sam", "--embedder", "image", "--sam-model", "vit_h"], "sam_vit_h_4b8939.pth"),
        (["--masks", "sam", "--embedder", "image"], "--sam-checkpoint PATH"),
    ],
)
def test_cli_names_the_missing_checkpoint(tmp_path, capsys, flags, needed):
    from qsgf.cli import main

    data, _ = _dataset(tmp_path / "toy.h5")
    assert main(["semantics", str(data), "--quiet", *flags]) == 2
    err = capsys.readouterr().err
    assert needed in err and "Traceback" not in err
    assert err.startswith("qsgf semantics: ")
