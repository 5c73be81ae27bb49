"""A trained agent back from its seed folder (`qsgf.load_policy`) and `qsgf eval`'s rollouts of it."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from qsgf.atomic import RL_CHECKPOINT, load_checkpoint, read_json
from qsgf.data.dataset import check_disjoint
from qsgf.devices import resolve_device
from qsgf.pretrained import model_exists
from qsgf.reset_seeds import evaluation_seeds
from qsgf.rl.algorithms import algorithm
from qsgf.rl.config import RLConfig, dataset_object_dim, make_env
from qsgf.rl.encoders import LOWDIM, load_scene_encoder
from qsgf.rl.latent_env import rollout_success, rollout_success_in_workers
from qsgf.rl.runner import check_seed_inputs, inputs_of


@dataclass
class TrainedPolicy:
    """A train-rl seed's agent with what it acts on (`qsgf.load_policy`): `act(obs)` maps a batch
    of [encoder input, proprio] observations to actions, and `make_env(seed)` builds the
    simulator observed as in training (the encoder's cameras at the data's size and detail)."""

    agent: object
    config: RLConfig
    encoder: object
    obs_dim: int  # the numbers of one observation it learnt from

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Actions for `obs`, N finite observations of `obs_dim` numbers, (N, obs_dim)."""
        values = np.asarray(obs)
        if values.ndim != 2 or values.shape[1] != self.obs_dim:
            raise ValueError(f"obs: the policy acts on (N, {self.obs_dim}) observations, got shape {values.shape}")
        bad = np.argwhere(~np.isfinite(values))
        if len(bad):
            row, column = bad[0]
            raise ValueError(f"obs: observation {row} has a NaN or infinite value at index {column} (of {len(bad)} such values)")
        return self.agent.act(obs)

    def make_env(self, seed: int = 0, render_mode: str | None = None):
        return make_env(self.config, self.encoder, seed, render_mode)


def load_policy(run_dir: str | os.PathLike, device: str | torch.device = "auto", best: bool = False) -> TrainedPolicy:
    """The agent of one seed folder of a `qsgf train-rl` run on `device` (a qsgf.devices spec,
    whatever device trained it); `best`: the policy of its best evaluation (best.pt of an
    offline run) instead of the last."""
    return _load_policy(run_dir, device, best)[0]


def _load_policy(run_dir: str | os.PathLike, device: str | torch.device, best: bool) -> tuple[TrainedPolicy, RLConfig]:
    from qsgf import config as config_io
    from qsgf.rl.state import ObservationState

    run = Path(run_dir)
    cfg_file = run.parent / "config.json"
    ckpt = run / ("best.pt" if best else "checkpoint.pt")
    if best and not ckpt.exists() and (run / "checkpoint.pt").exists() and cfg_file.exists():
        raise FileNotFoundError(
            f"{run} has no best.pt (the policy of an offline run's best evaluation, kept once it has evaluated); leave out best / --best"
        )
    if not ckpt.exists() or not cfg_file.exists():
        raise FileNotFoundError(f"{run} is not a seed folder of a `qsgf train-rl` run (needs {ckpt.name} and ../config.json)")
    stored_cfg = read_json(cfg_file, "RUN: the run's config")
    try:
        cfg = config_io.from_dict(RLConfig, stored_cfg)
    except ValueError as err:
        raise ValueError(f"RUN: {cfg_file}: {err} (the run's config was edited or is damaged)") from None
    for what, path, there in (
        ("dataset", cfg.dataset, Path(cfg.dataset).exists),
        (
            "encoder.checkpoint",
            cfg.encoder.checkpoint if cfg.encoder.method != LOWDIM else "",
            lambda: model_exists(cfg.encoder.checkpoint),
        ),
    ):
        if path and not there():
            where = (
                " (a relative path is read from the folder `qsgf train-rl` ran in: run from there)" if not Path(path).is_absolute() else ""
            )
            raise FileNotFoundError(f"RUN: the run's {what} {path} is not there{where}")
    # the very files it learnt from, by content
    check_seed_inputs(run, inputs_of(cfg), "evaluate it with the dataset and encoder it learnt from, or train it again (qsgf train-rl)")
    device = resolve_device(device)
    stored = load_checkpoint(ckpt, "RUN", (RL_CHECKPOINT,))
    encoder = load_scene_encoder(cfg.encoder, cfg.env.size, cfg.env.size, dataset_object_dim(cfg.dataset), device)
    state = ObservationState(stored["obs_dim"], encoder).to(device)
    check_agent_state(ckpt, stored, state, cfg)
    agent = algorithm(cfg.algorithm).load_policy(stored, state)
    return TrainedPolicy(agent, cfg, encoder, stored["obs_dim"]), cfg


def check_agent_state(ckpt: Path, stored: dict, state, cfg: RLConfig) -> None:
    """Refuses, in one line naming the checkpoint, one whose observation state (normalisation
    and encoder weights) is not that of this seed's encoder: another run's agent put in its place."""
    expected = {k: tuple(v.shape) for k, v in state.state_dict().items()}
    found = {k: tuple(v.shape) for k, v in stored["state"].items()}
    if found == expected:
        return
    on = "a pretrained encoder's z" if any(k.startswith("encoder.") for k in found) else "the state alone"
    differ = sorted(set(found) ^ set(expected)) or sorted(k for k in found if found[k] != expected[k])
    raise ValueError(
        f"checkpoint: {ckpt} is an agent on {on}, not on this seed's encoder ({cfg.encoder.method}, config.json): "
        f"its state differs at {differ[0]}; another run's checkpoint was put in its place"
    )


class EpisodeFrames(gym.Wrapper):
    """Keeps `render()` of every step of the first `episodes` episodes (frames[i] of episode i)."""

    def __init__(self, env: gym.Env, episodes: int):
        super().__init__(env)
        self.frames: list[list[np.ndarray]] = []
        self.episodes = episodes

    def _keep(self) -> None:
        if len(self.frames) <= self.episodes:
            self.frames[-1].append(self.env.render())

    def reset(self, **kwargs):
        out = self.env.reset(**kwargs)
        self.frames.append([])
        self._keep()
        return out

    def step(self, action):
        out = self.env.step(action)
        self._keep()
        return out


def evaluate_checkpoint(
    run_dir: str | os.PathLike,
    episodes: int = 10,
    seed: int = 0,
    device: str | torch.device = "auto",
    best: bool = False,
    video: str | os.PathLike | None = None,
    video_episodes: int = 1,
    workers: int = 1,
) -> dict[str, float]:
    """`qsgf eval RUN/seed_S`: `load_policy` of the seed, rolled out from RL seed `seed`'s
    evaluation reset seeds (checked against the run's training data), with the run's threads;
    `video`: a GIF of the first `video_episodes` episodes as the policy saw them (its input
    views side by side, at the control rate), one after another. `workers` > 1 splits the
    episodes across that many processes (`rollout_success_in_workers`: the same episodes and
    results), each on its share of the cores."""
    if video is not None and Path(video).exists():
        raise FileExistsError(f"--video: {video} exists; give a new file")
    if video is not None and video_episodes > episodes:
        raise ValueError(f"--video-episodes: {video_episodes} episodes in the GIF, but --episodes rolls out {episodes}")
    if workers > 1 and video is not None:
        raise ValueError("--workers: a --video is recorded in one process; leave --workers out")
    policy, cfg = _load_policy(run_dir, device, best)
    check_disjoint(evaluation_seeds(seed, episodes), cfg.dataset)
    if workers > 1:
        threads = cfg.threads or max(1, (os.cpu_count() or 1) // workers)
        load = (_policy_and_env, (str(run_dir), str(device), best, 90_000 + seed, threads))
        return rollout_success_in_workers(load, episodes, seed, workers, progress=True)
    if cfg.threads:  # the run's own: beside other busy processes, torch's default pool is several times slower
        torch.set_num_threads(cfg.threads)
    env = policy.make_env(90_000 + seed, "rgb_array" if video is not None else None)
    if video is not None:
        if not getattr(policy.encoder, "ring_views", 0):
            env.close()
            raise ValueError(f"--video: {run_dir} learnt from the low-dimensional state; it sees no camera to record")
        env = EpisodeFrames(env, video_episodes)
    try:
        result = rollout_success(policy, env, episodes, seed, progress=True)
    finally:
        env.close()
    if video is not None:
        from qsgf.viz import save_gif

        save_gif([frame for episode in env.frames[:video_episodes] for frame in episode], video, fps=20)
    return result


def _policy_and_env(run_dir: str, device: str, best: bool, env_seed: int, threads: int) -> tuple[TrainedPolicy, gym.Env]:
    """An evaluation worker's seed policy and env (`evaluate_checkpoint` with workers), on `threads` torch threads."""
    torch.set_num_threads(threads)
    policy, _ = _load_policy(run_dir, device, best)
    return policy, policy.make_env(env_seed)
