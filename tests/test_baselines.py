"""Baselines behind the pretraining interface: each trains with a falling loss on a fixed
batch and gives the encoder's latent; CURL's crops keep the cameras consistent."""

import pytest
import torch

from qsgf.baselines.curl import random_shift
from qsgf.baselines.nerf import box_interval, compose, composite
from qsgf.geometry import unproject_depth
from qsgf.pretraining import DataSection, PretrainConfig, build_model, scene_bounds
from qsgf.pretraining.samples import PretrainSamples
from qsgf.pretraining.train import collate
from synthetic_data import WORKSPACE, write_tabletop_dataset


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    dataset, semantics = write_tabletop_dataset(tmp_path_factory.mktemp("data") / "tabletop.h5", episodes=2)
    samples = PretrainSamples(dataset, [0, 1], inputs=2, semantics=semantics, workspace=WORKSPACE)
    return collate([samples[i] for i in range(4)])


def fit(model, batch, steps: int) -> list[float]:
    """Adam steps on one fixed batch; the losses."""
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for step in range(steps):
        loss = model(batch, step)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return losses


def small_config(method: str) -> PretrainConfig:
    """A baseline's config at the size of these tests (latent 24, small NeRF fields)."""
    cfg = PretrainConfig(method=method, data=DataSection(inputs=2))
    cfg.model.encoder.latent, cfg.model.encoder.channels = 24, 16
    cfg.model.workspace = WORKSPACE
    cfg.model.scene_center, cfg.model.scene_scale = scene_bounds(WORKSPACE)
    for nerf in (cfg.nerf, cfg.snerl):
        nerf.rays, nerf.coarse, nerf.fine, nerf.width, nerf.classes = 128, 16, 16, 64, 2
    cfg.snerl.feature_dim = 112  # EfficientNet-Lite0's, as `resolve` sets it
    # NeRF-RL's object slots as `resolve` sets them from the tabletop's one object ("table").
    cfg.nerf.object_latent, cfg.nerf.slots, cfg.nerf.slot_of_id = 24, ("table",), (0, 1)
    return cfg


def encode(model, batch):
    return model.encoder(batch["rgb"], batch["depth"], batch["K"], batch["cam2world"], batch["segmentation"])


@pytest.mark.parametrize("method", ["cnn-ae", "curl", "nerf-rl", "snerl"])
def test_baseline_loss_falls_and_latent_has_the_interface_shape(method, batch):
    torch.manual_seed(0)
    cfg = small_config(method)
    cfg.cnn_ae.target_size = 16  # smaller than the 32x32 views: its pictures are enlarged to theirs
    model = build_model(cfg)
    losses = fit(model, batch, 30)
    assert sum(losses[-5:]) / 5 < 0.8 * sum(losses[:5]) / 5, losses[::5]
    z = encode(model, batch)
    assert z.shape == (4, 24)
    metrics = model.metrics(batch)
    assert metrics and all(isinstance(v, float) for v in metrics.values())
    rows = model.picture_rows(batch)
    assert len(rows) == 4 and all(p.shape == batch["rgb"].shape[2:] for row in rows for p in row)  # one size: save_grid needs it


def test_gsrl_pretraining_loss_falls_without_latent_or_semantics(batch):
    """GSRL's Gaussians are QGFS's per-pixel heads without z; its state (the PointNet) is
    tested in tests/test_rl_encoders.py."""
    torch.manual_seed(0)
    cfg = PretrainConfig(method="gsrl", data=DataSection(inputs=2))
    cfg.model.workspace = WORKSPACE
    cfg.model.scene_center, cfg.model.scene_scale = scene_bounds(WORKSPACE)
    model = build_model(cfg)
    assert model.encoder is None and not model.semantic
    losses = fit(model, batch, 30)
    assert sum(losses[-5:]) / 5 < 0.9 * sum(losses[:5]) / 5, losses[::5]
    assert model.metrics(batch)["psnr"] > 0 and len(model.picture_rows(batch)) == 4


def test_pointnet_equals_its_plain_definition_with_tied_points():
    """GSRL's PointNet, head(max over points of relu(MLP)), written out layer by layer with the
    ReLU on every point and amax (which shares a tie's gradient): the same output and the same
    parameter gradients, here with every point duplicated so that each max is a tie."""
    from qsgf.baselines.gsrl import POINT_FEATURES, PointNetEncoder

    torch.manual_seed(0)
    net = PointNetEncoder(8, hidden=(16, 32)).double()
    with torch.no_grad():
        net.per_point[-2].bias[:16] -= 100.0  # half the features below zero at every point: their ReLU matters
    half = torch.randn(3, 20, POINT_FEATURES, dtype=torch.float64)
    points = torch.cat([half, half], dim=1)

    def plain(points):
        x = points
        for layer in net.per_point:
            x = torch.relu(torch.nn.functional.linear(x, layer.weight, layer.bias)) if isinstance(layer, torch.nn.Linear) else x
        return net.head(x.amax(dim=1))

    def output_and_grads(fn):
        net.zero_grad()
        out = fn(points)
        (out * torch.arange(out.numel(), dtype=out.dtype).reshape(out.shape)).sum().backward()
        return out.detach(), [p.grad.clone() for p in net.parameters()]

    out, grads = output_and_grads(net)
    ref, ref_grads = output_and_grads(plain)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    for g, r in zip(grads, ref_grads):
        torch.testing.assert_close(g, r, rtol=1e-10, atol=1e-12)
    assert net(points[0]).shape == (8,)  # one observation without a batch dimension


@pytest.mark.parametrize("semantic", [False, True])
def test_nerf_field_equals_its_plain_definition_on_broadcast_inputs(semantic):
    """The field as NeRF writes it, each layer on the concatenation of its inputs repeated at
    every point and object, against FieldMLP given a direction per ray and a latent per object
    and ray (the shapes NeRF-RL's composition passes): the same densities, values and
    parameter gradients."""
    from qsgf.baselines.nerf import FieldMLP, NeRFConfig
    from qsgf.geometry import positional_encoding

    torch.manual_seed(0)
    cfg = NeRFConfig(layers=3, width=16, frequencies=3, direction_frequencies=2, semantic=semantic, classes=3, feature_dim=2)
    field = FieldMLP(5, cfg).double()
    K, R, S = 3, 4, 6
    x = torch.randn(R, S, 3, dtype=torch.float64)
    d = torch.nn.functional.normalize(torch.randn(R, 1, 3, dtype=torch.float64), dim=-1)
    z = torch.randn(K, R, 1, 5, dtype=torch.float64)

    def plain():
        xs, ds, zs = x.expand(K, R, S, 3), d.expand(K, R, S, 3), z.expand(K, R, S, 5)
        h = torch.cat([xs, positional_encoding(xs, 3), zs], -1)
        for layer in field.body:
            h = torch.relu(torch.nn.functional.linear(h, layer.weight, layer.bias)) if isinstance(layer, torch.nn.Linear) else h
        out = field.head(h)
        c = torch.relu(field.colour[0](torch.cat([h, ds, positional_encoding(ds, 2)], -1)))
        values = [torch.sigmoid(field.colour[2](c))] + ([out[..., 1:4], out[..., 4:]] if semantic else [])
        return torch.nn.functional.softplus(out[..., 0]), torch.cat(values, -1)

    def run(fn):
        field.zero_grad()
        sigma, values = fn()
        (sigma.sum() + (values * torch.linspace(-1, 1, values.shape[-1], dtype=values.dtype)).sum()).backward()
        return sigma.detach(), values.detach(), [p.grad.clone() for p in field.parameters()]

    sigma, values, grads = run(lambda: field(x, d, z))
    ref_sigma, ref_values, ref_grads = run(plain)
    assert sigma.shape == (K, R, S) and values.shape == (K, R, S, 3 + (5 if semantic else 0))
    torch.testing.assert_close(sigma, ref_sigma, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(values, ref_values, rtol=1e-12, atol=1e-12)
    for g, r in zip(grads, ref_grads):
        torch.testing.assert_close(g, r, rtol=1e-10, atol=1e-12)


def test_curl_shift_moves_pixels_and_intrinsics_together(batch):
    shifted = random_shift(batch, 3, torch.Generator().manual_seed(1))
    before, _ = unproject_depth(batch["depth"], batch["K"], batch["cam2world"])
    after, valid_a = unproject_depth(shifted["depth"], shifted["K"], shifted["cam2world"])
    assert valid_a.float().mean() > 0.3
    dK = shifted["K"][..., :2, 2] - batch["K"][..., :2, 2]
    assert dK.abs().max() <= 3 and dK.abs().max() > 0
    # An interior pixel (v, u) of the shifted view is the original's (v - dy, u - dx), and it
    # unprojects, with the moved principal point, to the same world point.
    b, v = 0, 0
    dx, dy = int(dK[b, v, 0]), int(dK[b, v, 1])
    torch.testing.assert_close(shifted["rgb"][b, v, 10, 10], batch["rgb"][b, v, 10 - dy, 10 - dx])
    torch.testing.assert_close(after[b, v, 10, 10], before[b, v, 10 - dy, 10 - dx], atol=1e-5, rtol=1e-5)


def test_volumetric_rendering_of_a_hand_computed_ray():
    """Three samples at t = 1, 2, 3 with sigma = 0.5, 1, 2 and far = 4: delta = 1 each,
    alpha_i = 1 - exp(-sigma_i), T = 1, exp(-0.5), exp(-1.5)."""
    import math

    sigma = torch.tensor([[0.5, 1.0, 2.0]], dtype=torch.float64)
    t = torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64)
    values = torch.tensor([[[1.0], [10.0], [100.0]]], dtype=torch.float64)
    out, w = composite(sigma, values, t, torch.tensor([4.0], dtype=torch.float64))
    expected_w = [1 - math.exp(-0.5), math.exp(-0.5) * (1 - math.exp(-1.0)), math.exp(-1.5) * (1 - math.exp(-2.0))]
    torch.testing.assert_close(w[0], torch.tensor(expected_w, dtype=torch.float64))
    assert float(out[0, 0]) == pytest.approx(expected_w[0] + 10 * expected_w[1] + 100 * expected_w[2])


def test_rays_enter_and_leave_the_workspace_box():
    origins = torch.tensor([[0.0, 0.0, 2.0], [5.0, 5.0, 5.0]])
    dirs = torch.tensor([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    near, far, hit = box_interval(origins, dirs, (-0.5, -0.5, -0.05, 0.5, 0.5, 0.4))
    assert hit.tolist() == [True, False]
    assert float(near[0]) == pytest.approx(1.6) and float(far[0]) == pytest.approx(2.05)


@pytest.mark.parametrize("method", ["cnn-ae", "curl"])
def test_baselines_pretrain_through_the_cli_and_report_their_own_metrics(method, tmp_path):
    """`qsgf pretrain` with a baseline's method ends with exit 0 and its held-out metrics
    (it printed QGFS's SSIM before, which the baselines do not measure)."""
    import subprocess
    import sys

    from synthetic_data import write_tabletop_dataset

    dataset, _ = write_tabletop_dataset(tmp_path / "tabletop.h5", episodes=3)
    config = tmp_path / "pretrain.toml"
    config.write_text(
        f'method = "{method}"\n[data]\ndataset = "{dataset}"\nsemantics = ""\ninputs = 2\nholdout_episodes = 1\n'
        f'[model.encoder]\nlatent = 16\nchannels = 8\n[train]\nout = "{tmp_path / "run"}"\nmax_steps = 2\nbatch_size = 2\nthreads = 1\n'
    )
    r = subprocess.run([sys.executable, "-m", "qsgf", "pretrain", str(config), "--quiet"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "held-out" in r.stdout and (tmp_path / "run" / "model.pt").exists()


def test_spatial_softmax_points_sit_on_synthetic_peaks():
    """Finn et al.'s feature point of a map with one sharp peak is the peak's image position:
    x from -1 (left column) to 1 (right), y from -1 (top row) to 1 (bottom)."""
    from qsgf.model.encoder import spatial_softmax

    H, W = 9, 13
    maps = torch.full((2, 3, H, W), -50.0)
    peaks = [[(0, 0), (4, 6), (8, 12)], [(2, 11), (7, 1), (5, 5)]]  # (row, column)
    for b, row in enumerate(peaks):
        for c, (i, j) in enumerate(row):
            maps[b, c, i, j] = 50.0
    points = spatial_softmax(maps, torch.tensor(1.0))
    expected = torch.tensor([[[-1 + 2 * j / (W - 1), -1 + 2 * i / (H - 1)] for i, j in row] for row in peaks])
    torch.testing.assert_close(points, expected, atol=1e-6, rtol=0)
    # A flat map's point is the image centre; a high temperature flattens any map.
    torch.testing.assert_close(spatial_softmax(torch.zeros(1, 1, H, W), torch.tensor(1.0)), torch.zeros(1, 1, 2), atol=1e-6, rtol=0)
    assert spatial_softmax(maps, torch.tensor(1e6)).abs().max() < 1e-3


def test_cnn_ae_latent_is_the_feature_points_and_it_overfits_one_batch(batch):
    """z is (x, y) per feature point per view, in [-1, 1]; one batch is reconstructed (the
    downsampled grayscale views) far below the error of predicting their mean image."""
    from qsgf.baselines.cnn_ae import CNNAE, CNNAEConfig
    from qsgf.model.encoder import EncoderConfig

    torch.manual_seed(0)
    model = CNNAE(EncoderConfig(views=2, latent=32), CNNAEConfig(channels=16, target_size=16))
    z = model.encoder(batch["rgb"], batch["depth"], batch["K"], batch["cam2world"])
    assert z.shape == (4, 32) and z.abs().max() <= 1
    # View 1's points depend on view 1 alone.
    other = batch["rgb"].clone()
    other[:, 1] = other[:, 1].flip(-2)
    z_other = model.encoder(other, batch["depth"], batch["K"], batch["cam2world"])
    torch.testing.assert_close(z_other[:, :16], z[:, :16])
    assert (z_other[:, 16:] - z[:, 16:]).abs().max() > 1e-3
    target = model.target(batch)
    assert target.shape == (4, 2, 16, 16)
    mean_image_error = float(((target - target.mean(0)) ** 2).mean())
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for step in range(500):
        loss = model(batch, step)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss) < 0.1 * mean_image_error, (float(loss), mean_image_error)  # measured: 0.04x
    with pytest.raises(ValueError, match="model.encoder.latent"):
        CNNAE(EncoderConfig(views=2, latent=30))


def test_curl_overfits_a_batch_whose_positives_are_its_anchors(batch):
    """Without the random shift a sample's key is its own query's image: CURL matches every
    sample of the batch to itself within 60 steps (loss measured at 0.0). With the default
    +-4 px shifts this batch's loss stays near ln 2: its two states differ by objects moved
    about as far as the shifts, so each sample stays confused with the other state seen by
    the same cameras (docs/BASELINES.md)."""
    torch.manual_seed(0)
    cfg = small_config("curl")
    cfg.curl.shift = 0
    model = build_model(cfg)
    fit(model, batch, 60)
    out = model(batch, 10**6)
    assert float(out["contrastive"]) < 0.01 and float(out["accuracy"]) == 1.0


@pytest.mark.parametrize("method", ["nerf-rl", "snerl"])
def test_nerf_baselines_overfit_one_batch(method, batch):
    """150 steps on one batch: the RGB error of the coarse + fine renders of random rays below
    0.5 of predicting the batch's mean colour with both (measured: 0.38 for each), and SNeRL's
    semantic cross-entropy, whose weight is 0.004, below 0.65 per render (ln 2 = 0.69 at chance
    over its 2 classes; measured 0.54: the loss sums the coarse and the fine render's)."""
    torch.manual_seed(0)
    model = build_model(small_config(method))
    fit(model, batch, 150)
    out = model(batch, 10**6)
    target = batch["target_rgb"]
    mean_colour = float(((target - target.mean((0, 1, 2))) ** 2).mean())
    assert float(out["rgb"]) < 0.5 * 2 * mean_colour, (float(out["rgb"]), mean_colour)
    if method == "snerl":
        assert float(out["ce"]) / 2 < 0.65


@pytest.mark.parametrize("method", ["nerf-rl", "snerl"])
def test_nerf_encoders_read_rgb_only_and_only_colour_depends_on_the_view(method, batch):
    """As in their papers: z does not read the depth (QGFS's Omega does), and the field's
    density and semantic outputs depend on the point and z, its colour also on the viewing
    direction."""
    from qsgf.model.encoder import MultiViewEncoder

    torch.manual_seed(0)
    cfg = small_config(method)
    model = build_model(cfg)
    other = batch["depth"] * 1.5 + 0.1
    views = (batch["rgb"], batch["K"], batch["cam2world"])
    z = encode(model, batch)
    torch.testing.assert_close(encode(model, {**batch, "depth": other}), z)
    rgbd = MultiViewEncoder(cfg.model.encoder)
    assert not torch.allclose(rgbd(views[0], batch["depth"], *views[1:]), rgbd(views[0], other, *views[1:]))
    x = torch.rand(5, 3)
    zs = z[:1].expand(5, -1)
    d1 = torch.nn.functional.normalize(torch.randn(5, 3), dim=-1)
    sigma1, values1 = model.fine(x, d1, zs)
    sigma2, values2 = model.fine(x, -d1, zs)
    torch.testing.assert_close(sigma1, sigma2)
    assert (values1[:, :3] - values2[:, :3]).abs().max() > 1e-4
    torch.testing.assert_close(values1[:, 3:], values2[:, 3:])


@pytest.fixture(scope="module")
def two_object_batch(tmp_path_factory):
    """The tabletop with its segmentation naming the table top (1) and the blocks on it (2)."""
    dataset, semantics = write_tabletop_dataset(tmp_path_factory.mktemp("two") / "tabletop.h5", episodes=2, two_objects=True)
    samples = PretrainSamples(dataset, [0, 1], inputs=2, semantics=semantics, workspace=WORKSPACE)
    return dataset, collate([samples[i] for i in range(4)])


def two_object_model(dataset):
    from qsgf.pretraining.config import resolve

    cfg = small_config("nerf-rl")
    cfg.nerf.object_latent, cfg.nerf.slots, cfg.nerf.slot_of_id = 12, (), ()
    cfg.data.dataset = str(dataset)
    cfg = resolve(cfg).config
    return build_model(cfg), cfg


def test_composition_of_two_objects_is_the_hand_computed_sum():
    """sigma = sigma_1 + sigma_2, colour = (sigma_1 c_1 + sigma_2 c_2) / sigma: densities 2
    and 0.5 of red and green give 2.5 and (0.8, 0.2, 0); no density anywhere gives the mean."""
    sigmas = torch.tensor([[2.0, 0.0], [0.5, 0.0]])
    values = torch.tensor([[[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]]])
    sigma, colour = compose(sigmas, values)
    torch.testing.assert_close(sigma, torch.tensor([2.5, 0.0]))
    torch.testing.assert_close(colour, torch.tensor([[0.8, 0.2, 0.0], [0.5, 0.5, 0.0]]))


def test_nerf_rl_has_a_latent_per_object_and_composes_their_fields(two_object_batch):
    """The slots come from the dataset's segmentation; z is one latent per object; each
    object's latent reads only that object's pixels; the field at a point is the composition
    of the field under each object's latent."""
    dataset, batch = two_object_batch
    torch.manual_seed(0)
    model, cfg = two_object_model(dataset)
    assert cfg.nerf.slots == ("blocks", "table") and cfg.nerf.slot_of_id == (0, 2, 1)
    z = encode(model, batch)
    assert z.shape == (4, 2 * 12)
    blocks = batch["segmentation"] == 2
    assert blocks.any() and (batch["segmentation"] == 1).any()
    recoloured = {**batch, "rgb": torch.where(blocks[..., None], 1 - batch["rgb"], batch["rgb"])}
    z2 = encode(model, recoloured)
    assert (z2[:, :12] - z[:, :12]).abs().max() > 1e-4  # the blocks' latent sees the change
    torch.testing.assert_close(z2[:, 12:], z[:, 12:])  # the table's does not
    x, view = torch.rand(3, 5, 3), torch.nn.functional.normalize(torch.randn(3, 5, 3), dim=-1)
    sigma, values = model.field(model.fine, x, view, z[:3])
    s1, v1 = model.fine(x, view, z[:3, None, :12].expand(-1, 5, -1))
    s2, v2 = model.fine(x, view, z[:3, None, 12:].expand(-1, 5, -1))
    torch.testing.assert_close(sigma, s1 + s2)
    torch.testing.assert_close(values, (s1[..., None] * v1 + s2[..., None] * v2) / (s1 + s2)[..., None])


def test_nerf_rl_with_two_objects_overfits_one_batch(two_object_batch):
    """As the one-object test: 150 steps, the coarse + fine RGB error below 0.5 of predicting
    the batch's mean colour (measured: 0.32)."""
    dataset, batch = two_object_batch
    torch.manual_seed(0)
    model, _ = two_object_model(dataset)
    fit(model, batch, 150)
    out = model(batch, 10**6)
    target = batch["target_rgb"]
    mean_colour = float(((target - target.mean((0, 1, 2))) ** 2).mean())
    assert float(out["rgb"]) < 0.5 * 2 * mean_colour, (float(out["rgb"]), mean_colour)


def test_nerf_rl_refuses_views_without_segmentation_and_another_scenes_ids(two_object_batch):
    dataset, batch = two_object_batch
    model, _ = two_object_model(dataset)
    with pytest.raises(ValueError, match="segmentation: NeRF-RL's object encoder needs"):
        model.encoder(batch["rgb"], batch["depth"], batch["K"], batch["cam2world"])
    table = {0: ("background", "background"), 1: ("table", "table"), 2: ("blocks", "blocks")}
    model.encoder.check_segmentation_table(table, "env")
    with pytest.raises(ValueError, match=r"env: its segmentation ids name other objects .*\(ids \[1, 2\] differ"):
        model.encoder.check_segmentation_table({0: table[0], 1: table[2], 2: table[1]}, "env")


def test_efficientnet_teacher_is_the_networks_own_stride_16_features():
    """The teacher's map is what EfficientNet-Lite0's own forward computes at its last
    stride-16 block (read by a hook), resized to the view and normalised per pixel."""
    from qsgf.baselines.teachers import EfficientNetTeacher
    from qsgf.semantics.efficientnet import load_efficientnet_lite0

    net = load_efficientnet_lite0()
    teacher = EfficientNetTeacher(net)
    rgb = torch.rand(2, 224, 224, 3, generator=torch.Generator().manual_seed(0))
    seen = {}
    net._blocks[10].register_forward_hook(lambda m, i, o: seen.update(map=o))
    with torch.no_grad():
        net.extract_features((rgb.permute(0, 3, 1, 2) * 255 - 127) / 128)
    assert seen["map"].shape == (2, 112, 14, 14)
    expected = (
        torch.nn.functional.normalize(
            torch.nn.functional.interpolate(seen["map"], size=(224, 224), mode="bilinear", align_corners=False), dim=1
        ).permute(0, 2, 3, 1)
        * 112**0.5
    )
    torch.testing.assert_close(teacher(rgb), expected, rtol=1e-4, atol=1e-5)


def test_snerl_feature_field_learns_the_teachers_features_of_one_view(batch):
    """300 steps on one sample, the feature term weighted 1 (SNeRL's 0.04 is for its millions
    of steps): the rendered features' error, coarse and fine renders together, falls below 0.75
    of predicting the teacher's mean feature (measured 0.66; 0.88 after 100 steps). Teacher
    features of other views are not multi-view consistent, so a batch of views fits slower."""
    torch.manual_seed(0)
    cfg = small_config("snerl")
    cfg.snerl.feature_weight = 1.0
    model = build_model(cfg)
    one = {k: v[:1] for k, v in batch.items()}
    teacher = model.teacher_features(one)
    assert teacher.shape == (1, *batch["target_rgb"].shape[1:3], 112)
    flat = teacher.reshape(-1, 112)
    mean_feature = float(((flat - flat.mean(0)) ** 2).mean())
    fit(model, one, 300)
    out = model(one, 10**6)
    assert float(out["feature"]) < 0.75 * 2 * mean_feature, (float(out["feature"]), mean_feature)
    assert not any("teacher" in k for k in model.state_dict())  # its weights ship with a package, not the checkpoint


def test_snerl_reads_teacher_features_from_a_file(tmp_path):
    """`snerl.teacher = "file"`: the samples carry the file's map of the target view, resized
    to its pixels; a file without an episode is refused with the argument named."""
    import h5py

    from qsgf.data.dataset import MultiViewDataset

    dataset, semantics = write_tabletop_dataset(tmp_path / "tabletop.h5", episodes=2)
    with MultiViewDataset(dataset) as ds:
        names = ds.episode_names
    maps = {n: torch.rand(2, 6, 8, 8, 5, generator=torch.Generator().manual_seed(i)).numpy() for i, n in enumerate(names)}
    path = tmp_path / "dino.h5"
    with h5py.File(path, "w") as f:
        for n, m in maps.items():
            f.create_dataset(f"episodes/{n}", data=m)
    samples = PretrainSamples(dataset, [0, 1], inputs=2, semantics=semantics, teacher_file=path)
    e, t, g = samples.index[3]
    target = samples.groups[g][-1]
    item = samples[3]
    expected = torch.nn.functional.interpolate(
        torch.from_numpy(maps[names[e]][t, target]).permute(2, 0, 1)[None], size=(32, 32), mode="bilinear", align_corners=False
    )[0].permute(1, 2, 0)
    torch.testing.assert_close(item["target_teacher"], expected)
    from qsgf.pretraining.config import resolve

    cfg = small_config("snerl")
    cfg.data.dataset, cfg.snerl.teacher, cfg.snerl.teacher_file, cfg.snerl.feature_dim = str(dataset), "file", str(path), 0
    assert resolve(cfg).config.snerl.feature_dim == 5  # the field's feature size is the file's
    with h5py.File(tmp_path / "partial.h5", "w") as f:
        f.create_dataset(f"episodes/{names[0]}", data=maps[names[0]])
    with pytest.raises(ValueError, match="snerl.teacher_file: .* has no features for episodes"):
        PretrainSamples(dataset, [0, 1], inputs=2, teacher_file=tmp_path / "partial.h5")
