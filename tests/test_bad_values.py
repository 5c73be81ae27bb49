"""Values that used to run, or fail late, and now get one line naming the key, argument or file
before anything is written (docs/RELIABILITY.md): sizes and rates without an upper bound, tuples
of the wrong length, boxes and scene scales that put every point outside the model, values that
`resolve` would silently replace, non-finite training data, out-of-range encoder inputs or
policy observations, flags and settings nothing reads, views of another size than a model
learnt from, a probe's pretraining dataset collected again, `--overwrite` over a file of
another kind, an unwritable output folder, and damaged or non-finite model files."""

import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from qsgf import config as config_io
from qsgf.cli import main
from synthetic_data import tiny_pretraining_runs, write_tabletop_dataset

ROOT = Path(__file__).resolve().parents[1]
PRETRAIN = str(ROOT / "configs" / "pretrain-quickstart.toml")
RL = str(ROOT / "configs" / "rl-quickstart.toml")


def refused(argv: list[str], message: str, capsys) -> str:
    """Runs the CLI and asserts exit 2 with one line on stderr matching `message`."""
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert re.match(message, err) and "\n" not in err and "Traceback" not in err, err
    return err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["pretrain", PRETRAIN, "--set", "model.decoder.hidden=1099511627776"], r"qsgf pretrain: model.decoder.hidden must be <= 4096"),
        (["pretrain", PRETRAIN, "--set", "model.encoder.latent=1099511627776"], r"qsgf pretrain: model.encoder.latent must be <= 8192"),
        (["pretrain", PRETRAIN, "--set", "model.encoder.channels=1099511627776"], r"qsgf pretrain: model.encoder.channels must be <= 4096"),
        (
            ["pretrain", PRETRAIN, "--set", "model.decoder.frequencies=1099511627776"],
            r"qsgf pretrain: model.decoder.frequencies must be <= 20",
        ),
        (["pretrain", PRETRAIN, "--set", "loss.beta1=1e300"], r"qsgf pretrain: loss.beta1 must be <= 1000, got 1e\+300"),
        (["pretrain", PRETRAIN, "--set", "loss.distractor_weight=1e300"], r"qsgf pretrain: loss.distractor_weight must be <= 1000"),
        (["pretrain", PRETRAIN, "--set", "train.seed=9223372036854775807"], r"qsgf pretrain: train.seed must be <= 4294967295"),
        (["pretrain", PRETRAIN, "--set", "curl.momentum=5.0"], r"qsgf pretrain: curl.momentum must be <= 1, got 5.0"),
        (["pretrain", PRETRAIN, "--set", "curl.shift=-3"], r"qsgf pretrain: curl.shift must be >= 0, got -3"),
        (["pretrain", PRETRAIN, "--set", "nerf.coarse=0"], r"qsgf pretrain: nerf.coarse must be >= 2, got 0"),
        (["pretrain", PRETRAIN, "--set", "nerf.width=-1"], r"qsgf pretrain: nerf.width must be >= 2, got -1"),
        (["pretrain", PRETRAIN, "--set", "cnn_ae.target_size=1099511627776"], r"qsgf pretrain: cnn_ae.target_size must be <= 2048"),
        (["pretrain", PRETRAIN, "--set", "model.scene_center=[0.0,0.0]"], r"qsgf pretrain: model.scene_center must hold 3 values, got 2"),
        (["pretrain", PRETRAIN, "--set", "model.scene_scale=-2.0"], r"qsgf pretrain: model.scene_scale must be >= 0, got -2.0"),
        (["pretrain", PRETRAIN, "--set", "model.background=[5.0,5.0,5.0]"], r"qsgf pretrain: model.background\[0\] must be <= 1, got 5.0"),
        (
            ["pretrain", PRETRAIN, "--set", "data.workspace=[-1e308,-1e308,-1e308,1e308,1e308,1e308]"],
            r"qsgf pretrain: data.workspace\[0\] must be >= -10000, got -1e\+308",
        ),
        (["train-rl", RL, "--set", "bcq.lr=1e300"], r"qsgf train-rl: bcq.lr must be <= 1, got 1e\+300"),
        (["train-rl", RL, "--set", "bcq.kl_weight=1e300"], r"qsgf train-rl: bcq.kl_weight must be <= 1000"),
        (["train-rl", RL, "--set", "bcq.phi=1e300"], r"qsgf train-rl: bcq.phi must be <= 1"),
        (["train-rl", RL, "--set", "bcq.hidden=[1099511627776]"], r"qsgf train-rl: bcq.hidden\[0\] must be <= 8192"),
        (["train-rl", RL, "--set", "bcq.samples=1099511627776"], r"qsgf train-rl: bcq.samples must be <= 1000"),
        (["train-rl", RL, "--set", "bcq.rollout_samples=1099511627776"], r"qsgf train-rl: bcq.rollout_samples must be <= 10000"),
        (["train-rl", RL, "--set", "iql.hidden=[1099511627776]"], r"qsgf train-rl: iql.hidden\[0\] must be <= 8192"),
        (["train-rl", RL, "--set", "iql.lr=2.0"], r"qsgf train-rl: iql.lr must be <= 1, got 2.0"),
        (["train-rl", RL, "--set", "dapg.num_envs=100000"], r"qsgf train-rl: dapg.num_envs must be <= 4096"),
        (["train-rl", RL, "--set", "dapg.init_log_std=1e300"], r"qsgf train-rl: dapg.init_log_std must be <= 2"),
        (["train-rl", RL, "--set", "encoder.lr=1e300"], r"qsgf train-rl: encoder.lr must be <= 1, got 1e\+300"),
        (["train-rl", RL, "--set", "encoder.curl.momentum=5.0"], r"qsgf train-rl: encoder.curl.momentum must be <= 1"),
        (["train-rl", RL, "--set", "eval.best_episodes=1000000000"], r"qsgf train-rl: eval.best_episodes must be <= 100000"),
        (["train-rl", RL, "--set", "bcq.steps=9223372036854775807"], r"qsgf train-rl: bcq.steps must be <= 1000000000"),
        (["train-rl", RL, "--set", "iql.steps=9223372036854775807"], r"qsgf train-rl: iql.steps must be <= 1000000000"),
        (["pretrain", PRETRAIN, "--set", "train.max_steps=4611686018427387904"], r"qsgf pretrain: train.max_steps must be <= 1000000000"),
        (["pretrain", PRETRAIN, "--set", "train.batch_size=1099511627776"], r"qsgf pretrain: train.batch_size must be <= 65536"),
    ],
)
def test_a_value_past_its_bound_is_refused_naming_the_key_and_the_bound(tmp_path, capsys, argv, message):
    key = "train.out" if argv[0] == "pretrain" else "out"
    refused([*argv, "--set", f"{key}={tmp_path / 'out'}"], message, capsys)
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize(
    "setting, message",
    [
        ("collect.views=100000", r"qsgf experiment: collect.views must be <= 64, got 100000"),
        ("collect.demo_replays=1000000000", r"qsgf experiment: collect.demo_replays must be <= 1000"),
        ("collect.noise=1e300", r"qsgf experiment: collect.noise must be <= 10, got 1e\+300"),
        ("semantics.epochs=1000000000", r"qsgf experiment: semantics.epochs must be <= 100000, got 1000000000"),
        ("semantics.sam_points_per_side=1000000", r"qsgf experiment: semantics.sam_points_per_side must be <= 256, got 1000000"),
        ('semantics.clip_model="ViT-Z-99"', r"qsgf experiment: semantics.clip_model must be one of \['ViT-B-32', .* got 'ViT-Z-99'"),
        ('semantics.sam_model="vit_z"', r"qsgf experiment: semantics.sam_model must be one of \['vit_b', .* got 'vit_z'"),
    ],
)
def test_an_experiments_collection_and_semantics_are_bounded_as_their_commands_are(tmp_path, capsys, setting, message):
    config = str(ROOT / "configs" / "experiment-lowdim.toml")
    refused(["experiment", config, "--set", f"out={tmp_path / 'results'}", "--set", 'ledger=""', "--set", setting], message, capsys)
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize(
    "argv, message",
    [
        (
            ["collect", "--views", "0", "--episodes", "1", "--steps", "2", "--control-mode", "pd_joint_vel", "--out", "OUT/o.h5"],
            r"qsgf collect: --control-mode: read by ManiSkill demonstration replays only \(--policy demo\); this run's policy is 'random'",
        ),
        (
            ["collect", "--views", "0", "--episodes", "1", "--steps", "2", "--mesh-detail", "0.5", "--out", "OUT/o.h5"],
            r"qsgf collect: --mesh-detail: read when there are cameras; --views 0 renders none$",
        ),
        (
            ["eval", "OUT/rl/seed_0", "--video-episodes", "3"],
            r"qsgf eval: --video-episodes: sets the episodes in the --video GIF.*give --video",
        ),
    ],
)
def test_a_flag_the_run_would_not_read_is_refused_naming_it(tmp_path, capsys, argv, message):
    refused([a.replace("OUT", str(tmp_path)) for a in argv], message, capsys)
    assert not any(tmp_path.iterdir())


def test_a_policy_refuses_observations_of_another_width_or_not_finite():
    from qsgf.rl.policy import TrainedPolicy

    class Agent:
        def act(self, obs):
            raise AssertionError("the agent was given a bad observation")

    policy = TrainedPolicy(Agent(), config=None, encoder=None, obs_dim=19)
    with pytest.raises(ValueError, match=r"^obs: the policy acts on \(N, 19\) observations, got shape \(1, 3\)$"):
        policy.act(np.zeros((1, 3), np.float32))
    with pytest.raises(ValueError, match=r"^obs: the policy acts on \(N, 19\) observations, got shape \(19,\)$"):
        policy.act(np.zeros(19, np.float32))
    bad = np.zeros((2, 19), np.float32)
    bad[1, 4] = np.nan
    with pytest.raises(ValueError, match=r"^obs: observation 1 has a NaN or infinite value at index 4 \(of 1 such values\)$"):
        policy.act(bad)


def test_a_fixed_length_tuple_field_takes_exactly_its_length():
    @dataclass
    class Point:
        xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
        many: tuple[float, ...] = ()

    assert config_io.from_dict(Point, {"xyz": [1, 2, 3], "many": [1]}).xyz == (1.0, 2.0, 3.0)
    for wrong in ([1, 2], [1, 2, 3, 4]):
        with pytest.raises(config_io.ConfigError, match=rf"xyz must hold 3 values, got {len(wrong)}"):
            config_io.from_dict(Point, {"xyz": wrong})


@pytest.fixture(scope="module")
def tabletop(tmp_path_factory):
    dataset, _ = write_tabletop_dataset(tmp_path_factory.mktemp("data") / "tabletop.h5")
    return dataset


def pretrain_argv(dataset: Path, out: Path, *settings: str) -> list[str]:
    """`qsgf pretrain` of the quickstart config on `dataset` into `out`, with `settings` (--set values)."""
    argv = ["pretrain", PRETRAIN, "--quiet", "--set", f"data.dataset={dataset}", "--set", 'data.semantics=""', "--set", f"train.out={out}"]
    for s in settings:
        argv += ["--set", s]
    return argv


@pytest.mark.parametrize(
    "settings, message",
    [
        (["model.workspace=[1.0,1.0,1.0,0.0,0.0,0.0]"], r"qsgf pretrain: model.workspace must be \[xmin, .*\] metres with min < max"),
        (["model.workspace=[1.0,2.0]"], r"qsgf pretrain: model.workspace must be \[xmin, .*got \[1.0, 2.0\]"),
        (["data.workspace=[0.0,0.0,0.0,1e-300,1.0,1.0]"], r"qsgf pretrain: data.workspace must be .* min < max \(by at least 0.001\)"),
        (["model.scene_scale=1e-300"], r"qsgf pretrain: model.scene_scale is given without model.scene_center: give both, or neither"),
        (["model.scene_center=[0.0,0.0,1.0]"], r"qsgf pretrain: model.scene_center is given without model.scene_scale"),
        (["model.scene_center=[0.0,0.0,1.0]", "model.scene_scale=1e-300"], r"qsgf pretrain: model.scene_scale must be >= 0.0005 metres"),
        (
            ["model.encoder.views=5"],
            r"qsgf pretrain: model.encoder.views is set from the data section .* give 2 views\): leave it out, got 5",
        ),
        (["model.background=[0.5]"], r"qsgf pretrain: model.background must hold 6 values \(RGB, then the 3 of the semantic code"),
    ],
)
def test_pretraining_refuses_a_box_or_scene_it_would_learn_nothing_in_or_replace(tabletop, tmp_path, capsys, settings, message):
    refused(pretrain_argv(tabletop, tmp_path / "out", *settings), message, capsys)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("array, index", [("depth", (1, 0, 2, 3)), ("K", (1, 0, 0, 0)), ("cam2world", (0, 1, 0, 3))])
def test_pretraining_refuses_non_finite_cameras_before_writing(tabletop, tmp_path, capsys, array, index):
    dataset = shutil.copy(tabletop, tmp_path / "bad.h5")
    with h5py.File(dataset, "a") as f:
        data = f["episodes/ep_000001"][array]
        values = data[()]
        values[index] = np.nan
        data[...] = values
    err = refused(pretrain_argv(dataset, tmp_path / "out"), rf"qsgf pretrain: dataset: .*bad.h5 episode 1 step {index[0]} has NaN", capsys)
    assert err.endswith(f"in {array}")
    assert not (tmp_path / "out").exists()


@pytest.fixture(scope="module")
def encoder(tabletop, tmp_path_factory):
    import qsgf

    model = tiny_pretraining_runs(tmp_path_factory.mktemp("runs"), tabletop, methods=("qgfs",))["qgfs"]
    return model, qsgf.load_encoder(model, device="cpu")


def one_step(dataset: Path, encoder) -> dict[str, np.ndarray]:
    """Step 0 of episode 0 at the encoder's input cameras."""
    with h5py.File(dataset, "r") as f:
        ep = f["episodes/ep_000000"]
        return {k: ep[k][0][encoder.input_views] for k in ("rgb", "depth", "K", "cam2world")}


def test_the_encoder_refuses_float_rgb_outside_0_1_and_negative_depth(tabletop, encoder):
    _, enc = encoder
    step = one_step(tabletop, enc)
    z = enc.encode(**step)
    assert torch.equal(enc.encode(**{**step, "rgb": step["rgb"] / 255.0}), z)  # float rgb in [0, 1] is the same input
    no_surface = step["depth"].copy()
    no_surface[:, :4] = 0.0  # 0: no surface, as the dataset stores it
    assert torch.isfinite(enc.encode(**{**step, "depth": no_surface})).all()
    with pytest.raises(ValueError, match=r"^rgb: float64 values must lie in \[0, 1\] \(uint8 arrays are read as 0-255\), got 0\.\.[0-9]+$"):
        enc.encode(**{**step, "rgb": step["rgb"].astype(np.float64) * 1000})
    with pytest.raises(ValueError, match=r"^depth: metres along the optical axis, 0 where there is no surface; got values down to -"):
        enc.encode(**{**step, "depth": -step["depth"]})


def test_the_encoder_refuses_a_focal_length_not_above_0_and_a_cam2world_that_is_no_rigid_pose(tabletop, encoder):
    _, enc = encoder
    step = one_step(tabletop, enc)
    K = step["K"].copy()
    K[0, 0, 0] = 0.0
    with pytest.raises(ValueError, match=r"^K: fx and fy must be > 0 \(pixels\), got values down to 0$"):
        enc.encode(**{**step, "K": K})
    scaled = step["cam2world"].copy()
    scaled[:, :3, :3] *= 1000
    with pytest.raises(ValueError, match=r"^cam2world: its rotation is not orthonormal .*; give a rigid camera pose$"):
        enc.encode(**{**step, "cam2world": scaled})


def test_a_damaged_or_non_finite_model_file_is_refused_naming_it(tabletop, encoder, tmp_path, capsys):
    from qsgf.atomic import PRETRAINED_MODEL, atomic_save, load_checkpoint
    from qsgf.pretraining.checkpoint import load_model

    model, _ = encoder
    damaged = bytearray(Path(model).read_bytes())
    middle = len(damaged) // 2
    damaged[middle : middle + 4000] = bytes(b ^ 0x5A for b in damaged[middle : middle + 4000])
    (tmp_path / "flipped.pt").write_bytes(bytes(damaged))
    refused(
        ["render", str(tmp_path / "flipped.pt"), str(tabletop), "--out", str(tmp_path / "renders")],
        r"qsgf render: model: .*flipped.pt is damaged: its .* fails the CRC-32 check the archive records",
        capsys,
    )
    assert not (tmp_path / "renders").exists()

    state = load_checkpoint(model, "model", (PRETRAINED_MODEL,))
    name = next(k for k, v in state["model"].items() if v.is_floating_point())
    state["model"][name][0] = float("inf")
    atomic_save(state, tmp_path / "inf.pt", PRETRAINED_MODEL)
    with pytest.raises(ValueError, match=rf"^model: .*inf.pt holds NaN or infinite weights \({re.escape(name)}\): qsgf never saves"):
        load_model(tmp_path / "inf.pt", "cpu")


def test_render_refuses_views_of_another_size_and_every_step_up_front(tabletop, encoder, tmp_path, capsys):
    model, _ = encoder
    small, _ = write_tabletop_dataset(tmp_path / "small.h5", episodes=1, size=16)
    renders = tmp_path / "renders"
    refused(
        ["render", str(model), str(small), "--out", str(renders)],
        r"qsgf render: dataset: .*small.h5 holds 16x16 views, the model .*model.pt learnt from 32x32 views$",
        capsys,
    )
    assert not renders.exists()
    # A step beyond the episode after a valid one: refused before the valid one's PNG is drawn.
    refused(
        ["render", str(model), str(tabletop), "--steps", "0,99999", "--out", str(renders)],
        r"qsgf render: steps: episode 0 has observations 0..1, got 99999$",
        capsys,
    )
    assert not renders.exists()


@pytest.mark.parametrize(
    "flag, value, reader",
    [
        ("--sam-points-per-side", "8", "SAM masks only"),
        ("--sam-model", "vit_l", "SAM masks only"),
        ("--clip-model", "ViT-B-16", "the clip embedder only"),
    ],
)
def test_semantics_refuses_a_model_flag_its_masks_or_embedder_would_not_read(tabletop, tmp_path, capsys, flag, value, reader):
    maps = tmp_path / "m.h5"
    refused(
        ["semantics", str(tabletop), "--epochs", "1", flag, value, "--out", str(maps)], rf"qsgf semantics: {flag}: read by {reader}", capsys
    )
    assert not any(tmp_path.iterdir())


def test_semantics_overwrite_replaces_maps_only(encoder, tabletop, tmp_path, capsys):
    model = Path(shutil.copy(encoder[0], tmp_path / "model.pt"))
    before = model.read_bytes()
    refused(
        ["semantics", str(tabletop), "--epochs", "1", "--out", str(model), "--overwrite", "--quiet"],
        r"qsgf semantics: out: .*model.pt exists and is not a maps file of `qsgf semantics` \(it is a pretrained model\); "
        r"--overwrite replaces maps only",
        capsys,
    )
    assert model.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["model.pt"]  # no autoencoder, no preview


def tiny_run_holding_out(dataset: Path, out: Path) -> Path:
    """model.pt of a two-step QGFS run on `dataset` holding out its last episode (z swapped there)."""
    from qsgf.pretraining import DataSection, PretrainConfig, TrainSection
    from qsgf.pretraining.train import pretrain

    cfg = PretrainConfig(
        data=DataSection(dataset=str(dataset), holdout_episodes=1),
        train=TrainSection(out=str(out), batch_size=2, max_steps=2, lr=1e-3, threads=1, eval_samples=2),
    )
    cfg.model.encoder.latent, cfg.model.encoder.channels = 16, 16
    cfg.model.decoder.frequencies, cfg.model.decoder.hidden, cfg.model.decoder.head_hidden = 3, 16, 8
    pretrain(cfg, progress=False)
    return out / "model.pt"


def test_probe_refuses_the_runs_own_pretraining_dataset_collected_again(tmp_path, capsys):
    import json

    dataset, maps = write_tabletop_dataset(tmp_path / "pre.h5")
    model = tiny_run_holding_out(dataset, tmp_path / "run")
    dataset.unlink()
    maps.unlink()
    write_tabletop_dataset(dataset, two_objects=True)  # collected again at its path, its maps made again
    before = sorted(p.name for p in tmp_path.rglob("*"))
    result = tmp_path / "p.json"
    refused(
        ["probe", str(model), str(dataset), "--holdout", "0.34", "--out", str(result)],
        r"qsgf probe: data.dataset: .*pre.h5, the pretraining dataset of .*model.pt, is not the one it learnt from .*"
        r"give --pretrain-data .*pre.h5 to z-swap on it anyway$",
        capsys,
    )
    assert sorted(p.name for p in tmp_path.rglob("*")) == before
    # Named by the user, the dataset is their choice: the section and the summary say it is not the one trained on.
    assert main(["probe", str(model), str(dataset), "--holdout", "0.34", "--pretrain-data", str(dataset), "--out", str(result)]) == 0
    assert json.loads(result.read_text())["zswap"]["trained_on"] is False
    assert "(on pre.h5, not the dataset the run learnt from)" in capsys.readouterr().out


def test_probe_refuses_a_pretrain_data_whose_maps_are_stale(tmp_path, capsys):
    """A z swap the user asks for on their dataset is refused in one line, not dropped with exit 0."""
    dataset, _ = write_tabletop_dataset(tmp_path / "pre.h5")
    model = tiny_run_holding_out(dataset, tmp_path / "run")
    other, maps = write_tabletop_dataset(tmp_path / "other.h5")
    stale = maps.read_bytes()
    other.unlink()
    maps.unlink()
    write_tabletop_dataset(other, two_objects=True)  # collected again after its maps were made
    maps.write_bytes(stale)
    before = sorted(p.name for p in tmp_path.rglob("*"))
    refused(
        ["probe", str(model), str(dataset), "--holdout", "0.34", "--pretrain-data", str(other), "--out", str(tmp_path / "p.json")],
        r"qsgf probe: --pretrain-data: .*other.semantics-.*h5 was made from another dataset",
        capsys,
    )
    assert sorted(p.name for p in tmp_path.rglob("*")) == before


robosuite = pytest.importorskip("robosuite")


@pytest.fixture(scope="module")
def lowdim_data(tmp_path_factory):
    """A random policy's 2 Lift episodes without cameras."""
    from qsgf.data.collect import CollectConfig, collect

    data = tmp_path_factory.mktemp("rl") / "lift.h5"
    collect(CollectConfig(env="robosuite:Lift", out=data, episodes=2, steps=3, views=0, policy="random", seed=1), progress=False)
    return data


def train_rl_argv(dataset: Path, out: Path, *settings: str) -> list[str]:
    """`qsgf train-rl` of a 2-step low-dim BCQ on `dataset` into `out`, with `settings` (--set values)."""
    argv = ["train-rl", RL, "--quiet"]
    for s in (f"dataset={dataset}", f"out={out}", 'encoder.method="lowdim"', 'encoder.checkpoint=""', "bcq.steps=2", *settings):
        argv += ["--set", s]
    return argv


@pytest.mark.parametrize("array", ["actions", "rewards", "proprio", "object"])
def test_train_rl_refuses_non_finite_data_naming_dataset_episode_and_array(lowdim_data, tmp_path, capsys, array):
    dataset = shutil.copy(lowdim_data, tmp_path / "bad.h5")
    with h5py.File(dataset, "a") as f:
        data = f["episodes/ep_000001"][array]
        values = data[()]
        values[2] = np.inf
        data[...] = values
    err = refused(train_rl_argv(dataset, tmp_path / "out"), r"qsgf train-rl: dataset: .*bad.h5 episode 1 step 2 has NaN", capsys)
    assert err.endswith(f"in {array}")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "settings, message",
    [
        (['env.control_mode="pd_joint_vel"'], r"qsgf train-rl: env.control_mode: robosuite tasks take no controller .* got 'pd_joint_vel'"),
        (
            ['encoder.checkpoint="model.pt"'],
            r'qsgf train-rl: encoder.checkpoint: encoder.method = "lowdim" learns from the privileged state and reads no checkpoint',
        ),
    ],
)
def test_train_rl_refuses_a_setting_its_task_or_encoder_would_not_read(lowdim_data, tmp_path, capsys, settings, message):
    refused(train_rl_argv(lowdim_data, tmp_path / "out", *settings), message, capsys)
    assert not any(tmp_path.iterdir())


def test_train_rl_itself_refuses_a_checkpoint_beside_the_privileged_state(lowdim_data, tmp_path):
    """Not only the command: `train_rl` of a config naming both (the experiment's lowdim cells
    clear the base config's checkpoint, tests/test_experiment.py)."""
    from qsgf.rl.config import RLConfig
    from qsgf.rl.runner import train_rl

    cfg = RLConfig(dataset=str(lowdim_data), out=str(tmp_path / "out"))
    cfg.encoder.method, cfg.encoder.checkpoint = "lowdim", "model.pt"
    with pytest.raises(ValueError, match=r'^encoder.checkpoint: encoder.method = "lowdim" learns from the privileged state'):
        train_rl(cfg, progress=False)
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize(
    "kind, name", [("pretrained model", "model.pt"), ("maps file of qsgf semantics", "lift.semantics-text-clip_mask_part.h5")]
)
def test_collect_overwrite_replaces_a_dataset_only(encoder, tabletop, tmp_path, capsys, kind, name):
    source = encoder[0] if kind == "pretrained model" else tabletop.with_name("tabletop.semantics-text-clip_mask_part.h5")
    other = Path(shutil.copy(source, tmp_path / name))
    before = other.read_bytes()
    refused(
        ["collect", "--views", "0", "--episodes", "1", "--steps", "2", "--out", str(other), "--overwrite", "--quiet"],
        rf"qsgf collect: out: .*{re.escape(name)} exists and is a {kind}, not a qsgf dataset; --overwrite replaces a dataset only",
        capsys,
    )
    assert other.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == [name]


def test_export_refuses_an_unwritable_folder_before_robosuite_is_imported(lowdim_data, tmp_path, capsys, monkeypatch):
    from qsgf.data import robomimic_export

    def imported(env_id):
        raise AssertionError("robosuite imported before the output folder was checked")

    monkeypatch.setattr(robomimic_export, "robosuite_env_kwargs", imported)
    (tmp_path / "afile").write_text("not a folder")
    refused(
        ["dataset", "export-robomimic", str(lowdim_data), str(tmp_path / "afile" / "rm.hdf5")],
        r"qsgf dataset export-robomimic: out: cannot write to .*afile: ",
        capsys,
    )
    assert [p.name for p in tmp_path.iterdir()] == ["afile"]


def test_probe_out_replaces_a_probe_result_only(encoder, tabletop, tmp_path, capsys):
    """An --out that is another run's file is refused before anything is computed, the file kept."""
    other = Path(shutil.copy(encoder[0], tmp_path / "checkpoint.pt"))
    notes = tmp_path / "notes.json"
    notes.write_text('{"mine": 1}')
    before = {p: p.read_bytes() for p in (other, notes)}
    refused(
        ["probe", str(encoder[0]), str(tabletop), "--out", str(other), "--device", "cpu"],
        r"qsgf probe: --out: .*checkpoint.pt exists and is a pretrained model, not a probe result; give another --out$",
        capsys,
    )
    refused(
        ["probe", str(encoder[0]), str(tabletop), "--out", str(notes), "--device", "cpu"],
        r"qsgf probe: --out: .*notes.json exists and is not a probe result qsgf wrote",
        capsys,
    )
    assert {p: p.read_bytes() for p in (other, notes)} == before and sorted(p.name for p in tmp_path.iterdir()) == [
        "checkpoint.pt",
        "notes.json",
    ]


def test_dataset_info_png_refuses_a_file_qsgf_did_not_write(tabletop, tmp_path, capsys):
    sheet = tmp_path / "sheet.png"
    sheet.write_text("my notes")
    refused(
        ["dataset", "info", str(tabletop), "--png", str(sheet)],
        r"qsgf dataset info: --png: .*sheet.png exists and was not written by qsgf",
        capsys,
    )
    assert sheet.read_text() == "my notes" and [p.name for p in tmp_path.iterdir()] == ["sheet.png"]


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--check", "--reproduce", "1", "--out", "R"], r"qsgf results: --check: writes nothing; --reproduce runs a line again: give one$"),
        (
            ["--out", "R"],
            r"qsgf results: --out: the folder of --reproduce's products, and this run reproduces no line; give --reproduce N$",
        ),
    ],
)
def test_results_refuses_flags_that_contradict_or_go_unread(tmp_path, capsys, monkeypatch, flags, message):
    monkeypatch.chdir(tmp_path)
    shutil.copy(ROOT / "docs" / "results" / "ledger.jsonl", "led.jsonl")
    Path("t.md").write_text("# t\n")
    refused(["results", "t.md", "--ledger", "led.jsonl", *flags], message, capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["led.jsonl", "t.md"] and Path("t.md").read_text() == "# t\n"


def experiment_config(tmp_path: Path) -> Path:
    """exp.toml: a one-cell low-dimensional Lift experiment "tiny" into tmp_path/results."""
    config = tmp_path / "exp.toml"
    config.write_text(f'name = "tiny"\nout = "{tmp_path / "results"}"\ntasks = ["robosuite:Lift"]\nmethods = ["lowdim"]\nledger = ""\n')
    return config


def test_experiment_refuses_a_results_folder_of_another_run(tmp_path, capsys):
    root = tmp_path / "results" / "tiny"
    root.mkdir(parents=True)
    (root / "config.json").write_text('{"data": {}, "model": {}, "train": {}}')
    refused(
        ["experiment", str(experiment_config(tmp_path))],
        r"qsgf experiment: out: .*tiny/config.json is a pretraining run's config, not a qsgf experiment's",
        capsys,
    )
    assert [p.name for p in root.iterdir()] == ["config.json"] and "train" in (root / "config.json").read_text()


def test_experiment_refuses_kept_data_collected_otherwise_before_writing(lowdim_data, tmp_path, capsys):
    root = tmp_path / "results" / "tiny"
    (root / "data").mkdir(parents=True)
    shutil.copy(lowdim_data, root / "data" / "robosuite-Lift-rl-lowdim.h5")
    refused(
        ["experiment", str(experiment_config(tmp_path))],
        r"qsgf experiment: .*robosuite-Lift-rl-lowdim.h5 was collected with episodes 2.*; this grid asks for ",
        capsys,
    )
    assert [p.name for p in root.iterdir()] == ["data"]


@pytest.mark.parametrize(
    "options, message",
    [
        ({"size": 32, "width": 48}, r"^size and width: give one \(size sets width and height\), got size=32, width=48$"),
        ({"size": 8, "views": 100000}, r"^views: an integer 0\.\.64, got 100000$"),
        ({"size": 8, "horizon": 10**12}, r"^horizon: an integer 0\.\.100000, got 1000000000000$"),
    ],
)
def test_gym_make_refuses_contradicting_sizes_and_unbounded_counts_before_the_simulator_starts(options, message, monkeypatch):
    import gymnasium as gym

    import qsgf.envs.gym_env as gym_env

    def started(*args, **kwargs):
        raise AssertionError("the simulator started before the arguments were checked")

    monkeypatch.setattr(gym_env, "make_env", started)
    with pytest.raises(ValueError, match=message):
        gym.make("qsgf/robosuite-Lift-v0", **options)


def test_latent_observation_refuses_a_ring_of_another_count(encoder):
    """Ring positions [0, 1] of a 3-camera ring are other cameras than those of the encoder's ring."""
    import gymnasium as gym

    from qsgf.representation import LatentObservation

    _, enc = encoder

    class Ring(gym.Env):
        observation_space = gym.spaces.Dict({"proprio": gym.spaces.Box(-1, 1, (3,))})
        action_space = gym.spaces.Box(-1, 1, (1,))
        ring_views, ring_positions = enc.ring_views + 1, list(enc.input_views)

    with pytest.raises(ValueError, match=rf"^env: a ring of {enc.ring_views + 1} views, the encoder's is {enc.ring_views} "):
        LatentObservation(Ring(), enc)


def test_a_shared_folder_refuses_weights_put_in_place_of_its_own(encoder, tmp_path, capsys):
    from safetensors.torch import load_file, save_file

    import qsgf

    assert main(["save-pretrained", str(encoder[0]), str(tmp_path / "sA")]) == 0
    weights = tmp_path / "sA" / "model.safetensors"
    save_file({k: v + 1 for k, v in load_file(str(weights)).items()}, str(weights), metadata={"format": "qsgf-pretrained-1"})
    with pytest.raises(ValueError, match=r"^model: .*sA/model.safetensors is not the file .*sA/config.json was written with"):
        qsgf.load_encoder(tmp_path / "sA", device="cpu")


@pytest.mark.parametrize(
    "edit, message",
    [
        ({"episodes": 7}, r"episodes 7, but 50 reset_seeds \(one per evaluation episode\)$"),
        ({"reset_seeds": list(range(50))}, r"reset_seeds: 0 is outside the evaluation range 2147483648\.\.4294967295 \(collection draws"),
    ],
)
def test_results_refuses_a_ledger_line_whose_reset_seeds_are_not_its_evaluations(tmp_path, capsys, monkeypatch, edit, message):
    import json

    monkeypatch.chdir(tmp_path)
    lines = (ROOT / "docs" / "results" / "ledger.jsonl").read_text().splitlines()
    lines[0] = json.dumps({**json.loads(lines[0]), **edit})
    Path("led.jsonl").write_text("\n".join(lines) + "\n")
    Path("t.md").write_text("# t\n<!-- ledger: rows=method columns=task -->\n<!-- /ledger -->\n")
    refused(["results", "t.md", "--ledger", "led.jsonl"], r"qsgf results: ledger led.jsonl, line 1: " + message, capsys)
    assert Path("t.md").read_text().startswith("# t\n<!-- ledger: rows=method columns=task -->\n<!-- /ledger -->")


def test_eval_refuses_a_checkpoint_of_an_agent_on_another_encoder(lowdim_data, tmp_path, capsys):
    from qsgf.atomic import RL_CHECKPOINT, atomic_save, load_checkpoint

    out = tmp_path / "out"
    assert main(train_rl_argv(lowdim_data, out, "eval.episodes=1", "env.horizon=3")) == 0
    checkpoint = out / "seed_0" / "checkpoint.pt"
    stored = load_checkpoint(checkpoint, "checkpoint")
    stored["state"]["encoder.omega.fc.bias"] = torch.zeros(16)  # as an agent on a pretrained encoder's z holds
    atomic_save(stored, checkpoint, RL_CHECKPOINT)
    before = sorted(p.name for p in out.rglob("*"))
    refused(
        ["eval", str(out / "seed_0"), "--episodes", "1"],
        r"qsgf eval: checkpoint: .*seed_0/checkpoint.pt is an agent on a pretrained encoder's z, not on this seed's encoder \(lowdim",
        capsys,
    )
    assert sorted(p.name for p in out.rglob("*")) == before


def test_eval_train_rl_and_demo_say_what_to_do_for_their_own_command(lowdim_data, tmp_path, capsys):
    """The advice fits the command refused: eval of a seed whose inputs changed says to evaluate
    it on its own files; --best without best.pt says to leave it out; train-rl into another
    command's run folder says so; demo --out over a file names the flag."""
    out = tmp_path / "out"
    assert main(train_rl_argv(lowdim_data, out, "eval.episodes=1", "env.horizon=3")) == 0
    record = out / "seed_0" / "inputs.json"
    inputs = record.read_text()
    record.write_text(inputs.replace('"dataset": "', '"dataset": "0'))
    refused(
        ["eval", str(out / "seed_0"), "--episodes", "1"],
        r"qsgf eval: .*seed_0 .*evaluate it with the dataset and encoder it learnt from",
        capsys,
    )
    record.write_text(inputs)
    (out / "seed_0" / "best.pt").unlink()
    refused(
        ["eval", str(out / "seed_0"), "--episodes", "1", "--best"], r"qsgf eval: .*seed_0 has no best.pt .*leave out best / --best", capsys
    )
    pre = tmp_path / "pre"
    pre.mkdir()
    (pre / "config.json").write_text('{"method": "qgfs", "data": {}, "train": {}}')
    refused(
        train_rl_argv(lowdim_data, pre),
        r"qsgf train-rl: out: .*pre holds another command's run \(its config.json is not a train-rl config\)",
        capsys,
    )
    assert sorted(p.name for p in pre.iterdir()) == ["config.json"]
    picture = tmp_path / "picture"
    picture.write_text("mine")
    refused(
        ["demo", "--out", str(picture), "--steps", "1", "--size", "16"], r"qsgf demo: --out: .*picture is a file; give a folder", capsys
    )
    assert picture.read_text() == "mine"


def test_a_dataset_of_another_ring_or_part_of_one_is_refused_where_a_ring_is_read(tabletop, encoder, tmp_path, capsys):
    """Cameras are matched by their ring's size, not only their names: the probe of a ring-6
    encoder on ring0, ring1 of a ring of 8, pretraining on part of a ring or with data.ring_views
    overridden, each one line and nothing written."""
    model, _ = encoder
    other = Path(shutil.copy(tabletop, tmp_path / "ring8.h5"))
    with h5py.File(other, "a") as f:
        f.attrs["ring_views"] = 8  # the same names, the positions of a ring of 8: other cameras
    refused(
        ["probe", str(model), str(other), "--out", str(tmp_path / "p.json")],
        r"qsgf probe: dataset: .*ring8.h5 holds cameras of a ring of 8, the encoder's ring has 6 \(collect with --views 6",
        capsys,
    )
    refused(
        pretrain_argv(other, tmp_path / "run"),
        r"qsgf pretrain: data.dataset: .*ring8.h5 holds cameras .* of a ring of 8, not the whole ring",
        capsys,
    )
    refused(
        pretrain_argv(tabletop, tmp_path / "run", "data.ring_views=3"),
        r"qsgf pretrain: data.ring_views: .* holds a ring of 6 cameras, got 3",
        capsys,
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ring8.h5"]


def test_outputs_are_never_written_over_a_link_and_a_pipe_is_no_dataset(tmp_path, capsys):
    import os

    from qsgf.atomic import atomic_path

    link = tmp_path / "x.h5"
    link.symlink_to(tmp_path / "elsewhere" / "missing.h5")
    argv = ["collect", "--env", "robosuite:Lift", "--views", "0", "--episodes", "1", "--steps", "2", "--out", str(link), "--quiet"]
    refused(argv, r"qsgf collect: out: .*x.h5 is a link; qsgf writes no dataset over or through a link", capsys)
    with pytest.raises(FileExistsError, match="is a link; qsgf writes no output over or through a link"):
        with atomic_path(link):
            pass
    assert link.is_symlink() and not (tmp_path / "elsewhere").exists()
    pipe = tmp_path / "pipe.h5"
    os.mkfifo(pipe)
    refused(["dataset", "info", str(pipe)], r"qsgf dataset info: .*pipe.h5 is not a regular file \(a pipe, socket or device\)", capsys)


@pytest.mark.parametrize("argv, key", [(["train-rl", RL], "out"), (["pretrain", PRETRAIN], "train.out")])
def test_an_empty_output_folder_is_refused_not_taken_for_the_current_one(tmp_path, capsys, monkeypatch, argv, key):
    monkeypatch.chdir(tmp_path)
    refused([*argv, "--set", f'{key}=""'], rf"qsgf {argv[0]}: {key}: give the run's folder", capsys)
    assert not any(tmp_path.iterdir())
