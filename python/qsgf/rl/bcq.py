"""Batch-Constrained deep Q-learning (Fujimoto, Meger and Precup 2019) for the robomimic tasks.

A conditional VAE G(a | s) models the dataset's actions; twin critics are trained on

    y = r + gamma (1 - d) max_j [lambda min(Q1', Q2') + (1 - lambda) max(Q1', Q2')](s', a_j),
    a_j = a~_j (+ xi'(s', a~_j) with the actor),  a~_j ~ G(s'),  j = 1..n

and, when the perturbation actor is on, xi (|xi| <= phi) maximises Q1(s, a~ + xi(s, a~)).
Acting samples `rollout_samples` actions the same way and takes the one with the highest Q1.
Defaults are robomimic 0.3's for low-dimensional data (its bcq.json): critics and VAE 300-400,
VAE latent 2 x action size with an unclipped N(0, 1) prior and KL weight 1 (summed over the
latent, averaged over the batch), lr 1e-3 everywhere, batch 100, tau 0.005, lambda 0.75,
n = 10 for the target and 100 when acting, the perturbation actor off (the paper's phi 0.05
when on). Actions are in [-1, 1]. When the observation encoder learns (`b["obs"]` carries its
gradient), only the critic loss reaches it (the habit of SAC-AE / DrQ); the VAE and actor see
it detached. Prior samples are drawn on the device of the observations; `act` takes arrays or
tensors and returns arrays on the CPU.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Annotated

import numpy as np
import torch
from torch import nn

from qsgf.config import MAX_STEPS, NonEmpty, Range
from qsgf.devices import module_device
from qsgf.rl.nets import HIDDEN, LEARNING_RATE, LOSS_WEIGHT, adam, mlp, polyak_update


@dataclass
class BCQConfig:
    steps: Annotated[int, Range(ge=1, le=MAX_STEPS)] = 100_000
    batch_size: Annotated[int, Range(ge=1, le=65_536)] = 100
    lr: Annotated[float, LEARNING_RATE] = 1e-3
    gamma: Annotated[float, Range(ge=0, le=1)] = 0.99
    polyak: Annotated[float, Range(gt=0, le=1)] = 0.005
    lmbda: Annotated[float, Range(ge=0, le=1)] = 0.75
    # VAE samples per next state for the critic target, and per state when acting: each is a
    # batch of samples x batch_size rows through the networks (robomimic: 10 and 100).
    samples: Annotated[int, Range(ge=1, le=1000)] = 10
    rollout_samples: Annotated[int, Range(ge=1, le=10_000)] = 100
    vae_hidden: Annotated[tuple[int, ...], NonEmpty(), HIDDEN] = (300, 400)
    kl_weight: Annotated[float, LOSS_WEIGHT] = 1.0
    latent_clip: Annotated[float, Range(ge=0)] = 0.0  # clip prior samples to +-latent_clip (the paper: 0.5); 0 = no clip (robomimic)
    hidden: Annotated[tuple[int, ...], NonEmpty(), HIDDEN] = (300, 400)
    actor: bool = False  # the perturbation network xi (robomimic: off)
    phi: Annotated[float, Range(ge=0, le=1)] = 0.05  # the actor's largest perturbation, a share of the action range [-1, 1]
    seed: Annotated[int, Range(ge=0, le=2**32 - 1)] = 0  # numpy's and torch's seeds


class VAE(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], latent_clip: float):
        super().__init__()
        self.latent, self.latent_clip = 2 * act_dim, latent_clip
        self.encoder = mlp([obs_dim + act_dim, *hidden, 2 * self.latent])
        self.decoder = mlp([obs_dim + self.latent, *hidden, act_dim])

    def forward(self, obs, act):
        mean, log_std = self.encoder(torch.cat([obs, act], -1)).chunk(2, -1)
        std = log_std.clamp(-4, 15).exp()
        z = mean + std * torch.randn_like(std)
        return self.decode(obs, z), mean, std

    def decode(self, obs, z=None):
        if z is None:  # a prior sample, clipped as the paper does when latent_clip > 0
            z = torch.randn(obs.shape[0], self.latent, device=obs.device)
            if self.latent_clip > 0:
                z = z.clamp(-self.latent_clip, self.latent_clip)
        return torch.tanh(self.decoder(torch.cat([obs, z], -1)))


class Perturbation(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], phi: float):
        super().__init__()
        self.net, self.phi = mlp([obs_dim + act_dim, *hidden, act_dim]), phi

    def forward(self, obs, act):
        return (act + self.phi * torch.tanh(self.net(torch.cat([obs, act], -1)))).clamp(-1, 1)


class BCQ(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, cfg: BCQConfig):
        super().__init__()
        self.cfg = cfg
        self.vae = VAE(obs_dim, act_dim, cfg.vae_hidden, cfg.latent_clip)
        self.q1, self.q2 = mlp([obs_dim + act_dim, *cfg.hidden, 1]), mlp([obs_dim + act_dim, *cfg.hidden, 1])
        self.q1_target, self.q2_target = copy.deepcopy(self.q1).requires_grad_(False), copy.deepcopy(self.q2).requires_grad_(False)
        self.optimizers = {
            "vae": adam(self.vae.parameters(), cfg.lr),
            "critic": adam([*self.q1.parameters(), *self.q2.parameters()], cfg.lr),
        }
        self.actor = self.actor_target = None
        if cfg.actor:
            self.actor = Perturbation(obs_dim, act_dim, cfg.hidden, cfg.phi)
            self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
            self.optimizers["actor"] = adam(self.actor.parameters(), cfg.lr)

    def candidates(self, obs: torch.Tensor, n: int, target: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """n VAE samples per row of `obs` (perturbed by the actor when it is on): the rows of
        `obs` repeated n times each, and the (B * n, act_dim) actions."""
        rep = obs.repeat_interleave(n, 0)
        a = self.vae.decode(rep)
        actor = self.actor_target if target else self.actor
        return rep, (actor(rep, a) if actor is not None else a)

    @torch.no_grad()
    def best_actions(self, obs: torch.Tensor) -> torch.Tensor:
        """(B, act_dim) on the device of `obs`: the best of `rollout_samples` candidates by Q1."""
        n = self.cfg.rollout_samples
        rep, a = self.candidates(obs, n)
        best = self.q1(torch.cat([rep, a], -1)).view(len(obs), n).argmax(1)
        return a.view(len(obs), n, -1)[torch.arange(len(obs), device=obs.device), best]

    def act(self, obs: np.ndarray | torch.Tensor) -> np.ndarray:
        return self.best_actions(torch.as_tensor(obs, dtype=torch.float32, device=module_device(self))).cpu().numpy()

    def update(self, b: dict[str, torch.Tensor], encoder_loss: torch.Tensor | None = None) -> dict[str, float]:
        """One gradient step on batch `b`; `encoder_loss` (an encoder's own, CURL's) is added to
        the critics' loss, the one loss whose gradient reaches the encoder."""
        obs_grad, act, rew, nxt, done = b["obs"], b["actions"], b["rewards"], b["next_obs"], b["dones"]
        obs = obs_grad.detach()
        opt = self.optimizers
        # Generative model of the batch's actions.
        recon, mean, std = self.vae(obs, act)
        kl = (-0.5 * (1 + torch.log(std**2) - mean**2 - std**2)).sum(-1).mean()
        vae_loss = ((recon - act) ** 2).mean() + self.cfg.kl_weight * kl
        opt["vae"].zero_grad()
        vae_loss.backward()
        opt["vae"].step()
        # Critics: soft clipped double Q over n sampled actions at s'.
        with torch.no_grad():
            n = self.cfg.samples
            sa = torch.cat(self.candidates(nxt, n, target=True), -1)
            q1, q2 = self.q1_target(sa), self.q2_target(sa)
            q = self.cfg.lmbda * torch.min(q1, q2) + (1 - self.cfg.lmbda) * torch.max(q1, q2)
            q = q.view(len(obs), n).max(1).values
            y = rew + self.cfg.gamma * (1 - done) * q
        sa = torch.cat([obs_grad, act], -1)
        critic_loss = ((self.q1(sa).squeeze(-1) - y) ** 2).mean() + ((self.q2(sa).squeeze(-1) - y) ** 2).mean()
        opt["critic"].zero_grad()
        (critic_loss if encoder_loss is None else critic_loss + encoder_loss).backward()
        opt["critic"].step()
        stats = {"loss/vae": float(vae_loss.detach()), "loss/critic": float(critic_loss.detach())}
        pairs = [(self.q1, self.q1_target), (self.q2, self.q2_target)]
        if self.actor is not None:
            # Perturbation model: maximise Q1 of the perturbed VAE samples.
            with torch.no_grad():
                sampled = self.vae.decode(obs)
            actor_loss = -self.q1(torch.cat([obs, self.actor(obs, sampled)], -1)).mean()
            opt["actor"].zero_grad()
            actor_loss.backward()
            opt["actor"].step()
            pairs.append((self.actor, self.actor_target))
            stats["loss/actor"] = float(actor_loss.detach())
        polyak_update(pairs, self.cfg.polyak)
        return stats
