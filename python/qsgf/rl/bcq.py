"""Batch-Constrained deep Q-learning (Fujimoto, Meger and Precup 2019) for the robomimic tasks.

A conditional VAE G(a | s) models the dataset's actions; a perturbation network xi(s, a)
moves a sampled action by at most phi; twin critics are trained on

    y = r + gamma (1 - d) max_j [lambda min(Q1', Q2') + (1 - lambda) max(Q1', Q2')](s', a_j),
    a_j = a~_j + xi'(s', a~_j),  a~_j ~ G(s'),  j = 1..n

and xi maximises Q1(s, a~ + xi(s, a~)). Acting samples n actions the same way and takes the
one with the highest Q1. Defaults from the paper (phi 0.05, lambda 0.75, lr 1e-3, batch 100,
VAE 750-750 with a latent of 2 x action size, critics and actor 400-300, n = 10).
Actions are in [-1, 1]. When the observation encoder learns (`b["obs"]` carries its gradient),
only the critic loss reaches it (the habit of SAC-AE / DrQ); the VAE and actor see it detached.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from qsgf.rl.iql import mlp


@dataclass
class BCQConfig:
    steps: int = 100_000
    batch_size: int = 100
    lr: float = 1e-3
    gamma: float = 0.99
    polyak: float = 0.005
    phi: float = 0.05
    lmbda: float = 0.75
    samples: int = 10
    vae_hidden: tuple[int, ...] = (750, 750)
    hidden: tuple[int, ...] = (400, 300)
    seed: int = 0


class VAE(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        self.latent = 2 * act_dim
        self.encoder = mlp([obs_dim + act_dim, *hidden, 2 * self.latent])
        self.decoder = mlp([obs_dim + self.latent, *hidden, act_dim])

    def forward(self, obs, act):
        mean, log_std = self.encoder(torch.cat([obs, act], -1)).chunk(2, -1)
        std = log_std.clamp(-4, 15).exp()
        z = mean + std * torch.randn_like(std)
        return self.decode(obs, z), mean, std

    def decode(self, obs, z=None):
        if z is None:  # the paper's clipped prior sample
            z = torch.randn(obs.shape[0], self.latent).clamp(-0.5, 0.5)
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
        self.vae = VAE(obs_dim, act_dim, cfg.vae_hidden)
        self.actor = Perturbation(obs_dim, act_dim, cfg.hidden, cfg.phi)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.q1, self.q2 = mlp([obs_dim + act_dim, *cfg.hidden, 1]), mlp([obs_dim + act_dim, *cfg.hidden, 1])
        self.q1_target, self.q2_target = copy.deepcopy(self.q1).requires_grad_(False), copy.deepcopy(self.q2).requires_grad_(False)
        self.optimizers = {
            "vae": torch.optim.Adam(self.vae.parameters(), lr=cfg.lr),
            "actor": torch.optim.Adam(self.actor.parameters(), lr=cfg.lr),
            "critic": torch.optim.Adam([*self.q1.parameters(), *self.q2.parameters()], lr=cfg.lr),
        }

    def act(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            o = torch.as_tensor(obs, dtype=torch.float32)
            rep = o.repeat_interleave(self.cfg.samples, 0)
            a = self.actor(rep, self.vae.decode(rep))
            q = self.q1(torch.cat([rep, a], -1)).view(len(o), self.cfg.samples)
            best = q.argmax(1)
            return a.view(len(o), self.cfg.samples, -1)[torch.arange(len(o)), best].numpy()

    def update(self, b: dict[str, torch.Tensor]) -> dict[str, float]:
        obs_grad, act, rew, nxt, done = b["obs"], b["actions"], b["rewards"], b["next_obs"], b["dones"]
        obs = obs_grad.detach()
        opt = self.optimizers
        # Generative model of the batch's actions.
        recon, mean, std = self.vae(obs, act)
        kl = -0.5 * (1 + torch.log(std**2) - mean**2 - std**2).mean()
        vae_loss = ((recon - act) ** 2).mean() + 0.5 * kl
        opt["vae"].zero_grad()
        vae_loss.backward()
        opt["vae"].step()
        # Critics: soft clipped double Q over n perturbed samples at s'.
        with torch.no_grad():
            n = self.cfg.samples
            rep = nxt.repeat_interleave(n, 0)
            a_next = self.actor_target(rep, self.vae.decode(rep))
            sa = torch.cat([rep, a_next], -1)
            q1, q2 = self.q1_target(sa), self.q2_target(sa)
            q = self.cfg.lmbda * torch.min(q1, q2) + (1 - self.cfg.lmbda) * torch.max(q1, q2)
            q = q.view(len(obs), n).max(1).values
            y = rew + self.cfg.gamma * (1 - done) * q
        sa = torch.cat([obs_grad, act], -1)
        critic_loss = ((self.q1(sa).squeeze(-1) - y) ** 2).mean() + ((self.q2(sa).squeeze(-1) - y) ** 2).mean()
        opt["critic"].zero_grad()
        critic_loss.backward()
        opt["critic"].step()
        # Perturbation model: maximise Q1 of the perturbed VAE samples.
        with torch.no_grad():
            sampled = self.vae.decode(obs)
        actor_loss = -self.q1(torch.cat([obs, self.actor(obs, sampled)], -1)).mean()
        opt["actor"].zero_grad()
        actor_loss.backward()
        opt["actor"].step()
        with torch.no_grad():
            for net, target in ((self.q1, self.q1_target), (self.q2, self.q2_target), (self.actor, self.actor_target)):
                for p, tp in zip(net.parameters(), target.parameters()):
                    tp.lerp_(p, self.cfg.polyak)
        return {"loss/vae": float(vae_loss.detach()), "loss/critic": float(critic_loss.detach()), "loss/actor": float(actor_loss.detach())}
