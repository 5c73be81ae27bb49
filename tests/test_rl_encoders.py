"""Encoders that learn during RL (the paper's fine-tuning at 1e-7, GSRL's PointNet from
scratch) and GSRL's Gaussians against the unprojected depth."""

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn

import qsgf
from qsgf.baselines.gsrl import gaussian_points
from qsgf.data.dataset import MultiViewDataset
from qsgf.geometry import unproject_depth
from qsgf.rl import dapg
from qsgf.rl.algorithms import config_for, train_offline
from qsgf.rl.encoders import (
    CURLSceneEncoder,
    CURLSection,
    EncoderSection,
    FineTunedSceneEncoder,
    GSRLSceneEncoder,
    load_scene_encoder,
    unpack_views,
)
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

    def latent(self, x):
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


class ShrinkingEncoder(LinearEncoder):
    """A toy encoder with a loss of its own (weight decay towards 0, strength `pull`), counting
    the steps it is told of."""

    def __init__(self, pull: float):
        super().__init__(lr=1e-2)
        self.pull, self.steps, self.seen = pull, 0, []

    def auxiliary_loss(self, inputs, generator):
        self.seen.append(inputs.shape)
        return self.pull * self.net.weight.pow(2).sum(), {"loss/shrink": 0.0}

    def after_step(self):
        self.steps += 1


@pytest.mark.parametrize("algorithm", ["bcq", "dapg"])
def test_an_encoders_own_loss_trains_beside_the_rl_loss(algorithm, tmp_path):
    """The mechanism CURL uses: the encoder's `auxiliary_loss` on the batch's encoder inputs is
    added to the RL loss before its optimiser steps, and `after_step` follows every step."""
    demos = mixed_rollouts(10, seed=1, noise=0.3)
    norms = {}
    for pull in (0.0, 10.0):
        encoder = ShrinkingEncoder(pull)
        if algorithm == "bcq":
            cfg = config_for("bcq", {"steps": 40, "hidden": [16, 16], "vae_hidden": [16, 16], "batch_size": 32})
            train_offline("bcq", cfg, Transitions.from_episodes(demos), tmp_path / f"{pull}", encoder=encoder, progress=False)
            expected_steps, batch = 40, 32
        else:
            obs = np.concatenate([e["obs"][:-1] for e in demos])
            act = np.concatenate([e["actions"] for e in demos])
            cfg = dapg.DAPGConfig(
                total_steps=800, num_envs=2, rollout_steps=50, update_epochs=2, minibatches=2, bc_epochs=0, hidden=(16, 16), eval_episodes=0
            )
            dapg.train(cfg, lambda s: Mixed(), tmp_path / f"{pull}", (obs, act), progress=False, encoder=encoder)
            expected_steps, batch = 32, 50  # 8 iterations x 2 epochs x 2 minibatches
        assert encoder.steps == expected_steps and all(s == (batch, 8) for s in encoder.seen)  # the encoder's 8 inputs only
        norms[pull] = float(encoder.net.weight.norm())
    assert norms[10.0] < 0.5 * norms[0.0], norms


class AugmentingEncoder(ShrinkingEncoder):
    """A toy encoder that augments its inputs (adding a per-batch draw, CURL's random shift in
    miniature) and records what its forward returned and what its loss was given."""

    def __init__(self):
        super().__init__(pull=1.0)
        self.outputs, self.augmented, self.calls = [], [], []

    def augment(self, inputs, generator):
        out = inputs + 100.0 + torch.rand((), generator=generator)
        self.augmented.append(out)
        return out

    def latent(self, x):
        z = super().latent(x)
        self.outputs.append((x.detach().clone(), z))
        return z

    def auxiliary_loss(self, inputs, generator, query=None):
        self.calls.append((inputs, query))
        loss, stats = super().auxiliary_loss(inputs, generator)
        return loss + query.square().mean(), stats


def test_an_encoders_augmentation_is_what_the_offline_agents_learn_on(tmp_path):
    """CURL's mechanism: with `augment`, every observation the agent's update sees (obs and
    next_obs) is the augmented encoder input, the proprio part untouched; the auxiliary loss
    gets the stored inputs and, as its query, the very z the critic's state was made of (the
    encoder's output on the augmented obs, with its gradient), not a second forward."""
    demos = [
        {**ep, "obs": np.concatenate([ep["obs"], np.full((len(ep["obs"]), 1), 7.0, np.float32)], 1)} for ep in mixed_rollouts(6, 1, 0.3)
    ]
    encoder = AugmentingEncoder()
    cfg = config_for("bcq", {"steps": 5, "hidden": [16, 16], "vae_hidden": [16, 16], "batch_size": 16})
    train_offline("bcq", cfg, Transitions.from_episodes(demos), tmp_path, encoder=encoder, progress=False)
    assert len(encoder.calls) == 5 and len(encoder.augmented) == 10  # obs and next_obs of every step
    stored = np.concatenate([e["obs"][:, :8] for e in demos])
    in_steps = [(x, z) for x, z in encoder.outputs if len(x) == 16]  # the state's statistics run at other sizes
    assert len(in_steps) == 10  # obs and next obs once each per step: the query is not encoded again
    for step, (inputs, query) in enumerate(encoder.calls):
        x, z = in_steps[2 * step]
        assert query is z and query.requires_grad and torch.equal(x, encoder.augmented[2 * step])
        assert (x - inputs).min() >= 100.0  # the agents' obs is the augmented stored input
        assert np.isin(inputs.numpy()[:, 0], stored[:, 0]).all()  # the loss's inputs are stored ones
        assert not in_steps[2 * step + 1][1].requires_grad  # next obs: no gradient


def test_an_encoders_own_loss_and_the_critics_reach_it_in_one_backward_pass():
    """BCQ's update with an encoder loss: the encoder's gradient is the critic's plus that
    loss's, computed by one backward pass (equal to the two gradients taken separately)."""
    from qsgf.rl.bcq import BCQ, BCQConfig

    torch.manual_seed(0)
    enc = nn.Linear(8, 4)
    agent = BCQ(4, 2, BCQConfig(hidden=(16, 16), vae_hidden=(16, 16)))
    x = torch.randn(32, 8)
    b = {"actions": torch.rand(32, 2) * 2 - 1, "rewards": torch.randn(32), "dones": torch.zeros(32)}

    def batch():
        return {**b, "obs": enc(x), "next_obs": enc(x + 1).detach()}

    def encoder_loss():
        return enc.weight.square().sum()

    state = {k: v.clone() for k, v in agent.state_dict().items()}
    torch.manual_seed(1)  # BCQ's update samples: the same draws in both updates
    agent.update(batch(), encoder_loss())
    joint = enc.weight.grad.clone()
    enc.weight.grad = None
    agent.load_state_dict(state)
    torch.manual_seed(1)
    agent.update(batch())
    critic_only = enc.weight.grad.clone()
    torch.testing.assert_close(joint, critic_only + 2 * enc.weight.detach())


def test_dapg_with_an_encoders_own_loss_resumes(tmp_path):
    """A DAPG run whose encoder has its own loss (CURL's mechanism) continues from its
    checkpoint, the auxiliary loss still reading the batch's encoder inputs (the resume once
    put the checkpoint where the observation state was and failed on its first update)."""
    demos = mixed_rollouts(10, seed=1, noise=0.3)
    obs = np.concatenate([e["obs"][:-1] for e in demos])
    act = np.concatenate([e["actions"] for e in demos])
    base = dict(num_envs=2, rollout_steps=50, update_epochs=2, minibatches=2, bc_epochs=0, hidden=(16, 16), eval_episodes=0)
    dapg.train(
        dapg.DAPGConfig(total_steps=200, **base), lambda s: Mixed(), tmp_path, (obs, act), progress=False, encoder=ShrinkingEncoder(1.0)
    )
    resumed = ShrinkingEncoder(1.0)
    r = dapg.train(dapg.DAPGConfig(total_steps=400, **base), lambda s: Mixed(), tmp_path, (obs, act), progress=False, encoder=resumed)
    assert r["env_steps"] == 400 and resumed.steps == 8 and all(s == (50, 8) for s in resumed.seen)  # 2 more iterations x 2 x 2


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
    frozen = load_scene_encoder(EncoderSection(checkpoint=str(models["qgfs"])), 32, 32)
    assert type(frozen) is qsgf.Encoder and frozen.lr == 0  # qsgf's RL takes the public encoder type
    tuned = load_scene_encoder(EncoderSection(checkpoint=str(models["qgfs"]), lr=1e-7), 32, 32)
    assert isinstance(tuned, FineTunedSceneEncoder) and isinstance(tuned, qsgf.Encoder) and tuned.lr == 1e-7
    views = views_of(dataset, frozen.input_views)
    packed = tuned.prepare(views)
    assert packed.shape == (len(views.rgb), tuned.input_dim)
    z = tuned.latent(packed)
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
    with MultiViewDataset(dataset) as ds:
        ep = ds.episode(0)
    steps = {k: ep[k][:, encoder.input_views] for k in ("rgb", "depth", "K", "cam2world")}
    prepared = torch.from_numpy(encoder.prepare_steps(steps))
    torch.testing.assert_close(prepared, gaussian_points(encoder.gaussians, views, encoder.points).reshape(len(views.rgb), -1))
    z = encoder.latent(prepared)
    assert z.shape == (len(views.rgb), encoder.latent_dim) and z.abs().max() <= 1


def test_observation_state_centres_but_does_not_scale_a_constant_entry():
    from qsgf.rl.state import ObservationState

    obs = np.stack([np.random.default_rng(0).normal(3.0, 2.0, 500), np.zeros(500)], 1).astype(np.float32)
    state = ObservationState(2)
    state.fit(obs)
    out = state(torch.tensor([[3.0, 1.0]]))
    assert abs(float(out[0, 0])) < 0.1 and float(out[0, 1]) == pytest.approx(1.0)  # not ~1e6


def test_curl_trains_its_contrastive_loss_during_rl_beside_the_critic(tmp_path):
    """A CURL checkpoint in RL is CURL: BCQ's critic and the contrastive loss both train Omega
    (and W); the key encoder follows the momentum update; after training on a toy set of 12
    scenes (warm-started by a 2-step pretraining, W still near its small initialisation: the
    loss starts falling after ~300 steps), each scene's own shifted key scores above the other
    scenes' keys on average (their
    differences, objects moved by a few pixels, are the size of the +-4 px shifts: the top-1
    match stays hard)."""
    import copy

    from qsgf.baselines.curl import contrastive_logits, contrastive_loss

    dataset, _ = write_tabletop_dataset(tmp_path / "tabletop.h5", episodes=4, steps=3)
    models = tiny_pretraining_runs(tmp_path, dataset, methods=("curl",))
    off = load_scene_encoder(EncoderSection(checkpoint=str(models["curl"]), curl=CURLSection(auxiliary=False)), 32, 32)
    assert type(off) is qsgf.Encoder
    encoder = load_scene_encoder(EncoderSection(checkpoint=str(models["curl"])), 32, 32)
    assert isinstance(encoder, CURLSceneEncoder) and encoder.lr == 1e-3
    with pytest.raises(ValueError, match="encoder.curl"):
        load_scene_encoder(EncoderSection(checkpoint=str(models["curl"]), curl=CURLSection(momentum=0.0)), 32, 32)

    from qsgf.data.dataset import MultiViewDataset
    from qsgf.model.views import Views

    episodes = []
    with MultiViewDataset(dataset) as ds:
        for e in range(4):
            ep = ds.episode(e)
            # Reward: the objects' x position, so that the critic needs z to tell the scenes apart
            # (with no reward, the critic's own optimum is a z that says nothing).
            rewards = 10 * ep["object"][:3, 0].astype(np.float32)
            t = lambda a: torch.from_numpy(np.ascontiguousarray(a[:, encoder.input_views]))
            views = Views(t(ep["rgb"]).float() / 255.0, t(ep["depth"]), t(ep["K"]).float(), t(ep["cam2world"]))
            obs = torch.cat([encoder.prepare(views), torch.zeros(4, 1)], 1).numpy()
            actions = np.random.default_rng(e).uniform(-1, 1, (3, 2)).astype(np.float32)
            episodes.append({"obs": obs, "actions": actions, "rewards": rewards, "dones": np.zeros(3, bool)})
    data = Transitions.from_episodes(episodes)
    scenes = torch.from_numpy(data.obs[:, : encoder.input_dim])  # 12 distinct scenes

    def margin(enc) -> tuple[float, float]:
        """Mean own-key logit minus mean other-key logit, and the matching accuracy, on fixed shifts."""
        v = unpack_views(scenes, *enc.shape)
        batch = {"rgb": v.rgb, "depth": v.depth, "K": v.K, "cam2world": v.cam2world}
        with torch.no_grad():
            logits, _, _ = contrastive_logits(enc.omega, enc.key_omega, enc.W, batch, 4, torch.Generator().manual_seed(7))
        own = logits.diag().mean()
        others = (logits.sum() - logits.diag().sum()) / (len(logits) ** 2 - len(logits))
        return float(own - others), float(contrastive_loss(logits)[1])

    # The momentum update: key <- key + 0.05 (query - key), parameter by parameter.
    probe = copy.deepcopy(encoder)
    with torch.no_grad():
        for p in probe.omega.parameters():
            p.add_(torch.randn_like(p))
    keys = [k.clone() for k in probe.key_omega.parameters()]
    probe.after_step()
    for k0, k1, q in zip(keys, probe.key_omega.parameters(), probe.omega.parameters()):
        torch.testing.assert_close(k1, k0 + 0.05 * (q - k0))
    # The contrastive loss alone reaches Omega and W, not the key encoder.
    loss, stats = probe.auxiliary_loss(scenes[:6], torch.Generator().manual_seed(0))
    loss.backward()
    assert probe.W.grad.abs().sum() > 0 and all(p.grad is not None for p in probe.omega.parameters() if p.ndim > 1)
    assert all(k.grad is None for k in probe.key_omega.parameters()) and 0 <= stats["curl/accuracy"] <= 1

    before, key_before = margin(encoder), [k.clone() for k in encoder.key_omega.parameters()]
    cfg = config_for("bcq", {"steps": 600, "batch_size": 12, "hidden": [16, 16], "vae_hidden": [16, 16]})
    train_offline("bcq", cfg, data, tmp_path / "rl", encoder=encoder, progress=False)
    after = margin(encoder)
    assert any(not torch.equal(k0, k1) for k0, k1 in zip(key_before, encoder.key_omega.parameters()))
    assert abs(before[0]) < 0.2 and after[0] > 0.5, (before, after)
