"""Implicit Q-Learning (Kostrikov, Nair and Levine 2022) for the robomimic tasks.

    L_V  = E[ |tau - 1(Q'(s,a) - V(s) < 0)| (Q'(s,a) - V(s))^2 ]          (expectile tau)
    L_Q  = E[ (r + gamma (1 - d) V(s') - Q_i(s,a))^2 ],  i = 1, 2
    L_pi = -E[ min(exp((Q'(s,a) - V(s)) / beta), 100) log pi(a|s) ]         (advantage-weighted BC)

Q' = min of the two target Q networks, Polyak-averaged. Defaults are robomimic 0.3's for
low-dimensional data (its iql.json): lr 1e-4 for Q, V and the policy, tau 0.9 (robomimic's
vf_quantile), beta 1, target rate 0.01, batch 100, 300-400 MLPs; the policy is a Gaussian
whose state-dependent std is a softplus scaled to start near 0.3, its last layer initialised
within +-0.001, acting with the mean; departing from robomimic, the std has a floor
(`min_std`, 0.05) for the exactly repeated action entries of scripted demonstrations. (The paper's locomotion settings were tau 0.7, 1/beta 3,
lr 3e-4, batch 256.) Observations are vectors ([z, proprio] for robosuite); when their encoder
learns (`b["obs"]` carries its gradient), only L_Q reaches it. `act` takes arrays or tensors
(converted on the networks' device) and returns arrays on the CPU.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Annotated

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from qsgf.config import MAX_STEPS, NonEmpty, Range
from qsgf.devices import module_device
from qsgf.rl.nets import HIDDEN, LEARNING_RATE, adam, mlp, polyak_update


@dataclass
class IQLConfig:
    steps: Annotated[int, Range(ge=1, le=MAX_STEPS)] = 100_000  # gradient steps
    batch_size: Annotated[int, Range(ge=1, le=65_536)] = 100
    lr: Annotated[float, LEARNING_RATE] = 1e-4
    gamma: Annotated[float, Range(ge=0, le=1)] = 0.99
    expectile: Annotated[float, Range(gt=0, le=1)] = 0.9
    beta: Annotated[float, Range(gt=0)] = 1.0  # advantage temperature: weights exp(A / beta)
    polyak: Annotated[float, Range(gt=0, le=1)] = 0.01
    hidden: Annotated[tuple[int, ...], NonEmpty(), HIDDEN] = (300, 400)
    init_std: Annotated[float, Range(gt=0)] = 0.3
    # Floor of the policy's std. Scripted demonstrations repeat some action entries exactly
    # (Lift's rotation commands are all 0, the gripper's exactly +-1): without a floor their
    # std collapses towards 0 and their 1/sigma^2-scaled errors swamp the policy's gradients.
    min_std: Annotated[float, Range(ge=0)] = 0.05
    seed: Annotated[int, Range(ge=0, le=2**32 - 1)] = 0  # numpy's and torch's seeds


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """E[|tau - 1(diff < 0)| diff^2] with diff = target - prediction."""
    weight = torch.where(diff < 0, 1 - expectile, expectile)
    return (weight * diff**2).mean()


class GaussianPolicy(nn.Module):
    """pi(a | s) = N(mu(s), sigma(s)) with sigma = softplus(.) * init_std / softplus(0) + min_std."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], init_std: float, min_std: float):
        super().__init__()
        self.net = mlp([obs_dim, *hidden, 2 * act_dim])
        last = self.net[-1]
        nn.init.uniform_(last.weight, -1e-3, 1e-3)
        nn.init.uniform_(last.bias, -1e-3, 1e-3)
        self.std_scale, self.min_std = init_std / math.log(2.0), min_std

    def forward(self, obs: torch.Tensor) -> torch.distributions.Normal:
        mean, raw_std = self.net(obs).chunk(2, -1)
        return torch.distributions.Normal(mean, F.softplus(raw_std) * self.std_scale + self.min_std)


class IQL(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, cfg: IQLConfig):
        super().__init__()
        self.cfg = cfg
        h = list(cfg.hidden)
        self.q1, self.q2 = mlp([obs_dim + act_dim, *h, 1]), mlp([obs_dim + act_dim, *h, 1])
        self.q1_target, self.q2_target = copy.deepcopy(self.q1).requires_grad_(False), copy.deepcopy(self.q2).requires_grad_(False)
        self.v = mlp([obs_dim, *h, 1])
        self.policy = GaussianPolicy(obs_dim, act_dim, cfg.hidden, cfg.init_std, cfg.min_std)
        self.q_opt = adam([*self.q1.parameters(), *self.q2.parameters()], cfg.lr)
        self.v_opt = adam(self.v.parameters(), cfg.lr)
        self.pi_opt = adam(self.policy.parameters(), cfg.lr)
        self.optimizers = {"q": self.q_opt, "v": self.v_opt, "policy": self.pi_opt}

    def act(self, obs: np.ndarray | torch.Tensor) -> np.ndarray:
        with torch.no_grad():
            o = torch.as_tensor(obs, dtype=torch.float32, device=module_device(self))
            return self.policy(o).mean.clamp(-1, 1).cpu().numpy()

    def update(self, b: dict[str, torch.Tensor], encoder_loss: torch.Tensor | None = None) -> dict[str, float]:
        """One gradient step on batch `b`; `encoder_loss` (an encoder's own, CURL's) is added to
        L_Q, the one loss whose gradient reaches the encoder."""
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
        (q_loss if encoder_loss is None else q_loss + encoder_loss).backward()
        self.q_opt.step()
        # Policy: advantage-weighted regression.
        with torch.no_grad():
            weight = torch.exp((q_target - v.detach()) / self.cfg.beta).clamp(max=100.0)
        pi_loss = -(weight * self.policy(obs).log_prob(act).sum(-1)).mean()
        self.pi_opt.zero_grad()
        pi_loss.backward()
        self.pi_opt.step()
        polyak_update(((self.q1, self.q1_target), (self.q2, self.q2_target)), self.cfg.polyak)
        return {"loss/v": float(v_loss.detach()), "loss/q": float(q_loss.detach()), "loss/policy": float(pi_loss.detach())}
