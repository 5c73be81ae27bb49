"""DAPG for the ManiSkill tasks: behaviour cloning on demonstrations, then PPO with a
demonstration term that decays over iterations.

The paper cites Rajeswaran et al. (natural policy gradient, demonstration samples added with a
decaying advantage weight). This file implements ManiSkill2-Learn's "DAPG", the one the
paper's ManiSkill2 setting ran with: PPO's clipped objective plus lambda_k * NLL of the
demonstrated actions, lambda_k = demo_coef * demo_decay^k at iteration k (the same decaying
demonstration term on a first-order optimiser; NPG's conjugate-gradient step buys little with
small networks and costs a Fisher solve per iteration).

Read top to bottom: config, networks, behaviour cloning, the PPO loop with the demonstration
term (evaluated by `qsgf.rl.latent_env.rollout_success`). Observations are vectors: for ManiSkill they
are [encoder input, proprio] from `qsgf.rl.latent_env.latent_env`, mapped to [z, proprio] by the agent's
`ObservationState` (so a fine-tuned encoder learns through the PPO loss); any gymnasium env with
a Box observation works (tests use qsgf.rl.toy). The envs are one simulator each
(`vector_envs`) or, for ManiSkill on a GPU, one simulation of them all
(`qsgf.rl.latent_env.LatentVectorEnv`, `simulation`). A run checkpoints after every iteration
and resumes from it (environments restart their episodes).

The agent, the rollout buffers and the demonstrations live on the run's device; observations
from the simulator are converted there and actions go back to it as arrays on the CPU. Random
draws that pick minibatches and demonstration rows stay on the CPU's generator, so they are the
same on every device.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Callable, Literal

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from qsgf.atomic import RL_CHECKPOINT, atomic_save, load_checkpoint
from qsgf.config import MAX_STEPS, NonEmpty, Range
from qsgf.devices import resolve_device
from qsgf.progress import bar as progress_bar
from qsgf.rl.latent_env import rollout_success
from qsgf.rl.nets import HIDDEN, LEARNING_RATE, mlp
from qsgf.rl.state import ObservationState
from qsgf.runs import check_same_run, tensorboard, write_curve


@dataclass
class DAPGConfig:
    total_steps: Annotated[int, Range(ge=1, le=MAX_STEPS)] = 100_000  # environment steps, all envs together
    # Envs simulated at once: ManiSkill3's batched GPU simulation runs thousands, one simulator each per-env.
    num_envs: Annotated[int, Range(ge=1, le=4096)] = 2
    rollout_steps: Annotated[int, Range(ge=1, le=MAX_STEPS)] = 200  # per env and iteration
    gamma: Annotated[float, Range(ge=0, le=1)] = 0.95
    gae_lambda: Annotated[float, Range(ge=0, le=1)] = 0.95
    clip: Annotated[float, Range(gt=0)] = 0.2
    lr: Annotated[float, LEARNING_RATE] = 3e-4
    update_epochs: Annotated[int, Range(ge=1, le=MAX_STEPS)] = 10
    minibatches: Annotated[int, Range(ge=1, le=1_000_000)] = 4
    vf_coef: Annotated[float, Range(ge=0)] = 0.5
    ent_coef: Annotated[float, Range(ge=0)] = 0.0
    max_grad_norm: Annotated[float, Range(gt=0)] = 0.5
    demo_coef: Annotated[float, Range(ge=0)] = 0.1  # lambda_0
    demo_decay: Annotated[float, Range(ge=0, le=1)] = 0.995  # lambda_{k+1} = demo_decay * lambda_k
    bc_epochs: Annotated[int, Range(ge=0, le=MAX_STEPS)] = 50  # behaviour-cloning warm start on the demonstrations
    bc_lr: Annotated[float, LEARNING_RATE] = 1e-3
    bc_batch: Annotated[int, Range(ge=1, le=10_000_000)] = 256
    hidden: Annotated[tuple[int, ...], NonEmpty(), HIDDEN] = (256, 256)
    # log of the policy's initial std: actions are in [-1, 1], so std e^2 = 7.4 already covers
    # them many times over, and e^-20 = 2e-9 explores nothing.
    init_log_std: Annotated[float, Range(ge=-20, le=2)] = -0.5
    seed: Annotated[int, Range(ge=0, le=2**32 - 1)] = 0  # numpy's and torch's seeds
    eval_every: Annotated[int, Range(ge=1)] = 5  # iterations
    eval_episodes: Annotated[int, Range(ge=0)] = 10  # 0: no evaluation
    async_envs: bool = False  # one process per env (gymnasium AsyncVectorEnv)
    # How the envs are simulated: "batched" = all num_envs in one simulation on the run's device
    # (ManiSkill3's GPU simulation and batched cameras; on the CPU it simulates one env),
    # "per-env" = one simulator per env (in this process, or one process each with async_envs),
    # "auto" = batched for ManiSkill tasks on a CUDA device, per-env otherwise.
    simulation: Literal["auto", "batched", "per-env"] = "auto"


def eval_env_count(cfg: DAPGConfig, episodes: int) -> int:
    """Envs of a batched evaluation over `episodes` episodes: one per episode, up to num_envs."""
    return max(1, min(cfg.num_envs, episodes))


def demo_weight(cfg: DAPGConfig, iteration: int) -> float:
    """lambda_k of the demonstration NLL at PPO iteration k."""
    return cfg.demo_coef * cfg.demo_decay**iteration


class Agent(nn.Module):
    """Gaussian policy (state-independent log std) and a value function, separate MLPs, over
    the state of `qsgf.rl.state.ObservationState` (the observation's z, standardised)."""

    def __init__(self, state: ObservationState, act_dim: int, hidden: tuple[int, ...], init_log_std: float):
        super().__init__()
        self.state = state
        self.actor = mlp([state.dim, *hidden, act_dim], nn.Tanh, out_gain=0.01)
        self.critic = mlp([state.dim, *hidden, 1], nn.Tanh, out_gain=1.0)
        self.log_std = nn.Parameter(torch.full((act_dim,), init_log_std))

    def policy(self, state: torch.Tensor) -> torch.distributions.Normal:
        return torch.distributions.Normal(self.actor(state), self.log_std.exp())

    def dist(self, obs: torch.Tensor) -> torch.distributions.Normal:
        return self.policy(self.state(obs))

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(self.state(obs)).squeeze(-1)

    def act(self, obs: np.ndarray | torch.Tensor, deterministic: bool = True) -> np.ndarray:
        with torch.no_grad():
            d = self.dist(torch.as_tensor(obs, dtype=torch.float32, device=self.log_std.device))
            return (d.mean if deterministic else d.sample()).cpu().numpy()


def behaviour_cloning(agent: Agent, demo_obs: torch.Tensor, demo_act: torch.Tensor, cfg: DAPGConfig) -> list[float]:
    """Warm start: maximise the likelihood of the demonstrated actions (mean and log std); the
    encoder, if it learns, starts learning with PPO."""
    opt = torch.optim.Adam(list(agent.actor.parameters()) + [agent.log_std], lr=cfg.bc_lr)
    device = agent.log_std.device
    demo_states = torch.from_numpy(agent.state.states(demo_obs.cpu().numpy())).to(device)
    demo_act = demo_act.to(device)
    g = torch.Generator().manual_seed(cfg.seed)
    losses = []
    for _ in range(cfg.bc_epochs):
        perm = torch.randperm(len(demo_obs), generator=g).to(device)
        total = 0.0
        for i in range(0, len(perm), cfg.bc_batch):
            idx = perm[i : i + cfg.bc_batch]
            loss = -agent.policy(demo_states[idx]).log_prob(demo_act[idx]).sum(-1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        losses.append(total / len(perm))
    return losses


def vector_envs(fns: list[Callable[[], gym.Env]], asynchronous: bool = False) -> gym.vector.VectorEnv:
    """The vectorised envs, resetting in the step that ends an episode (gymnasium's same-step
    autoreset): every step then returns a real transition. Under gymnasium 1.x's default
    (next-step) mode the step after an episode's end only resets, and a rollout would record
    that reset as one spurious transition per episode."""
    mode = gym.vector.AutoresetMode.SAME_STEP
    return gym.vector.AsyncVectorEnv(fns, autoreset_mode=mode) if asynchronous else gym.vector.SyncVectorEnv(fns, autoreset_mode=mode)


def rollout(
    envs: gym.vector.VectorEnv, agent: Agent, steps: int, next_obs: torch.Tensor, next_done: torch.Tensor
) -> dict[str, torch.Tensor]:
    """`steps` steps of every env with actions sampled from `agent`'s policy: buffers (steps,
    num_envs, ...) of obs, actions, logp, rewards, values and dones (dones[t]: obs[t] starts
    an episode after one ended), and the next_obs / next_done to continue from, all on the
    device of `next_obs` (the agent's)."""
    n = envs.num_envs
    low, high = envs.single_action_space.low, envs.single_action_space.high
    device = next_obs.device
    buf = {
        "obs": torch.zeros(steps, n, envs.single_observation_space.shape[0], device=device),
        "actions": torch.zeros(steps, n, envs.single_action_space.shape[0], device=device),
        **{k: torch.zeros(steps, n, device=device) for k in ("logp", "rewards", "dones", "values")},
    }
    for t in range(steps):
        buf["obs"][t], buf["dones"][t] = next_obs, next_done
        with torch.no_grad():
            d = agent.dist(next_obs)
            action = d.sample()
            buf["logp"][t], buf["values"][t] = d.log_prob(action).sum(-1), agent.value(next_obs)
        buf["actions"][t] = action
        o, r, term, trunc, _ = envs.step(np.clip(action.cpu().numpy(), low, high))
        buf["rewards"][t] = torch.as_tensor(r, dtype=torch.float32, device=device)
        next_obs = torch.as_tensor(o, dtype=torch.float32, device=device)
        next_done = torch.as_tensor(np.logical_or(term, trunc), dtype=torch.float32, device=device)
    return {**buf, "next_obs": next_obs, "next_done": next_done}


def train(
    cfg: DAPGConfig,
    make_env: Callable[[int], gym.Env],
    out: str | os.PathLike,
    demos: tuple[np.ndarray, np.ndarray] | None = None,
    progress: bool = True,
    encoder: nn.Module | None = None,
    device: str | torch.device = "cpu",
    make_vector_env: Callable[[int, int], gym.vector.VectorEnv] | None = None,
) -> dict:
    """Train (or resume) a run in `out`; `demos` = (observations (N, obs_dim), actions (N, act_dim)).
    The envs are `make_env(seed)` each, or `make_vector_env(num_envs, seed)` when given: envs
    simulated together (qsgf.rl.latent_env.LatentVectorEnv), which also evaluate, as many at
    once as there are evaluation episodes, up to num_envs.
    Observations are [encoder input, proprio] for `encoder` (a qsgf.rl.encoders scene encoder,
    which learns with the policy at its own `lr` when that is > 0), or states already (None).
    Writes out/checkpoint.pt, out/curve.csv (env steps, success rate, return) and TensorBoard.
    The agent learns on `device` (a qsgf.devices spec), initialised on the CPU and then moved."""
    device = resolve_device(device)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    if make_vector_env is not None:
        envs = make_vector_env(cfg.num_envs, cfg.seed * 1000)
        eval_env = make_vector_env(eval_env_count(cfg, cfg.eval_episodes), 10_000 + cfg.seed)
    else:
        envs = vector_envs([(lambda i=i: make_env(cfg.seed * 1000 + i)) for i in range(cfg.num_envs)], cfg.async_envs)
        eval_env = make_env(10_000 + cfg.seed)  # created once: simulators are slow to start
    obs_dim = envs.single_observation_space.shape[0]
    act_dim = envs.single_action_space.shape[0]
    state = ObservationState(obs_dim, encoder)
    agent = Agent(state, act_dim, cfg.hidden, cfg.init_log_std).to(device)  # moves `state` with it
    groups = [{"params": [p for n, p in agent.named_parameters() if not n.startswith("state.")]}]
    if state.trainable_parameters():
        groups.append({"params": state.trainable_parameters(), "lr": state.lr})
    optimiser = torch.optim.Adam(groups, lr=cfg.lr, eps=1e-5)
    # An encoder trained by a loss of its own during RL (CURL's contrastive loss) adds it to
    # every minibatch's; its augmentation draws come from (seed, iteration, minibatch).
    auxiliary = getattr(encoder, "auxiliary_loss", None) if state.trainable_parameters() else None
    demo_obs = torch.as_tensor(demos[0], dtype=torch.float32, device=device) if demos is not None else None
    demo_act = torch.as_tensor(demos[1], dtype=torch.float32, device=device) if demos is not None else None

    ckpt = out / "checkpoint.pt"
    iteration, global_step, curve, bc_losses = 0, 0, [], []
    if ckpt.exists():
        stored = load_checkpoint(ckpt, "resume checkpoint", (RL_CHECKPOINT,))
        # How long it trains and how its envs are simulated may change on resume.
        free = {"total_steps": 0, "simulation": "", "async_envs": False}
        check_same_run({**stored["config"], **free}, {**asdict(cfg), **free}, ckpt, "DAPG config")
        agent.load_state_dict(stored["agent"])
        optimiser.load_state_dict(stored["optimizer"])
        iteration, global_step, curve, bc_losses = stored["iteration"], stored["global_step"], stored["curve"], stored["bc_losses"]
    else:
        if demo_obs is not None:
            state.fit(demos[0])  # standardisation from the demonstrations, fixed afterwards
            if cfg.bc_epochs:
                bc_losses = behaviour_cloning(agent, demo_obs, demo_act, cfg)
        if cfg.eval_episodes > 0:
            curve.append({"env_steps": 0, "iteration": 0, **rollout_success(agent, eval_env, cfg.eval_episodes, cfg.seed, progress)})

    def checkpoint() -> None:
        atomic_save(
            {
                "agent": agent.state_dict(),
                "optimizer": optimiser.state_dict(),
                "iteration": iteration,
                "global_step": global_step,
                "curve": curve,
                "bc_losses": bc_losses,
                "config": asdict(cfg),
                "obs_dim": obs_dim,
                "act_dim": act_dim,
            },
            ckpt,
            RL_CHECKPOINT,
        )

    tb = tensorboard(out)
    batch = cfg.num_envs * cfg.rollout_steps
    iterations = max(1, cfg.total_steps // batch)
    bar = progress_bar(iterations, "dapg", progress, initial=iteration, unit="iteration")
    next_obs, _ = envs.reset(seed=cfg.seed * 1000 + iteration)
    next_obs = torch.as_tensor(next_obs, dtype=torch.float32, device=device)
    next_done = torch.zeros(cfg.num_envs, device=device)
    t0 = time.perf_counter()
    steps_at_start = global_step
    while iteration < iterations:
        r = rollout(envs, agent, cfg.rollout_steps, next_obs, next_done)
        obs_buf, act_buf, logp_buf, rew_buf, done_buf, val_buf = (r[k] for k in ("obs", "actions", "logp", "rewards", "dones", "values"))
        next_obs, next_done = r["next_obs"], r["next_done"]
        global_step += cfg.num_envs * cfg.rollout_steps
        # Generalised advantage estimation (episodes that time out are bootstrapped as ended).
        with torch.no_grad():
            next_value = agent.value(next_obs)
            adv = torch.zeros_like(rew_buf)
            last = torch.zeros(cfg.num_envs, device=device)
            for t in reversed(range(cfg.rollout_steps)):
                nonterminal = 1.0 - (next_done if t == cfg.rollout_steps - 1 else done_buf[t + 1])
                nv = next_value if t == cfg.rollout_steps - 1 else val_buf[t + 1]
                delta = rew_buf[t] + cfg.gamma * nv * nonterminal - val_buf[t]
                last = delta + cfg.gamma * cfg.gae_lambda * nonterminal * last
                adv[t] = last
            returns = adv + val_buf
        b_obs, b_act = obs_buf.reshape(-1, obs_dim), act_buf.reshape(-1, act_dim)
        b_logp, b_adv, b_ret = logp_buf.reshape(-1), adv.reshape(-1), returns.reshape(-1)
        # PPO epochs with the decaying demonstration term.
        lam = demo_weight(cfg, iteration)
        mb = batch // cfg.minibatches
        stats = []
        for _ in range(cfg.update_epochs):
            perm = torch.randperm(batch).to(device)
            for i in range(0, batch, mb):
                idx = perm[i : i + mb]
                s = agent.state(b_obs[idx])
                d = agent.policy(s)
                logp = d.log_prob(b_act[idx]).sum(-1)
                ratio = (logp - b_logp[idx]).exp()
                a = b_adv[idx]
                a = (a - a.mean()) / (a.std() + 1e-8)
                pg_loss = torch.max(-a * ratio, -a * ratio.clamp(1 - cfg.clip, 1 + cfg.clip)).mean()
                v_loss = 0.5 * ((agent.critic(s).squeeze(-1) - b_ret[idx]) ** 2).mean()
                loss = pg_loss + cfg.vf_coef * v_loss - cfg.ent_coef * d.entropy().sum(-1).mean()
                demo_loss = torch.zeros((), device=device)
                if demo_obs is not None and lam > 0:
                    j = torch.randint(len(demo_obs), (mb,)).to(device)
                    demo_loss = -agent.dist(demo_obs[j]).log_prob(demo_act[j]).sum(-1).mean()
                    loss = loss + lam * demo_loss
                if auxiliary is not None:
                    generator = torch.Generator().manual_seed((cfg.seed * 1_000_003 + iteration) * 1009 + i)
                    loss = loss + auxiliary(b_obs[idx][:, : state.split], generator)[0]
                optimiser.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), cfg.max_grad_norm)
                optimiser.step()
                if auxiliary is not None:
                    encoder.after_step()
                stats.append((float(pg_loss.detach()), float(v_loss.detach()), float(demo_loss.detach())))
        iteration += 1
        pg, vl, dl = np.mean(stats, axis=0)
        for k, v in {
            "loss/policy": pg,
            "loss/value": vl,
            "loss/demo_nll": dl,
            "demo_weight": lam,
            "steps_per_s": (global_step - steps_at_start) / (time.perf_counter() - t0),
        }.items():
            tb.add_scalar(k, v, global_step)
        if cfg.eval_episodes > 0 and (iteration % cfg.eval_every == 0 or iteration == iterations):
            curve.append(
                {
                    "env_steps": global_step,
                    "iteration": iteration,
                    **rollout_success(agent, eval_env, cfg.eval_episodes, cfg.seed, progress),
                }
            )
            tb.add_scalar("eval/success_rate", curve[-1]["success_rate"], global_step)
            bar.set_postfix(success=f"{curve[-1]['success_rate']:.2f}")
        checkpoint()
        bar.update(1)
    bar.close()
    envs.close()
    eval_env.close()
    tb.close()
    if curve:
        write_curve(curve, out / "curve.csv")
    return {
        "iterations": iteration,
        "env_steps": global_step,
        "curve": curve,
        "bc_losses": bc_losses,
        "steps_per_s": (global_step - steps_at_start) / max(time.perf_counter() - t0, 1e-9),
        "agent": agent,
    }
