"""A `qsgf train-rl` config (robomimic's habit: one dataclass, each algorithm's section under
its name) and what it names: the dataset's privileged-state size and mesh detail, and the
simulator observed through the encoder as in training (`make_env`)."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Annotated

from qsgf.config import NonEmpty, Range, Unique
from qsgf.rl import dapg
from qsgf.rl.bcq import BCQConfig
from qsgf.rl.encoders import LOWDIM, EncoderSection
from qsgf.rl.iql import IQLConfig
from qsgf.rl.iris import IRISConfig


@dataclass
class EnvSection:
    id: str = "robosuite:Lift"
    size: Annotated[int, Range(ge=8, le=2048)] = 64  # camera width and height: those of the encoder's pretraining data
    horizon: Annotated[int, Range(ge=0)] = 0  # 0: the adapter's default
    # ManiSkill controller; "" = the adapter's default. DAPG's demonstrations (qsgf collect
    # --policy demo) are in the mode they were converted to, pd_ee_delta_pos by default.
    control_mode: str = ""


@dataclass
class EvalSection:
    episodes: Annotated[int, Range(ge=1)] = 10
    every: Annotated[int, Range(ge=1)] = 1000  # gradient steps between evaluations of offline algorithms
    # Offline algorithms keep the policy of their best evaluation (best.pt), as robomimic keeps
    # its best-rollout checkpoint. Chosen on the same episodes, its rate is optimistic; with
    # best_episodes > 0 it is evaluated again on that many episodes no evaluation used, and
    # reported beside the final policy's rate ("selected").
    best_episodes: Annotated[int, Range(ge=0)] = 0


@dataclass
class RLConfig:
    algorithm: str = "bcq"
    # torch threads for the networks: at robomimic's sizes (300-400 MLPs, batch 100) one thread
    # runs a gradient step about twice as fast as two on a 2-core machine (per-op overheads);
    # 0 keeps torch's default. Run seeds or cells side by side instead (qsgf experiment's workers).
    threads: Annotated[int, Range(ge=0)] = 1
    workers: Annotated[int, Range(ge=1)] = 1  # seeds trained side by side, each in a process of its own
    # Where the encoder and the networks run: "auto" (CUDA if torch sees a GPU, else CPU), "cpu",
    # "cuda" or "cuda:N".
    device: str = "auto"
    out: str = "runs/rl"
    log_every: Annotated[int, Range(ge=1)] = 100  # gradient steps between the losses' TensorBoard scalars (offline)
    dataset: str = ""  # offline data, or DAPG's demonstrations (a qsgf collect file)
    seeds: Annotated[tuple[int, ...], NonEmpty(), Unique(), Range(ge=0)] = (0,)
    encoder: EncoderSection = field(default_factory=EncoderSection)
    env: EnvSection = field(default_factory=EnvSection)
    eval: EvalSection = field(default_factory=EvalSection)
    dapg: dapg.DAPGConfig = field(default_factory=dapg.DAPGConfig)
    bcq: BCQConfig = field(default_factory=BCQConfig)
    iql: IQLConfig = field(default_factory=IQLConfig)
    iris: IRISConfig = field(default_factory=IRISConfig)


def dataset_object_dim(dataset: str | os.PathLike) -> int:
    """Length of the privileged object state a dataset stores per step (0 if it stores none)."""
    from qsgf.data.dataset import MultiViewDataset

    with MultiViewDataset(dataset) as ds:
        ep = ds.episode(0) if len(ds) else {}
    return int(ep["object"].shape[1]) if "object" in ep else 0


def dataset_mesh_detail(dataset: str | os.PathLike) -> float:
    """The share of its robot's visual faces the dataset's images were rendered with
    (qsgf.envs.mesh_detail): the evaluation renders the same."""
    from qsgf.data.dataset import MultiViewDataset

    with MultiViewDataset(dataset) as ds:
        return float(ds.attrs.get("mesh_detail", 1.0))


def make_env(cfg: RLConfig, encoder, seed: int):
    """The simulator of `cfg` observed through `encoder` as in training: its cameras at the
    data's image size and mesh detail, reset from `seed`."""
    from qsgf.rl.latent_env import LatentEnv

    return LatentEnv(
        cfg.env.id,
        encoder,
        cfg.env.size,
        cfg.env.size,
        seed=seed,
        horizon=cfg.env.horizon or None,
        control_mode=cfg.env.control_mode,
        mesh_detail=1.0 if cfg.encoder.method == LOWDIM else dataset_mesh_detail(cfg.dataset),
    )
