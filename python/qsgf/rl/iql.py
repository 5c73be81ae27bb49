"""Implicit Q-Learning (Kostrikov, Nair and Levine 2022) for the robomimic tasks.

    L_V  = E[ |tau - 1(Q'(s,a) - V(s) < 0)| (Q'(s,a) - V(s))^2 ]          (expectile tau)
    L_Q  = E[ (r + gamma (1 - d) V(s') - Q_i(s,a))^2 ],  i = 1, 2
    L_pi = -E[ min(exp(beta (Q'(s,a) - V(s))), 100) log pi(a|s) ]           (advantage-weighted BC)

Q' = min of the two target Q networks, Polyak-averaged. Defaults from the paper's locomotion
settings (tau 0.7, beta 3, lr 3e-4, batch 256, 256x256 MLPs). The policy is a Gaussian with a
tanh-bounded mean; acting uses the mean. Observations are vectors ([z, proprio] for robosuite);
when their encoder learns (`b["obs"]` carries its gradient), only L_Q reaches it.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn



@dataclass
class IQLConfig:
    steps: int = 100_000  # gradient steps
    batch_size: int = 256
    lr: float = 3e-4
    gamma: float = 0.99
    expectile: float = 0.7
    temperature: float = 3.0
    polyak: float = 0.005
    hidden: tuple[int, ...] = (256, 256)
    seed: int = 0


def mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """E[|tau - 1(diff < 0)| diff^2] with diff = target - prediction."""
    weight = torch.where(diff < 0, 1 - expectile, expectile)
    return (weight * diff**2).mean()


class IQL(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, cfg: IQLConfig):
        super().__init__()
        self.cfg = cfg
        h = list(cfg.hidden)
        self.q1, self.q2 = mlp([obs_dim + act_dim, *h, 1]), mlp([obs_dim + act_dim, *h, 1])
        self.q1_target, self.q2_target = copy.deepcopy(self.q1).requires_grad_(False), copy.deepcopy(self.q2).requires_grad_(False)
        self.v = mlp([obs_dim, *h, 1])
        self.policy = mlp([obs_dim, *h, act_dim])
        self.log_std = nn.Parameter(torch.zeros(act_dim))
        self.q_opt = torch.optim.Adam([*self.q1.parameters(), *self.q2.parameters()], lr=cfg.lr)
        self.v_opt = torch.optim.Adam(self.v.parameters(), lr=cfg.lr)
        self.pi_opt = torch.optim.Adam([*self.policy.parameters(), self.log_std], lr=cfg.lr)
        self.optimizers = {"q": self.q_opt, "v": self.v_opt, "policy": self.pi_opt}

    def dist(self, obs: torch.Tensor) -> torch.distributions.Normal:
        return torch.distributions.Normal(torch.tanh(self.policy(obs)), self.log_std.clamp(-5, 2).exp())

    def act(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return torch.tanh(self.policy(torch.as_tensor(obs, dtype=torch.float32))).numpy()

    def update(self, b: dict[str, torch.Tensor]) -> dict[str, float]:
        obs_grad, act, rew, nxt, done = b["obs"], b["actions"], b["rewards"], b["next_obs"], b["dones"]
        obs = obs_grad.detach()
        sa = torch.cat([obs, act], -1)
        with torch.no_grad():
            q_target = torch.min(self.q1_target(sa), self.q2_target(sa)).squeeze(-1)
        # Value: expectile regression towards the target Q.
        v = self.v(obs).squeeze(-1)
        v_loss = expectile_loss(q_target - v, self.cfg.expectile)
        self.v_opt.zero_grad()
        v_loss.backward()
        self.v_opt.step()
        # Q: one-step backup through V(s'), no action maximisation.
        with torch.no_grad():
            backup = rew + self.cfg.gamma * (1 - done) * self.v(nxt).squeeze(-1)
        sa_grad = torch.cat([obs_grad, act], -1)
        q_loss = ((self.q1(sa_grad).squeeze(-1) - backup) ** 2).mean() + ((self.q2(sa_grad).squeeze(-1) - backup) ** 2).mean()
        self.q_opt.zero_grad()
        q_loss.backward()
        self.q_opt.step()
        # Policy: advantage-weighted regression.
        with torch.no_grad():
            weight = torch.exp(self.cfg.temperature * (q_target - v.detach())).clamp(max=100.0)
        pi_loss = -(weight * self.dist(obs).log_prob(act).sum(-1)).mean()
        self.pi_opt.zero_grad()
        pi_loss.backward()
        self.pi_opt.step()
        with torch.no_grad():
            for net, target in ((self.q1, self.q1_target), (self.q2, self.q2_target)):
                for p, tp in zip(net.parameters(), target.parameters()):
                    tp.lerp_(p, self.cfg.polyak)
        return {"loss/v": float(v_loss.detach()), "loss/q": float(q_loss.detach()), "loss/policy": float(pi_loss.detach())}
