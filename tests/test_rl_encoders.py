"""Encoders that learn during RL (the paper's fine-tuning at 1e-7, GSRL's PointNet from
scratch) and GSRL's Gaussians against the unprojected depth."""

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn

from qsgf.baselines.gsrl import gaussian_points
from qsgf.geometry import unproject_depth
from qsgf.rl import dapg
from qsgf.rl.algorithms import config_for, train_offline
from qsgf.rl.encoders import EncoderSection, FineTunedSceneEncoder, GSRLSceneEncoder, PretrainedSceneEncoder, load_scene_encoder
from qsgf.rl.offline_data import Transitions
from qsgf.rl.state import ObservationState
from qsgf.rl.toy import PointMassReach, rollouts
from synthetic_data import WORKSPACE, tiny_pretraining_runs, write_tabletop_dataset
from test_rl import success_rate

MIX = np.random.default_rng(5).normal(size=(8, 4)).astype(np.float32)  # toy state (4) -> observation (8)


class LinearEncoder(nn.Module):
    """A scene encoder for the toy: z = W x, learning at `lr`."""

    checkpoint = ""

    def __init__(self, lr: float, standardise_latent: bool = True, seed: int = 0):
        super().__init__()
        torch.manual_seed(seed)
        self.net = nn.Linear(8, 4)
        self.input_dim, self.latent_dim, self.lr, self.standardise_latent = 8, 4, lr, standardise_latent

    def forward(self, x):
        return self.net(x)


class Mixed(gym.ObservationWrapper):
    """The point-mass toy seen through a fixed linear mixing (8 numbers per observation)."""

    def __init__(self):
        super().__init__(PointMassReach())
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (8,), np.float32)

    def observation(self, obs):
        return (MIX @ obs).astype(np.float32)


def mixed_rollouts(episodes, seed, noise):
    return [{**ep, "obs": ep["obs"] @ MIX.T} for ep in rollouts(episodes, seed=seed, noise=noise)]


def test_observation_state_standardises_and_learns_only_with_a_rate():
    obs = np.random.default_rng(0).normal(3.0, 2.0, (500, 10)).astype(np.float32)
    frozen = ObservationState(10, LinearEncoder(lr=0.0))
    frozen.fit(obs)
    s = torch.from_numpy(frozen.states(obs))
    assert s.shape == (500, 6)  # z (4) + the 2 numbers after the encoder's 8
    torch.testing.assert_close(s.mean(0), torch.zeros(6), atol=1e-4, rtol=0)
    torch.testing.assert_close(s.std(0), torch.ones(6), atol=1e-4, rtol=0)
    assert frozen.trainable_parameters() == []
    learning = ObservationState(10, LinearEncoder(lr=1e-3, standardise_latent=False))
    learning.fit(obs)
    assert torch.equal(learning.mean[:4], torch.zeros(4)) and torch.equal(learning.std[:4], torch.ones(4))
    assert len(learning.trainable_parameters()) == 2
    with pytest.raises(ValueError, match="obs_dim"):
        ObservationState(5, LinearEncoder(lr=0.0))


@pytest.mark.parametrize("name", ["bcq", "iql", "iris"])
def test_finetuning_at_1e_7_moves_the_encoder_slightly_and_lr_0_not_at_all(name, tmp_path):
    """Steps of Adam move a weight by about lr each (at most ~3.2 lr with the default betas)."""
    data = Transitions.from_episodes(mixed_rollouts(10, seed=1, noise=0.3))
    small = {
        "steps": 20,
        "hidden": [16, 16],
        "batch_size": 32,
        **({"vae_hidden": [16, 16]} if name != "iql" else {}),
        **({"horizon": 3, "proposals": 4} if name == "iris" else {}),
    }
    for lr in (0.0, 1e-7):
        encoder = LinearEncoder(lr=lr)
        before = encoder.net.weight.detach().clone()
        train_offline(name, config_for(name, small), data, tmp_path / f"{lr}", encoder=encoder, progress=False)
        moved = (encoder.net.weight.detach() - before).abs().max().item()
        if lr == 0:
            assert moved == 0.0
        else:
            assert 0 < moved <= 20 * 3.2 * lr, moved


def test_offline_rl_through_an_encoder_learnt_from_scratch_solves_the_toy(tmp_path):
    """IQL with a randomly initialised encoder over mixed observations, learning at 1e-3 (the
    situation of GSRL's PointNet): the answer needs the encoder to keep goal and position."""
    data = Transitions.from_episodes(mixed_rollouts(60, seed=3, noise=0.3))
    encoder = LinearEncoder(lr=1e-3, standardise_latent=False, seed=1)
    before = encoder.net.weight.detach().clone()
    cfg = config_for("iql", {"steps": 1500, "hidden": [128, 128]})
    r = train_offline("iql", cfg, data, tmp_path, encoder=encoder, progress=False)
    assert (encoder.net.weight.detach() - before).abs().max() > 1e-2
    assert success_rate(r["agent"], make_env=Mixed) >= 0.8


def test_dapg_with_a_learning_encoder_trains_it_and_resumes(tmp_path):
    demos = mixed_rollouts(20, seed=0, noise=0.1)
    obs = np.concatenate([e["obs"][:-1] for e in demos])
    act = np.concatenate([e["actions"] for e in demos])
    base = dict(num_envs=2, rollout_steps=50, update_epochs=2, minibatches=2, bc_epochs=20, hidden=(32, 32), eval_episodes=0)
    encoder = LinearEncoder(lr=1e-3)
    before = encoder.net.weight.detach().clone()
    dapg.train(dapg.DAPGConfig(total_steps=200, **base), lambda s: Mixed(), tmp_path, (obs, act), progress=False, encoder=encoder)
    after_two = encoder.net.weight.detach().clone()
    assert (after_two - before).abs().max() > 1e-4
    resumed_encoder = LinearEncoder(lr=1e-3)
    r = dapg.train(
        dapg.DAPGConfig(total_steps=400, **base), lambda s: Mixed(), tmp_path, (obs, act), progress=False, encoder=resumed_encoder
    )
    assert r["iterations"] == 4
    assert not torch.equal(resumed_encoder.net.weight.detach(), after_two)  # loaded, then trained on


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A QGFS and a GSRL pretraining run (two steps each) on the synthetic tabletop."""
    root = tmp_path_factory.mktemp("runs")
    dataset, _ = write_tabletop_dataset(root / "tabletop.h5", episodes=2)
    return dataset, tiny_pretraining_runs(root, dataset)


def views_of(dataset: Path, inputs: list[int]):
    from qsgf.data.dataset import MultiViewDataset
    from qsgf.model.views import Views

    with MultiViewDataset(dataset) as ds:
        ep = ds.episode(0)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a[:, inputs]))
    return Views(t(ep["rgb"]).float() / 255.0, t(ep["depth"]), t(ep["K"]).float(), t(ep["cam2world"]))


def test_fine_tuned_qgfs_encoder_is_omega_on_the_packed_views_with_gradient(runs):
    dataset, models = runs
    frozen = PretrainedSceneEncoder(models["qgfs"])
    tuned = load_scene_encoder(EncoderSection(checkpoint=str(models["qgfs"]), lr=1e-7), 32, 32)
    assert isinstance(tuned, FineTunedSceneEncoder) and tuned.lr == 1e-7
    views = views_of(dataset, frozen.input_views)
    packed = tuned.prepare(views)
    assert packed.shape == (len(views.rgb), tuned.input_dim)
    z = tuned(packed)
    torch.testing.assert_close(z, frozen.prepare(views))
    z.sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in tuned.omega.parameters() if p.ndim > 1)
    with pytest.raises(ValueError, match="encoder.lr"):
        load_scene_encoder(EncoderSection(checkpoint=str(models["qgfs"]), lr=-1.0), 32, 32)


def test_gsrl_gaussians_are_the_unprojected_depth_inside_the_workspace(runs):
    dataset, models = runs
    encoder = load_scene_encoder(EncoderSection(checkpoint=str(models["gsrl"])))
    assert isinstance(encoder, GSRLSceneEncoder)
    views = views_of(dataset, encoder.input_views)
    points = gaussian_points(encoder.gaussians, views, 256).double()
    world, valid = unproject_depth(views.depth, views.K, views.cam2world)
    qgfs = encoder.gaussians
    for b in range(len(points)):
        centres = points[b, :, :3] * qgfs.config.scene_scale + qgfs.scene_center.double()
        inside = (
            valid[b] & torch.as_tensor(np.all((world[b].numpy() >= WORKSPACE[:3]) & (world[b].numpy() <= WORKSPACE[3:]), -1))
        ).reshape(-1)
        candidates = world[b].reshape(-1, 3)[inside].double()
        colours = views.rgb[b].reshape(-1, 3)[inside].double()
        nearest = torch.cdist(centres, candidates).min(dim=1)
        assert nearest.values.max() < 1e-5  # every Gaussian sits on an unprojected point inside the box
        torch.testing.assert_close(points[b, :, 3:6], colours[nearest.indices])  # with that pixel's colour
        assert (points[b, :, 6] > 0).all() and (points[b, :, 6] < 1).all()  # opacities
        torch.testing.assert_close(points[b, :, 10:].norm(dim=-1), torch.ones(256, dtype=torch.float64))  # unit quaternions
    z = encoder(encoder.prepare(views))
    assert z.shape == (len(views.rgb), encoder.latent_dim) and z.abs().max() <= 1


def test_observation_state_centres_but_does_not_scale_a_constant_entry():
    from qsgf.rl.state import ObservationState

    obs = np.stack([np.random.default_rng(0).normal(3.0, 2.0, 500), np.zeros(500)], 1).astype(np.float32)
    state = ObservationState(2)
    state.fit(obs)
    out = state(torch.tensor([[3.0, 1.0]]))
    assert abs(float(out[0, 0])) < 0.1 and float(out[0, 1]) == pytest.approx(1.0)  # not ~1e6
