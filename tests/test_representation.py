"""The public representation API (qsgf.load_encoder, qsgf.LatentObservation) and the linear
probe (qsgf probe): the ridge fit and pose errors against hand-computed answers, then the
commands on a small pretraining run."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import qsgf
from qsgf.data.dataset import DatasetError, MultiViewDataset
from qsgf.linear_probe import angle_between, canonical_quaternions, choose_alpha, pose_slices, probe_features, ridge_fit, ridge_predict
from qsgf.probe import probe
from synthetic_data import tiny_pretraining_runs, write_tabletop_dataset


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A QGFS and a GSRL pretraining run (two steps each) on the synthetic tabletop (6 episodes
    of 3 steps, objects moved in every state)."""
    root = tmp_path_factory.mktemp("runs")
    dataset, _ = write_tabletop_dataset(root / "tabletop.h5", episodes=6, steps=3)
    return dataset, tiny_pretraining_runs(root, dataset)


def first_step(dataset, cols):
    with MultiViewDataset(dataset) as ds:
        ep = ds.episode(0)
    return {k: ep[k][:, cols] for k in ("rgb", "depth", "K", "cam2world")}


def test_load_encoder_encodes_a_step_and_a_batch_alike_from_numpy_or_torch(runs):
    from qsgf.rl.encoders import EncoderSection, load_scene_encoder

    dataset, models = runs
    enc = qsgf.load_encoder(models["qgfs"])
    assert enc.method == "qgfs" and enc.latent_dim == 16 and enc.ring_views == 6 and len(enc.input_views) == 2
    steps = first_step(dataset, enc.input_views)
    batch = enc.encode(steps["rgb"], steps["depth"], steps["K"], steps["cam2world"])
    assert batch.shape == (4, 16) and not batch.requires_grad
    one = enc.encode(*(torch.from_numpy(steps[k][2]) for k in ("rgb", "depth", "K", "cam2world")))
    assert one.shape == (16,)
    torch.testing.assert_close(one, batch[2], rtol=1e-5, atol=1e-5)
    # The RL code's frozen encoder is the same type, and computes the same z from the same arrays.
    frozen = load_scene_encoder(EncoderSection(checkpoint=str(models["qgfs"])))
    assert type(frozen) is qsgf.Encoder
    torch.testing.assert_close(torch.from_numpy(frozen.prepare_steps(steps)), batch, rtol=1e-5, atol=1e-5)
    # rgb as floats in [0, 1] is the same image.
    torch.testing.assert_close(enc(steps["rgb"] / 255.0, steps["depth"], steps["K"], steps["cam2world"]), batch, rtol=1e-5, atol=1e-5)
    # Two different states give two different z.
    assert (batch[0] - batch[1]).abs().max() > 1e-6


def test_load_encoder_names_what_is_wrong(runs, tmp_path):
    dataset, models = runs
    enc = qsgf.load_encoder(models["qgfs"])
    s = first_step(dataset, enc.input_views)
    with pytest.raises(ValueError, match=r"rgb: the encoder takes 2 views"):
        enc.encode(s["rgb"][:, :1], s["depth"][:, :1], s["K"][:, :1], s["cam2world"][:, :1])
    with pytest.raises(ValueError, match=r"K: expected \(V, 3, 3\)"):
        enc.encode(s["rgb"][0], s["depth"][0], s["K"], s["cam2world"][0])
    with pytest.raises(ValueError, match=r"rgb: expected shape"):
        enc.encode(s["rgb"][:, :, :8], s["depth"], s["K"], s["cam2world"])
    bad = s["cam2world"].copy()
    bad[0, 0, 0, 3] = np.nan
    with pytest.raises(ValueError, match="cam2world: holds NaN"):
        enc.encode(s["rgb"], s["depth"], s["K"], bad)
    with pytest.raises(TypeError, match="depth: expected a numpy array"):
        enc.encode(s["rgb"], s["depth"].tolist(), s["K"], s["cam2world"])
    assert enc.image_size == (32, 32)  # model.pt records the size of the views it learnt from
    small = {k: s[k] for k in ("K", "cam2world")}
    with pytest.raises(ValueError, match=r"^depth: the qgfs encoder learnt from 32x32 views \(.*\), got 16x16$"):
        enc.encode(s["rgb"][:, :, :16, :16], s["depth"][:, :, :16, :16], small["K"], small["cam2world"])
    import gymnasium as gym

    with pytest.raises(ValueError, match=r"^size: the qgfs encoder learnt from 32x32 views .*, got 48x48$"):
        gym.make("qsgf/robosuite-Lift-v0", encoder=str(models["qgfs"]), size=48)
    with pytest.raises(ValueError, match=r"^env: its cameras: the qgfs encoder learnt from 32x32 views .*, got 24x24$"):
        qsgf.LatentObservation(qsgf.MultiViewEnv.for_encoder("robosuite:Lift", enc, size=24), enc)
    folder = qsgf.save_pretrained(models["qgfs"], tmp_path / "shared")
    assert qsgf.load_encoder(folder, "cpu").image_size == (32, 32)  # and so does a shared folder
    for size in ("32", 32.7, 100_000, True):  # not a size, before the simulator starts
        with pytest.raises(ValueError, match=r"^size: an image side in pixels, an integer 8\.\.2048, got"):
            gym.make("qsgf/robosuite-Lift-v0", encoder=str(models["qgfs"]), size=size)
    with pytest.raises(ValueError, match=r"^width: an image side in pixels"):
        gym.make("qsgf/robosuite-Lift-v0", width=100_000)
    with pytest.raises(ValueError, match=r"^mesh_detail: the share of the visual meshes' faces kept, 0.01..1.0, got nan$"):
        gym.make("qsgf/robosuite-Lift-v0", mesh_detail=float("nan"))
    with pytest.raises(ValueError, match="no encoder Omega"):
        qsgf.load_encoder(models["gsrl"])
    with pytest.raises(
        FileNotFoundError, match=r"^model: no file at .*missing.pt \(give a `qsgf pretrain` run's model.pt or checkpoints/last.pt"
    ):
        qsgf.load_encoder(tmp_path / "missing.pt")


def test_nerf_rl_encoder_reads_the_segmentation_wherever_it_runs(runs, tmp_path):
    """NeRF-RL's object encoder through the public API, the RL encoder and the RL data: z is
    one latent per object of the pretraining data, the segmentation is required, and data whose
    ids name other objects are refused."""
    from qsgf.rl.encoders import FineTunedSceneEncoder
    from qsgf.rl.runner import encode_dataset

    one_object, _ = runs
    dataset, _ = write_tabletop_dataset(tmp_path / "two.h5", episodes=2, steps=2, two_objects=True)
    model = tiny_pretraining_runs(tmp_path, dataset, methods=("nerf-rl",))["nerf-rl"]
    enc = qsgf.load_encoder(model, "cpu")
    assert enc.needs_segmentation and enc.latent_dim == 2 * 32  # blocks and table, NeRFConfig.object_latent each
    with MultiViewDataset(dataset) as ds:
        ep = ds.episode(0)
    steps = {k: ep[k][:, enc.input_views] for k in ("rgb", "depth", "K", "cam2world", "segmentation")}
    z = enc.encode(steps["rgb"], steps["depth"], steps["K"], steps["cam2world"], steps["segmentation"])
    assert z.shape == (3, 64)
    one = enc.encode(*(steps[k][1] for k in ("rgb", "depth", "K", "cam2world", "segmentation")))
    torch.testing.assert_close(one, z[1], rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="segmentation: the nerf-rl encoder reads each view's object masks"):
        enc.encode(steps["rgb"], steps["depth"], steps["K"], steps["cam2world"])
    frozen = enc  # qsgf's RL runs the same frozen encoder
    torch.testing.assert_close(torch.from_numpy(frozen.prepare_steps(steps)), z, rtol=1e-5, atol=1e-5)
    encoded = encode_dataset(dataset, frozen)
    assert encoded[0]["obs"].shape == (3, 64 + 1)
    torch.testing.assert_close(torch.from_numpy(encoded[0]["obs"][:, :64]), z, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="its segmentation ids name other objects than the NeRF-RL pretraining's"):
        encode_dataset(one_object, frozen)
    with pytest.raises(ValueError, match="encoder.lr: .* NeRF-RL's object encoder, which stays frozen"):
        FineTunedSceneEncoder(model, 1e-7, 32, 32)


def test_latent_observation_gives_z_and_proprio_of_the_rendered_cameras(runs):
    """The wrapper on a simulator: [z, proprio] with z = encode of the env's own camera arrays."""
    _, models = runs
    enc = qsgf.load_encoder(models["qgfs"])
    raw = qsgf.MultiViewEnv.for_encoder("robosuite:Lift", enc, size=32)
    env = qsgf.LatentObservation(raw, enc)
    try:
        assert env.observation_space.shape == (16 + 9,) and env.horizon == 400
        obs, _ = env.reset(seed=4)
        arrays, _ = raw.reset(seed=4)
        assert raw.observation_space.contains(arrays)
        expected = np.concatenate([enc.encode(arrays["rgb"], arrays["depth"], arrays["K"], arrays["cam2world"]).numpy(), arrays["proprio"]])
        np.testing.assert_allclose(obs, expected, rtol=1e-5, atol=1e-5)
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert obs.shape == (25,) and obs.dtype == np.float32 and "success" in info
    finally:
        env.close()
    with pytest.raises(ValueError, match="renders ring positions"):
        qsgf.LatentObservation(qsgf.MultiViewEnv("robosuite:Lift", views=6, ring_subset=[3, 4], width=32, height=32), enc)


# The probe's pieces against answers computed by hand.


def test_ridge_recovers_a_linear_map_and_cross_validation_prefers_strong_ridge_on_noise():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(200, 5))
    A, b = rng.normal(size=(5, 2)), np.array([0.3, -1.0])
    Y = X @ A + b
    np.testing.assert_allclose(ridge_predict(ridge_fit(X, Y, 1e-9), X), Y, atol=1e-6)
    groups = np.repeat(np.arange(20), 10)
    assert choose_alpha(X, Y, groups) <= 1e-2  # exact data: the least ridge wins
    noise = rng.normal(size=(200, 40))  # features unrelated to Y, fewer samples per feature
    assert choose_alpha(noise, Y, groups) >= 10.0


def test_quaternion_angles():
    identity = np.array([[0.0, 0.0, 0.0, 1.0]])
    about_z_90 = np.array([[0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)]])
    np.testing.assert_allclose(angle_between(about_z_90, identity), [90.0], atol=1e-9)
    np.testing.assert_allclose(angle_between(-identity * 3.0, identity), [0.0], atol=1e-6)  # scale and sign do not matter
    flipped = canonical_quaternions(np.array([[0.1, 0.2, 0.3, -0.9], [0.0, 0.0, 0.6, 0.8]]))
    assert (flipped[:, 3] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(flipped, axis=1), 1.0)


def test_pose_slices_take_the_absolute_object_pose():
    assert pose_slices([("cube_pos", 3), ("cube_quat", 4), ("gripper_to_cube_pos", 3)]) == (slice(0, 3), slice(3, 7))
    can = [("Can_to_robot0_eef_pos", 3), ("Can_to_robot0_eef_quat", 4), ("Can_pos", 3), ("Can_quat", 4)]
    assert pose_slices(can) == (slice(7, 10), slice(10, 14))
    with pytest.raises(ValueError, match="no object position"):
        pose_slices([("gripper_to_cube_pos", 3)])


def test_probe_error_is_the_feature_noise_when_features_hold_the_position():
    """Features = position + N(0, 1 mm) per axis: the error of a good fit is E|n| = sqrt(8/pi) mm
    ~ 1.6 mm; features without the position give the spread of the position instead."""
    rng = np.random.default_rng(1)
    episodes, steps = 40, 25
    episode = np.repeat(np.arange(episodes), steps)
    position = rng.uniform(-0.1, 0.1, size=(episodes * steps, 3))
    train = episode < 32
    good = probe_features(position + rng.normal(scale=1e-3, size=position.shape), position, None, episode, train)
    assert 1.2 < good["position_mm"] < 2.1
    blind = probe_features(rng.normal(size=(episodes * steps, 6)), position, None, episode, train)
    spread = 1000 * np.linalg.norm(position[~train] - position[train].mean(0), axis=1).mean()
    assert abs(blind["position_mm"] - spread) / spread < 0.1


def test_probe_command_on_a_pretraining_run(runs, tmp_path):
    dataset, models = runs
    result = probe(models["qgfs"], dataset, holdout=0.34)
    assert result["heldout_episodes"] == 2 and result["train_episodes"] == 4 and result["heldout_steps"] == 8
    for row in ("encoder", "random_encoder", "proprio"):
        assert np.isfinite(result[row]["position_mm"]) and result[row]["orientation_deg"] < 1e-3  # the orientation never changes
    # Proprioception is constant in the synthetic data: its fit predicts the training mean.
    with MultiViewDataset(dataset) as ds:
        pos = np.concatenate([ds.episode(i)["object"][:, :3] for i in range(6)]).astype(np.float64)
    expected = 1000 * np.linalg.norm(pos[16:] - pos[:16].mean(0), axis=1).mean()
    assert result["proprio"]["position_mm"] == pytest.approx(expected, rel=1e-6)

    out = tmp_path / "probe.json"
    cmd = [sys.executable, "-m", "qsgf", "probe", str(models["qgfs"]), str(dataset), "--out", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "z " in r.stdout and "proprio" in r.stdout and json.loads(out.read_text())["method"] == "qgfs"
    r = subprocess.run(
        [sys.executable, "-m", "qsgf", "probe", str(models["qgfs"]), str(dataset), "--holdout", "1.5", "--out", str(tmp_path / "x.json")],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "holdout" in r.stderr and len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "x.json").exists()
    # --out never replaces what the probe reads: its dataset or its model (by any path, a link included).
    from qsgf.cli import main

    link = tmp_path / "model-link.pt"
    link.symlink_to(models["qgfs"])
    for target in (dataset, link):
        before = Path(target).read_bytes()
        assert main(["probe", str(models["qgfs"]), str(dataset), "--out", str(target)]) == 2
        assert Path(target).read_bytes() == before


def test_pretraining_logs_the_probe_at_every_evaluation(runs, tmp_path):
    """`train.probe_dataset`: the probe's held-out error of the current z at every evaluation,
    in metrics.csv; the last one is the probe of the saved model (qsgf probe, same split). A
    dataset without the object state, or a method without z, is refused before training."""
    import csv

    from qsgf.pretraining import DataSection, PretrainConfig, TrainSection
    from qsgf.pretraining.train import pretrain

    dataset, _ = runs

    def config(out, method="qgfs", probe_dataset=str(dataset)):
        cfg = PretrainConfig(
            method=method,
            data=DataSection(dataset=str(dataset), holdout_episodes=0),
            train=TrainSection(out=str(out), batch_size=2, max_steps=4, eval_every=2, lr=1e-3, threads=1, probe_dataset=probe_dataset),
        )
        cfg.model.encoder.latent, cfg.model.encoder.channels = 16, 16
        cfg.model.decoder.frequencies, cfg.model.decoder.hidden, cfg.model.decoder.head_hidden = 3, 16, 8
        return cfg

    summary = pretrain(config(tmp_path / "run"), progress=False)
    with open(tmp_path / "run" / "metrics.csv") as f:
        logged = [(int(r["step"]), float(r["value"])) for r in csv.DictReader(f) if r["name"] == "probe/position_mm"]
    assert [s for s, _ in logged] == [2, 4]
    final = probe(tmp_path / "run" / "model.pt", dataset)["encoder"]
    assert logged[-1][1] == pytest.approx(final["position_mm"], rel=1e-4)
    assert summary["probe/position_mm"] == pytest.approx(final["position_mm"], rel=1e-4)
    with pytest.raises(ValueError, match="train.probe_dataset: method 'gsrl'"):
        pretrain(config(tmp_path / "gsrl", method="gsrl"), progress=False)
    with pytest.raises(DatasetError, match="train.probe_dataset: no dataset at"):
        pretrain(config(tmp_path / "missing", probe_dataset=str(tmp_path / "none.h5")), progress=False)


def test_the_probe_at_rest_reads_the_steps_before_the_object_moves():
    """`at_rest` marks, episode by episode, the rows within 5 mm of the episode's first
    position (here the first 10 of 25 steps, then the object is carried away), and
    `at_rest_mm` is the probe of those rows alone: features that hold the position only while
    the object rests give the feature noise there (~1.6 mm, as above) and a large error over all
    rows."""
    from qsgf.linear_probe import at_rest, probe_scores

    rng = np.random.default_rng(2)
    episodes, steps, resting = 40, 25, 10
    episode = np.repeat(np.arange(episodes), steps)
    placed = rng.uniform(-0.1, 0.1, size=(episodes, 3))
    carried = np.linspace(0.0, 0.3, steps - resting + 1)[1:]  # metres moved after the rest, from 2 cm
    position = np.concatenate([np.vstack([np.repeat(p[None], resting, 0), p + carried[:, None] * [0, 0, 1]]) for p in placed])
    position[resting - 1 :: steps, 0] += 0.004  # a 4 mm wobble is still at rest
    rest = at_rest(position, episode)
    assert rest.reshape(episodes, steps)[:, :resting].all() and not rest.reshape(episodes, steps)[:, resting:].any()
    features = np.where(rest[:, None], position, 0.0) + rng.normal(scale=1e-3, size=position.shape)
    scores = probe_scores(features, position, None, episode, episode < 32)
    assert 1.2 < scores["at_rest_mm"] < 2.1 and scores["position_mm"] > 50
    assert "at_rest_mm" not in probe_scores(features, position, None, episode, episode < 1)  # one training episode: no fit


def test_every_task_is_a_gymnasium_id_with_the_encoder_as_a_keyword(runs):
    """gym.make of a registered id gives the latent env of the encoder file (its spec set, so
    gymnasium's and CleanRL's config-driven scripts find it), info["is_success"], the input
    views as the rgb_array render; gym.make_vec steps two of them; without an encoder the id is
    the camera-array env."""
    import gymnasium as gym

    _, models = runs
    assert {"qsgf/robosuite-Lift-v0", "qsgf/robosuite-Can-v0", "qsgf/maniskill-PickCube-v0"} <= set(gym.registry)
    env = gym.make("qsgf/robosuite-Lift-v0", encoder=models["qgfs"], size=32, render_mode="rgb_array")
    try:
        assert env.spec.id == "qsgf/robosuite-Lift-v0" and env.observation_space.shape == (16 + 9,)
        obs, _ = env.reset(seed=3)
        obs, _, _, _, info = env.step(env.action_space.sample())
        assert obs.shape == (25,) and info["is_success"] == info["success"]
        frame = env.render()
        raw = env.unwrapped
        assert frame.shape == (32, 2 * 32, 3) and frame.dtype == np.uint8
        np.testing.assert_array_equal(frame[:, 32:], raw._last_rgb[1])
    finally:
        env.close()
    vec = gym.make_vec("qsgf/robosuite-Lift-v0", num_envs=2, vectorization_mode="sync", encoder=models["qgfs"], size=32)
    try:
        obs, _ = vec.reset(seed=0)
        assert obs.shape == (2, 25)
        assert vec.step(vec.action_space.sample())[0].shape == (2, 25)
    finally:
        vec.close()
    cameras = gym.make("qsgf/robosuite-Lift-v0", views=2, size=32)
    try:
        cameras.reset(seed=0)
        assert cameras.observation_space["rgb"].shape == (2, 32, 32, 3) and cameras.render() is None
    finally:
        cameras.close()
    with pytest.raises(ValueError, match="render_mode"):
        qsgf.MultiViewEnv("robosuite:Lift", views=1, width=16, height=16, render_mode="human")


def test_async_vector_env_over_the_latent_env_forks_in_the_default_context(runs, tmp_path):
    """gymnasium's AsyncVectorEnv builds one env in the parent (its reset encodes) and forks
    its workers: with a real encoder and the default (fork) context the two workers reset and
    step (before the encoder was loaded and run on one torch thread, the forked workers hung
    in torch's OpenMP pool with no message). In a fresh process, under a timeout."""
    _, models = runs
    script = tmp_path / "fork.py"
    script.write_text(
        "import gymnasium as gym\n"
        "import qsgf\n"
        f"make = lambda: gym.make('qsgf/robosuite-Lift-v0', encoder={str(models['qgfs'])!r}, size=32)\n"
        "envs = gym.vector.AsyncVectorEnv([make, make])\n"
        "obs, _ = envs.reset(seed=0)\n"
        "obs, *_ = envs.step(envs.action_space.sample())\n"
        "print('stepped', obs.shape)\n"
        "envs.close()\n"
    )
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "stepped (2, 25)" in done.stdout


def test_the_encoder_is_a_torch_module_whose_forward_trains_omega(runs):
    """qsgf.Encoder is an nn.Module over Omega: its parameters are Omega's, `forward` gives z with
    a graph whose gradient reaches every parameter that z depends on, a step of a user's
    optimiser on it changes z, and `encode` is the same z without a graph."""
    dataset, models = runs
    enc = qsgf.load_encoder(models["qgfs"], "cpu")
    assert isinstance(enc, torch.nn.Module) and not enc.training
    assert [p for p in enc.parameters()] == [p for p in enc.omega.parameters()]
    steps = first_step(dataset, [0, 1])
    z = enc(steps["rgb"], steps["depth"], steps["K"], steps["cam2world"])
    frozen = enc.encode(steps["rgb"], steps["depth"], steps["K"], steps["cam2world"])
    assert z.requires_grad and not frozen.requires_grad
    torch.testing.assert_close(z.detach(), frozen)
    (z**2).sum().backward()
    grads = [p.grad for p in enc.parameters() if p.requires_grad]
    assert grads and sum(float(g.abs().sum()) for g in grads if g is not None) > 0
    head = list(enc.parameters())[-1]
    assert head.grad is not None and head.grad.abs().max() > 0  # the last layer of z itself
    torch.optim.SGD(enc.parameters(), lr=1e-2).step()
    assert (enc.encode(steps["rgb"], steps["depth"], steps["K"], steps["cam2world"]) - frozen).abs().max() > 1e-6


def test_a_shared_folder_loads_as_its_model_pt_does_from_disk_or_the_local_hub_cache(runs, tmp_path, monkeypatch, capsys):
    """qsgf save-pretrained writes safetensors weights, the config and a model card; the folder,
    and its Hub id once it is in the local Hugging Face cache, load to the same encoder as the
    model.pt (the same z); an id that is not in the cache gets one line saying how to fetch it."""
    import safetensors.torch

    from qsgf.cli import main

    dataset, models = runs
    folder = tmp_path / "qgfs-lift"
    assert main(["save-pretrained", str(models["qgfs"]), str(folder)]) == 0
    assert sorted(p.name for p in folder.iterdir()) == ["README.md", "config.json", "model.safetensors"]
    assert "qsgf.load_encoder" in (folder / "README.md").read_text()
    stored = torch.load(models["qgfs"], weights_only=True)["model"]
    weights = safetensors.torch.load_file(str(folder / "model.safetensors"))
    assert weights.keys() == stored.keys() and all(torch.equal(weights[k], stored[k]) for k in stored)
    steps = first_step(dataset, [0, 1])
    arrays = (steps["rgb"], steps["depth"], steps["K"], steps["cam2world"])
    expected = qsgf.load_encoder(models["qgfs"], "cpu").encode(*arrays)
    torch.testing.assert_close(qsgf.load_encoder(folder, "cpu").encode(*arrays), expected, rtol=0, atol=0)
    # The same folder as the Hub's cache lays out a download of owner/name (what huggingface-cli download writes).
    cache = tmp_path / "hub"
    repo = cache / "models--someone--qgfs-lift"
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text("0" * 40)
    shutil.copytree(folder, repo / "snapshots" / ("0" * 40))
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    torch.testing.assert_close(qsgf.load_encoder("someone/qgfs-lift", "cpu").encode(*arrays), expected, rtol=0, atol=0)
    with pytest.raises(FileNotFoundError, match=r"'someone/other' is neither a file nor in the local Hugging Face cache"):
        qsgf.load_encoder("someone/other", "cpu")
    again = qsgf.Encoder.from_pretrained(folder, "cpu").save_pretrained(tmp_path / "again")  # a shared model shared again
    torch.testing.assert_close(qsgf.load_encoder(again, "cpu").encode(*arrays), expected, rtol=0, atol=0)
    assert main(["save-pretrained", str(models["qgfs"]), str(folder)]) == 2  # never over an existing folder
    assert "exists; give a new folder" in capsys.readouterr().err
    # qsgf's RL takes the folder and the Hub id as encoder.checkpoint: the same z in its data,
    # and the folder's content as the identity its seeds and caches record.
    from qsgf.rl.config import RLConfig
    from qsgf.rl.encoders import EncoderSection, FineTunedSceneEncoder, load_scene_encoder
    from qsgf.rl.runner import encode_dataset, inputs_of

    reference = encode_dataset(dataset, load_scene_encoder(EncoderSection(checkpoint=str(models["qgfs"]))))
    identities = set()
    for i, name in enumerate((str(folder), "someone/qgfs-lift")):
        enc = load_scene_encoder(EncoderSection(checkpoint=name))
        assert type(enc) is qsgf.Encoder
        for encoded in (encode_dataset(dataset, enc, tmp_path / f"cache-{i}.pt"), encode_dataset(dataset, enc, tmp_path / f"cache-{i}.pt")):
            np.testing.assert_array_equal(encoded[0]["obs"], reference[0]["obs"])
        cfg = RLConfig(dataset=str(dataset))
        cfg.encoder.checkpoint = name
        identities.add(inputs_of(cfg)["encoder"])
    assert len(identities) == 1 and identities != {
        inputs_of(RLConfig(dataset=str(dataset), encoder=EncoderSection(checkpoint=str(models["qgfs"]))))["encoder"]
    }
    assert isinstance(load_scene_encoder(EncoderSection(checkpoint=str(folder), lr=1e-7), 32, 32), FineTunedSceneEncoder)
    (folder / "config.json").write_text((folder / "config.json").read_text().replace('"lr"', '"lr" ', 1))  # other bytes, other identity
    cfg = RLConfig(dataset=str(dataset))
    cfg.encoder.checkpoint = str(folder)
    assert inputs_of(cfg)["encoder"] not in identities
    with pytest.raises(
        FileNotFoundError, match=r"^encoder.checkpoint: 'someone/other' is neither a file nor in the local Hugging Face cache"
    ):
        load_scene_encoder(EncoderSection(checkpoint="someone/other"))
