"""The RL algorithms by name (robomimic's habit: one registry, so that configs name them).
Each entry says which config section it takes, how one seed of it trains and how its policy
is read back from a checkpoint (`qsgf eval`):

- BCQ, IQL, IRIS learn offline from a dataset's transitions (the loop of qsgf.rl.offline) and
  are rolled out in the simulator every `eval.every` gradient steps; the best evaluation's
  policy is kept, and evaluated again on fresh episodes when `eval.best_episodes` asks;
- DAPG behaviour-clones the dataset's episodes, then runs PPO with the demonstration term in
  the simulator (qsgf.rl.dapg).

An algorithm of another package joins by one entry point in the group "qsgf.algorithms"
(qsgf.plugins; `name = "module:ALGORITHM"`, an `Algorithm`): `qsgf train-rl` then takes
`algorithm = "name"` and its `[name]` section, as it takes the ones here (qsgf.rl.config builds
RLConfig from this registry).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from qsgf import config as config_io
from qsgf.atomic import RL_CHECKPOINT, load_checkpoint
from qsgf.plugins import plugins
from qsgf.progress import Progress
from qsgf.rl import bcq, dapg, iql, iris
from qsgf.rl.latent_env import rollout_success
from qsgf.rl.offline import StatePolicy, fit_offline
from qsgf.rl.offline_data import Transitions
from qsgf.rl.state import ObservationState


@dataclass(frozen=True)
class SeedRun:
    """What one seed's training needs: its config section (with the seed), the encoded
    episodes, its folder, the scene encoder, a factory of evaluation envs, the evaluation, and
    the device the networks learn on (the encoder's)."""

    config: object
    episodes: list[dict]
    out: os.PathLike
    encoder: object
    make_env: Callable[[int], object]
    eval_episodes: int
    eval_every: int
    seed: int
    progress: Progress  # qsgf.progress: a bar, nothing, or a cell's label for periodic lines
    device: torch.device = torch.device("cpu")
    best_episodes: int = 0  # fresh episodes for the best-evaluated checkpoint of an offline run (0: none)
    # DAPG's envs simulated together: (num_envs, seed) -> a vector env (qsgf.rl.dapg.train); None: make_env each
    make_vector_env: Callable[[int, int], object] | None = None
    log_every: int = 100  # gradient steps between the losses' TensorBoard scalars


@dataclass(frozen=True)
class Algorithm:
    config: type  # its config dataclass: RLConfig's section of the same name
    train_seed: Callable[[str, SeedRun], tuple[dict, list[dict]]]  # -> (final evaluation, curve of {"steps", "success_rate"})
    load_policy: Callable[[dict, ObservationState], object]  # (checkpoint, state) -> policy with act(obs)
    steps: str  # what the curve's steps count


def _train_offline_seed(name: str, run: SeedRun) -> tuple[dict, list[dict]]:
    env = run.make_env(50_000 + run.seed)
    try:
        r = train_offline(
            name,
            run.config,
            Transitions.from_episodes(run.episodes),
            run.out,
            encoder=run.encoder,
            evaluate=lambda agent: rollout_success(agent, env, run.eval_episodes, run.seed, run.progress),
            eval_every=run.eval_every,
            checkpoint_every=run.eval_every,
            progress=run.progress,
            device=run.device,
            log_every=run.log_every,
        )
        final = {**r["curve"][-1], "best": r["best"]}
        if run.best_episodes:
            # The best of several evaluations is an optimistic estimate of that checkpoint (it was
            # chosen on those episodes); evaluated again on episodes none of them used, it is not.
            stored = load_checkpoint(Path(run.out) / "best.pt", "best checkpoint", (RL_CHECKPOINT,))
            policy = _offline_policy(name)(stored, ObservationState(stored["obs_dim"], run.encoder).to(run.device))
            final["selected"] = {
                "gradient_steps": stored["step"],
                **rollout_success(policy, env, run.best_episodes, run.seed, run.progress, stream="selected"),
            }
    finally:
        env.close()
    return final, [{"steps": c["gradient_steps"], "success_rate": c["success_rate"]} for c in r["curve"]]


def _offline_policy(name: str) -> Callable[[dict, ObservationState], object]:
    def load(stored: dict, state: ObservationState) -> StatePolicy:
        spec = ALGORITHMS[name]
        agent = _AGENTS[name](state.dim, stored["act_dim"], config_io.from_dict(spec.config, stored["config"])).to(state.device)
        agent.load_state_dict(stored["agent"])
        state.load_state_dict(stored["state"])  # the encoder as trained, if it learnt
        return StatePolicy(agent, state)

    return load


def _train_dapg_seed(name: str, run: SeedRun) -> tuple[dict, list[dict]]:
    demos = (np.concatenate([e["obs"][:-1] for e in run.episodes]), np.concatenate([e["actions"] for e in run.episodes]))
    r = dapg.train(
        run.config,
        run.make_env,
        run.out,
        demos,
        progress=run.progress,
        encoder=run.encoder,
        device=run.device,
        make_vector_env=run.make_vector_env,
    )
    if run.make_vector_env is not None:
        env = run.make_vector_env(dapg.eval_env_count(run.config, run.eval_episodes), 50_000 + run.seed)
    else:
        env = run.make_env(50_000 + run.seed)
    try:
        final = rollout_success(r["agent"], env, run.eval_episodes, run.seed, run.progress)
    finally:
        env.close()
    if r["curve"] and r["curve"][0]["env_steps"] == 0:
        final["warm_start"] = r["curve"][0]["success_rate"]  # behaviour cloning alone, before PPO
    return final, [{"steps": c["env_steps"], "success_rate": c["success_rate"]} for c in r["curve"]]


def _dapg_policy(stored: dict, state: ObservationState) -> dapg.Agent:
    c = dapg.DAPGConfig(**stored["config"])
    agent = dapg.Agent(state, stored["act_dim"], c.hidden, c.init_log_std).to(state.device)
    agent.load_state_dict(stored["agent"])
    return agent


# The offline agents, built as Agent(state_dim, act_dim, config).
_AGENTS = {"bcq": bcq.BCQ, "iql": iql.IQL, "iris": iris.IRIS}

ALGORITHMS: dict[str, Algorithm] = {
    "dapg": Algorithm(dapg.DAPGConfig, _train_dapg_seed, _dapg_policy, "env steps"),
    "bcq": Algorithm(bcq.BCQConfig, _train_offline_seed, _offline_policy("bcq"), "gradient steps"),
    "iql": Algorithm(iql.IQLConfig, _train_offline_seed, _offline_policy("iql"), "gradient steps"),
    "iris": Algorithm(iris.IRISConfig, _train_offline_seed, _offline_policy("iris"), "gradient steps"),
}


ALGORITHMS.update(plugins("qsgf.algorithms", Algorithm, ALGORITHMS))


def algorithm(name: str) -> Algorithm:
    if name not in ALGORITHMS:
        raise ValueError(f"algorithm must be one of {sorted(ALGORITHMS)}, got {name!r}")
    return ALGORITHMS[name]


def config_for(name: str, values: dict | None = None):
    """The config of algorithm `name` with `values` over its defaults."""
    return config_io.from_dict(algorithm(name).config, values or {}, name)


def train_offline(name: str, cfg, data: Transitions, out: str | os.PathLike, **options) -> dict:
    """`qsgf.rl.offline.fit_offline` for the offline algorithm `name` (bcq, iql, iris)."""
    if name not in _AGENTS:
        raise ValueError(f"offline algorithm must be one of {sorted(_AGENTS)}, got {name!r}")
    return fit_offline(name, _AGENTS[name], cfg, data, out, **options)
