"""The offline training loop of BCQ / IQL / IRIS on `Transitions` (qsgf.rl.algorithms finds
them by name): resumable checkpoints, an evaluation callback for learning curves (success vs
gradient steps), CSV and TensorBoard.

The networks, the observation state and the encoder live on one device; the transitions stay
in host memory (a fine-tuned encoder's observations are whole views, often more than a GPU
holds) and each sampled batch is moved to the device. Actions come back to the CPU as arrays
for the simulator."""

from __future__ import annotations

import os
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from qsgf.atomic import RL_CHECKPOINT, atomic_save, load_checkpoint
from qsgf.devices import resolve_device
from qsgf.progress import bar as progress_bar
from qsgf.rl.offline_data import Transitions
from qsgf.rl.state import ObservationState
from qsgf.runs import check_same_run, tensorboard, write_curve

# Batch entries that are observations; "obs" carries the encoder's gradient, the rest do not.
OBSERVATION_KEYS = ("obs", "next_obs", "goal", "goal_next")


class StatePolicy:
    """An agent trained on states, acting on observations through its `ObservationState`
    (both on one device); actions are arrays on the CPU."""

    def __init__(self, agent, state: ObservationState):
        self.agent, self.state = agent, state

    def act(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.agent.act(self.state(torch.as_tensor(obs, dtype=torch.float32, device=self.state.device)))


def encoder_identity(encoder) -> dict:
    return (
        {}
        if encoder is None
        else {"checkpoint": getattr(encoder, "checkpoint", ""), "lr": float(encoder.lr), "input_dim": encoder.input_dim}
    )


def fit_offline(
    name: str,
    agent_cls: type,
    cfg,
    data: Transitions,
    out: str | os.PathLike,
    encoder=None,
    evaluate: Callable | None = None,
    eval_every: int = 1000,
    checkpoint_every: int = 1000,
    checkpoint_seconds: float = 300.0,
    progress: bool = True,
    device: str | torch.device = "cpu",
    log_every: int = 100,
) -> dict:
    """Train (or resume) the agent `agent_cls(state_dim, act_dim, cfg)`, called `name` in its
    checkpoint, on `data`, whose observations are [encoder input, proprio] for
    `encoder` (a qsgf.rl.encoders scene encoder; None: they are the states already). The agent
    learns on `ObservationState` states; an encoder with `lr` > 0 learns with it, through the
    loss that receives `obs` with its gradient (the critic's), and with its own
    `auxiliary_loss` if it has one (CURL's, on the same batch), which `agent.update(batch,
    encoder_loss)` adds to that loss; an encoder with `augment` (CURL's random shift) has the
    agent learn on augmented observations. A checkpoint is written every `checkpoint_every` steps
    and whenever `checkpoint_seconds` of wall time have passed since the last one, so that a
    killed seed loses minutes, whatever its evaluation schedule; a resumed run continues exactly
    (its generators' states are in the checkpoint). `evaluate(policy) ->
    {"success_rate": ..., ...}` is called every `eval_every` steps and at the end; the policy of
    the best evaluation is kept in `out`/best.pt, as robomimic keeps its best-rollout checkpoint
    by default. Returns the
    policy (acting on observations), the learning curve and the speed in gradient steps per
    second. Everything learns on `device` (a qsgf.devices spec); the networks are
    initialised on the CPU and then moved, so a seed starts from the same weights anywhere."""
    device = resolve_device(device)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    state = ObservationState(data.obs.shape[1], encoder).to(device)
    agent = agent_cls(state.dim, data.actions.shape[1], cfg).to(device)  # its optimisers keep the moved parameters
    policy = StatePolicy(agent, state)
    optimizers = dict(agent.optimizers)
    if state.trainable_parameters():
        optimizers["encoder"] = torch.optim.Adam(state.trainable_parameters(), lr=state.lr)
    rng = np.random.default_rng(cfg.seed)
    step, curve, best = 0, [], None
    ckpt, best_ckpt = out / "checkpoint.pt", out / "best.pt"
    if ckpt.exists():
        stored = load_checkpoint(ckpt, "resume checkpoint", (RL_CHECKPOINT,))
        check_same_run(
            {"algorithm": stored["algorithm"], "encoder": stored["encoder"], **{**stored["config"], "steps": 0}},
            {"algorithm": name, "encoder": encoder_identity(encoder), **{**asdict(cfg), "steps": 0}},
            ckpt,
            "algorithm, config or encoder",
        )
        agent.load_state_dict(stored["agent"])
        state.load_state_dict(stored["state"])
        for k, o in optimizers.items():
            o.load_state_dict(stored["optimizers"][k])
        step, curve, best = stored["step"], stored["curve"], stored.get("best")
        rng.bit_generator.state = stored["rng"]
        torch.set_rng_state(stored["torch_rng"])
        if device.type == "cuda" and "cuda_rng" in stored:  # the prior samples drawn on the GPU
            torch.cuda.set_rng_state(stored["cuda_rng"], device)
    else:
        state.fit(data.obs)

    def policy_state() -> dict:
        """What `qsgf eval` needs to act: the agent, its state (the encoder as trained) and sizes."""
        return {
            "algorithm": name,
            "config": asdict(cfg),
            "encoder": encoder_identity(encoder),
            "agent": agent.state_dict(),
            "state": state.state_dict(),
            "step": step,
            "obs_dim": data.obs.shape[1],
            "act_dim": data.actions.shape[1],
        }

    def checkpoint() -> None:
        cuda_rng = {"cuda_rng": torch.cuda.get_rng_state(device)} if device.type == "cuda" else {}
        atomic_save(
            {
                **cuda_rng,
                **policy_state(),
                "curve": curve,
                "best": best,
                "optimizers": {k: o.state_dict() for k, o in optimizers.items()},
                "rng": rng.bit_generator.state,
                "torch_rng": torch.get_rng_state(),
            },
            ckpt,
            RL_CHECKPOINT,
        )

    auxiliary = getattr(encoder, "auxiliary_loss", None) if "encoder" in optimizers else None
    augment = getattr(encoder, "augment", None) if "encoder" in optimizers else None
    # CURL: the query of its loss is z of the augmented obs, the very z the critic learns on.
    shared_query = auxiliary is not None and augment is not None

    def states(batch: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], torch.Tensor | None]:
        """The batch with its observations mapped to states, and z of "obs" if `shared_query`."""
        mapped, query = {k: v.to(device) for k, v in batch.items()}, None
        for k in OBSERVATION_KEYS:
            if k in batch:
                with torch.set_grad_enabled(k == "obs" and "encoder" in optimizers):
                    if k == "obs" and shared_query:
                        query = encoder.latent(mapped[k][:, : state.split])
                    mapped[k] = state(mapped[k], query if k == "obs" else None)
        return mapped, query

    def augmented(raw: dict[str, torch.Tensor], generator: torch.Generator) -> dict[str, torch.Tensor]:
        """The batch with every observation's encoder input replaced by `augment` of it (CURL's
        random shift: its agents learn on shifted views, and the query is the shift of "obs")."""
        split = state.split
        return {k: torch.cat([augment(v[:, :split], generator), v[:, split:]], 1) if k in OBSERVATION_KEYS else v for k, v in raw.items()}

    tb = tensorboard(out)
    bar = progress_bar(cfg.steps, name, progress, initial=step)
    t0, start = time.perf_counter(), step
    last_checkpoint = t0
    if hasattr(agent, "prepare"):
        agent.prepare(data, state.states)
    while step < cfg.steps:
        raw = agent.sample(data, cfg.batch_size, rng) if hasattr(agent, "sample") else data.sample(cfg.batch_size, rng)
        # Augmentation draws from (seed, step): a resumed run repeats them.
        generator = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
        if "encoder" in optimizers:
            optimizers["encoder"].zero_grad()
        batch, query = states(augmented(raw, generator) if augment is not None else raw)
        encoder_loss, extra = None, {}
        if auxiliary is not None:
            shared = {"query": query} if shared_query else {}
            encoder_loss, extra = auxiliary(raw["obs"][:, : state.split].to(device), generator, **shared)
        # The encoder's own loss joins the critic's: one backward pass through the encoder.
        stats = {**agent.update(batch, encoder_loss), **extra}
        if "encoder" in optimizers:
            optimizers["encoder"].step()
        if auxiliary is not None:
            encoder.after_step()
        step += 1
        bar.update(1)
        if step % log_every == 0:
            for k, v in stats.items():
                tb.add_scalar(k, v, step)
        if evaluate is not None and (step % eval_every == 0 or step == cfg.steps):
            # The rollouts draw from torch's generator (BCQ's prior samples, IQL's policy); forked,
            # they leave the training's draws as they were, so that when and how often a run is
            # evaluated does not change what it learns.
            with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
                result = evaluate(policy)
            curve.append({"gradient_steps": step, **result})
            tb.add_scalar("eval/success_rate", curve[-1]["success_rate"], step)
            if best is None or curve[-1]["success_rate"] > best["success_rate"]:
                # robomimic's default (experiment.save.on_best_rollout_success_rate): keep the
                # policy of the best evaluation so far, the earliest of equals.
                best = {"gradient_steps": step, "success_rate": curve[-1]["success_rate"]}
                atomic_save(policy_state(), best_ckpt, RL_CHECKPOINT)
            bar.set_postfix(success=f"{curve[-1]['success_rate']:.2f}")
        if step % checkpoint_every == 0 or step == cfg.steps or time.perf_counter() - last_checkpoint >= checkpoint_seconds:
            checkpoint()
            last_checkpoint = time.perf_counter()
    bar.close()
    tb.close()
    if curve:
        write_curve(curve, out / "curve.csv")
    return {
        "agent": policy,
        "curve": curve,
        "best": best,  # {"gradient_steps", "success_rate"} of the best evaluation (None without any); its policy in best.pt
        "steps": step,
        "resumed_from": start,
        "steps_per_s": (step - start) / max(time.perf_counter() - t0, 1e-9),
    }
