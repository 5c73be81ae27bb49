"""QGFS pretraining: view grouping, samples, a full training step with all its outputs, an
overfit run, exact resume, DDP under torchrun, and config errors."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from qsgf import config as config_io
from qsgf.model.losses import gs_loss, psnr
from qsgf.model.objective import batch_views
from qsgf.pretraining import DataSection, PretrainConfig, TrainSection, build_model, load_model, scene_bounds
from qsgf.pretraining.render import render_novel_views
from qsgf.pretraining.samples import PretrainSamples, view_groups
from qsgf.pretraining.train import collate, pretrain
from synthetic_data import WORKSPACE, write_tabletop_dataset


@pytest.fixture(scope="module")
def tabletop(tmp_path_factory):
    return write_tabletop_dataset(tmp_path_factory.mktemp("data") / "tabletop.h5")


def small_config(dataset: Path, out: Path, **train) -> PretrainConfig:
    cfg = PretrainConfig(
        data=DataSection(dataset=str(dataset), holdout_episodes=1),
        train=TrainSection(
            out=str(out),
            batch_size=2,
            lr=1e-3,
            log_every=1,
            image_every=2,
            eval_every=2,
            checkpoint_every=2,
            eval_samples=2,
            **{"threads": 1, **train},
        ),
    )
    cfg.model.encoder.latent, cfg.model.encoder.channels = 16, 16
    cfg.model.decoder.frequencies, cfg.model.decoder.hidden, cfg.model.decoder.head_hidden = 3, 16, 8
    cfg.loss.warmup_iterations = 1
    return cfg


def test_view_groups_follow_the_paper():
    assert view_groups(12, 2) == [(0, 1, 2), (3, 4, 5), (6, 7, 8), (9, 10, 11)]
    assert view_groups(12, 3) == [(0, 1, 2, 3), (4, 5, 6, 7), (8, 9, 10, 11)]
    assert view_groups(12, 1)[:2] == [(0, 1), (2, 3)]
    assert view_groups(4, 1, input_views=(0,)) == [(0, 1), (0, 2), (0, 3)]
    # the gripper's camera, view 12 after a ring of 12: an input of every group, never a target
    assert view_groups(12, 2, wrist=True) == [(0, 1, 12, 2), (3, 4, 12, 5), (6, 7, 12, 8), (9, 10, 12, 11)]
    assert view_groups(3, 1, input_views=(0,), wrist=True) == [(0, 3, 1), (0, 3, 2)]
    with pytest.raises(ValueError, match="inputs"):
        view_groups(3, 3)
    with pytest.raises(ValueError, match="input_views"):
        view_groups(3, 1, input_views=(0, 5))


def test_samples_hold_inputs_target_and_mask_outside_the_workspace(tabletop):
    dataset, semantics = tabletop
    samples = PretrainSamples(dataset, [0, 1], inputs=2, semantics=semantics)
    assert len(samples) == 2 * 2 * 2  # episodes x observations x groups of (2 inputs + target) in 6 views
    item = samples[0]
    assert item["rgb"].shape == (2, 32, 32, 3) and item["target_rgb"].shape == (32, 32, 3)
    assert item["target_semantics"].shape == (32, 32, 3)
    # A box holding only the table's near half: the rest of the target goes to the background.
    half = PretrainSamples(dataset, [0], inputs=2, semantics=semantics, workspace=(-0.5, -0.5, -0.05, 0.0, 0.5, 0.4))[0]
    dropped = (half["target_rgb"] == 0).all(-1) & (item["target_rgb"] != 0).any(-1)
    assert 0.05 < float(dropped.float().mean()) < 0.95
    assert (half["target_semantics"][dropped] == 0).all()


def test_one_training_step_writes_model_curves_pictures_and_novel_views(tabletop, tmp_path):
    dataset, _ = tabletop
    r = pretrain(small_config(dataset, tmp_path / "run", max_steps=1), progress=False)
    assert r["steps"] == 1 and r["semantics"].endswith(".h5")
    assert {"eval/psnr", "eval/ssim", "train/total", "train/feat"} <= set(r)
    run = tmp_path / "run"
    for f in ("config.json", "model.pt", "metrics.csv", "checkpoints/last.pt", "images/step_0000001.png"):
        assert (run / f).exists(), f
    assert any((run / "tb").iterdir())
    # TensorBoard holds the pictures of the PNG (Images tab) and the settings beside the final metrics (HParams tab).
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run / "tb"), size_guidance={"images": 0}).Reload()
    assert events.Tags()["images"] == ["samples"] and "train/total" in events.Tags()["scalars"]
    from PIL import Image

    picture = events.Images("samples")[0]
    png = Image.open(run / "images" / "step_0000001.png")
    assert (picture.width, picture.height) == png.size and picture.step == 1
    from tensorboard.backend.event_processing.plugin_event_accumulator import EventAccumulator as PluginEvents
    from tensorboard.plugins.hparams.plugin_data_pb2 import HParamsPluginData

    hparams = PluginEvents(str(run / "tb" / "hparams"))
    hparams.Reload()
    start = HParamsPluginData.FromString(hparams.PluginTagToContent("hparams")["_hparams_/session_start_info"]).session_start_info
    assert start.hparams["train.lr"].number_value == pytest.approx(small_config(dataset, run).train.lr)
    assert start.hparams["method"].string_value == "qgfs" and "eval/psnr" in hparams.Tags()["tensors"]
    model, cfg = load_model(run / "model.pt")
    assert cfg.model.workspace == WORKSPACE
    pngs = render_novel_views(run / "model.pt", dataset, tmp_path / "render", episode=2, steps=(0, 1))
    assert [p.name for p in pngs] == ["episode002_step0000.png", "episode002_step0001.png"]
    with pytest.raises(ValueError, match="episode"):
        render_novel_views(run / "model.pt", dataset, tmp_path / "render", episode=7)


def _overfit(dataset, sample: dict, steps: int, lr: float = 3e-3) -> list[float]:
    torch.manual_seed(0)
    cfg = small_config(dataset, Path("unused"))
    cfg.model.workspace = WORKSPACE
    cfg.model.scene_center, cfg.model.scene_scale = scene_bounds(WORKSPACE)
    model = build_model(cfg).qgfs
    b = collate([sample])
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    history = []
    for _ in range(steps):
        _, out = model(batch_views(b), b["target_K"], b["target_cam2world"], 32, 32)
        loss = gs_loss(b["target_rgb"], out.features[..., :3])
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(psnr(out.features[..., :3].detach().clamp(0, 1), b["target_rgb"]))
    return history


def test_threads_0_keeps_the_share_the_process_was_given(tabletop, tmp_path):
    """`train.threads = 0` uses torch's thread count of the process (a worker's share under
    `qsgf experiment --set workers=N`, all cores for a command), for torch and the rasterizer
    alike: two pretrainings side by side each on one core of two, not two threads each."""
    import qsgf

    dataset, _ = tabletop
    before = torch.get_num_threads(), qsgf.get_num_threads()
    try:
        torch.set_num_threads(1)
        pretrain(small_config(dataset, tmp_path / "run", max_steps=1, threads=0), progress=False)
        assert (torch.get_num_threads(), qsgf.get_num_threads()) == (1, 1)
    finally:
        torch.set_num_threads(before[0])
        qsgf.set_num_threads(before[1])


def test_overfit_one_scene(tabletop):
    """On one state of the synthetic tabletop (inputs: views 0 and 2 of 6), PSNR rises above
    stated bounds. Measured here: rendering input view 0 itself, 20.3 dB at initialisation
    (opacity 0.5, scales 1 cm) -> 24.7 dB within 20 steps (the rest is the blur of eps2d and of
    overlapping Gaussians); the novel view 1 between them, 18.7 -> 20.9-22.5 dB in 200 steps
    (the rest is the part of the target neither input sees)."""
    dataset, _ = tabletop
    sample = PretrainSamples(dataset, [0], inputs=2, input_views=(0, 2), workspace=WORKSPACE)[0]
    own = dict(sample)
    for k in ("rgb", "depth", "K", "cam2world"):
        own["target_" + k] = sample[k][0]
    history = _overfit(dataset, own, 40)
    assert history[0] < 21.0 and history[-1] > 24.0, history[::5]
    history = _overfit(dataset, sample, 200)
    assert history[-1] > history[0] + 1.5 and history[-1] > 20.0, history[::20]


def test_resume_gives_the_same_next_steps_as_an_uninterrupted_run(tabletop, tmp_path):
    dataset, _ = tabletop
    straight = pretrain(small_config(dataset, tmp_path / "a", max_steps=4), progress=False)
    pretrain(small_config(dataset, tmp_path / "b", max_steps=2), progress=False)  # "killed" after step 2
    resumed = pretrain(small_config(dataset, tmp_path / "b", max_steps=4), progress=False)
    assert resumed["resumed_from"] == 2 and resumed["steps"] == straight["steps"] == 4
    a = torch.load(tmp_path / "a" / "model.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "b" / "model.pt", weights_only=True)["model"]
    for k in a:
        assert torch.equal(a[k], b[k]), k
    other = small_config(dataset, tmp_path / "b", max_steps=6)
    other.train.lr = 1e-4
    with pytest.raises(ValueError, match="another config"):
        pretrain(other, progress=False)


def test_ddp_under_torchrun_matches_one_process(tabletop, tmp_path):
    """2 processes x batch 1 average the same gradients as 1 process x batch 2 (RGB losses
    only: the L1 and SSIM means of a batch are the means of its samples' means)."""
    dataset, _ = tabletop
    single = small_config(dataset, tmp_path / "single", max_steps=2)
    single.loss.warmup_iterations = 100
    pretrain(single, progress=False)
    ddp = small_config(dataset, tmp_path / "ddp", max_steps=2)
    ddp.loss.warmup_iterations = 100
    ddp.train.batch_size = 1
    single_model = torch.load(tmp_path / "single" / "model.pt", weights_only=True)["model"]
    cfg_file = tmp_path / "ddp.toml"
    cfg_file.write_text(toml_of(config_io.to_dict(ddp)))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc_per_node",
            "2",
            "-m",
            "qsgf.cli",
            "pretrain",
            str(cfg_file),
            "--quiet",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    ddp_model = torch.load(tmp_path / "ddp" / "model.pt", weights_only=True)["model"]
    for k in single_model:
        torch.testing.assert_close(ddp_model[k], single_model[k], atol=2e-5, rtol=1e-4, msg=k)


def toml_of(d: dict, prefix: str = "") -> str:
    """A minimal TOML writer for the nested config dicts of these tests."""
    lines, tables = [], []
    for k, v in d.items():
        if isinstance(v, dict):
            tables.append((f"{prefix}{k}", v))
        elif v is None:
            continue
        elif isinstance(v, str):
            lines.append(f'{k} = "{v}"')
        elif isinstance(v, bool):
            lines.append(f"{k} = {str(v).lower()}")
        elif isinstance(v, (list, tuple)):
            lines.append(f"{k} = [{', '.join(repr(float(x)) if isinstance(x, float) else str(x) for x in v)}]")
        else:
            lines.append(f"{k} = {v!r}")
    text = "\n".join(lines) + "\n"
    for name, table in tables:
        text += f"\n[{name}]\n" + toml_of(table, f"{name}.")
    return text


def test_config_errors_name_the_key(tmp_path, tabletop):
    bad = tmp_path / "bad.toml"
    bad.write_text("[train]\nepochz = 3\n")
    with pytest.raises(config_io.ConfigError, match="epochz"):
        config_io.load(PretrainConfig, bad)
    with pytest.raises(ValueError, match="data.dataset"):
        pretrain(PretrainConfig(), progress=False)
    dataset, _ = tabletop
    too_big = small_config(dataset, tmp_path / "x", max_steps=1)
    too_big.train.batch_size = 100
    with pytest.raises(ValueError, match="batch_size"):
        pretrain(too_big, progress=False)
    cfg = config_io.load(PretrainConfig, Path(__file__).parent.parent / "configs" / "pretrain-paper.toml", {"train.epochs": 1})
    assert cfg.train.epochs == 1 and cfg.train.lr == 5e-5 and cfg.loss.warmup_iterations == 5000


def test_an_override_given_as_a_table_merges_into_the_files_table(tmp_path):
    """`--set pretrain.train.epochs=2` on an experiment reaches the pretraining config as
    {"train": {"epochs": 2}}: it sets that one key and keeps the file's other [train] keys
    (it once replaced the whole table, so lr, batch size and every interval fell back to the
    defaults without a word)."""
    from qsgf.experiments.grid import ExperimentConfig

    quickstart = Path(__file__).parent.parent / "configs" / "pretrain-quickstart.toml"
    file = config_io.load(PretrainConfig, quickstart)
    for overrides in ({"train": {"epochs": 2}}, {"train.epochs": 2}, {"train": {}, "train.epochs": 2}):
        cfg = config_io.load(PretrainConfig, quickstart, overrides)
        assert cfg.train.epochs == 2
        assert (cfg.train.lr, cfg.train.batch_size, cfg.train.eval_every) == (file.train.lr, file.train.batch_size, file.train.eval_every)
        assert (cfg.train.lr, cfg.train.batch_size) == (5e-4, 2) != (PretrainConfig().train.lr, PretrainConfig().train.batch_size)
    experiment = config_io.load(
        ExperimentConfig,
        Path(__file__).parent.parent / "configs" / "experiment-quickstart.toml",
        config_io.parse_overrides(["pretrain.train.epochs=2"]),
    )
    cfg = config_io.load(PretrainConfig, quickstart, experiment.pretrain)
    assert cfg.train.epochs == 2 and cfg.train.lr == 5e-4
    with pytest.raises(config_io.ConfigError, match="train.epochs is a value"):
        config_io.load(PretrainConfig, quickstart, {"train.epochs.x": 1})


def test_bf16_training_renders_and_scores_in_float32_close_to_fp32(tabletop, tmp_path):
    """`train.precision = "bf16"`: the networks run under autocast, the Gaussians reach the
    renderer and the losses are computed in float32, the loss is within bf16's rounding of
    the fp32 loss on the same batch and weights, and a run trains with float32 weights."""
    dataset, semantics = tabletop
    torch.manual_seed(0)
    cfg = small_config(dataset, Path("unused"))
    cfg.model.workspace = WORKSPACE
    cfg.model.scene_center, cfg.model.scene_scale = scene_bounds(WORKSPACE)
    model = build_model(cfg)
    samples = PretrainSamples(dataset, [0], inputs=2, semantics=semantics, workspace=WORKSPACE)
    batch = collate([samples[0], samples[1]])
    fp32 = model(batch, step=10)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        z = model.qgfs.encode(batch_views(batch))
        splats = model.qgfs.splats(batch_views(batch), z)
        bf16 = model(batch, step=10)
    assert z.dtype == torch.bfloat16
    assert all(t.dtype == torch.float32 for t in splats)
    assert bf16["total"].dtype == torch.float32
    a, b = float(fp32["total"].detach()), float(bf16["total"].detach())
    assert abs(b - a) < 0.03 * a and b != a  # bf16's rounding, and it did run in bf16
    r = pretrain(small_config(dataset, tmp_path / "run", max_steps=3, precision="bf16"), progress=False)
    assert r["steps"] == 3 and torch.isfinite(torch.tensor(r["train/total"]))
    trained, _ = load_model(tmp_path / "run" / "model.pt")
    assert all(p.dtype == torch.float32 for p in trained.parameters())


def test_bf16_on_a_cpu_without_bfloat16_units_warns(tabletop, tmp_path, monkeypatch, recwarn):
    """torch emulates bfloat16 autocast on CPUs without AMX or AVX-512 BF16, slower than fp32:
    a run that asks for it there is told so, one where the units exist is not."""
    from qsgf.devices import cpu_bf16_units
    from qsgf.pretraining import train as train_module

    assert cpu_bf16_units("processor\t: 0\nflags\t\t: fpu sse avx2 avx512f\n") == []
    assert cpu_bf16_units("processor\t: 0\nflags\t\t: fpu avx512_bf16 amx_tile amx_bf16\n") == ["amx_bf16", "avx512_bf16"]
    dataset, _ = tabletop
    monkeypatch.setattr(train_module, "cpu_bf16_units", lambda: [])
    with pytest.warns(UserWarning, match="train.precision = bf16 on a CPU without bfloat16 units"):
        pretrain(small_config(dataset, tmp_path / "none", max_steps=1, precision="bf16"), progress=False)
    recwarn.clear()
    monkeypatch.setattr(train_module, "cpu_bf16_units", lambda: ["amx_bf16"])
    pretrain(small_config(dataset, tmp_path / "amx", max_steps=1, precision="bf16"), progress=False)
    assert not [w for w in recwarn if "bfloat16 units" in str(w.message)]


def test_a_checkpoint_loads_and_resumes_when_another_method_settings_change(tabletop, tmp_path):
    """A QGFS model.pt whose stored config holds a baseline section of an older qsgf (a key
    that no longer exists) still loads, and its run still resumes: only the method's own
    sections are read."""
    dataset, _ = tabletop
    pretrain(small_config(dataset, tmp_path / "run", max_steps=2), progress=False)
    for name in ("model.pt", "checkpoints/last.pt"):
        path = tmp_path / "run" / name
        state = torch.load(path, weights_only=True)
        state["config"]["cnn_ae"] = {"channels": 32, "depth_weight": 1.0}  # CNN-AE's settings before the spatial autoencoder
        del state["config"]["loss"]["distractors"]  # a setting added since
        torch.save(state, path)
    model, cfg = load_model(tmp_path / "run" / "model.pt")
    assert cfg.method == "qgfs" and not cfg.loss.distractors
    resumed = pretrain(small_config(dataset, tmp_path / "run", max_steps=3), progress=False)
    assert resumed["resumed_from"] == 2 and resumed["steps"] == 3
