"""A `qsgf train-rl` config (robomimic's habit: one dataclass, each algorithm's section under
its name, assembled from the algorithm registry, qsgf.rl.algorithms.ALGORITHMS) and what it
names: the dataset's privileged-state size and mesh detail, and the simulator observed through
the encoder as in training (`make_env`)."""

from __future__ import annotations

import os
from dataclasses import dataclass, field, make_dataclass
from typing import Annotated

from qsgf.config import MAX_STEPS, NonEmpty, Range, Unique
from qsgf.reset_seeds import SEED_STRIDE
from qsgf.rl.algorithms import ALGORITHMS
from qsgf.rl.encoders import LOWDIM, EncoderSection


@dataclass
class EnvSection:
    id: str = "robosuite:Lift"
    size: Annotated[int, Range(ge=8, le=2048)] = 64  # camera width and height: those of the encoder's pretraining data
    horizon: Annotated[int, Range(ge=0, le=100_000)] = 0  # 0: the adapter's default
    # ManiSkill controller; "" = the adapter's default (robosuite tasks take none). DAPG's
    # demonstrations (qsgf collect --policy demo) are in the mode they were converted to,
    # pd_ee_delta_pos by default.
    control_mode: str = ""


@dataclass
class EvalSection:
    # At most SEED_STRIDE episodes each: every RL seed has that many evaluation reset seeds per stream.
    episodes: Annotated[int, Range(ge=1, le=SEED_STRIDE)] = 10
    every: Annotated[int, Range(ge=1, le=MAX_STEPS)] = 1000  # gradient steps between evaluations of offline algorithms
    # Offline algorithms keep the policy of their best evaluation (best.pt), as robomimic keeps
    # its best-rollout checkpoint. Chosen on the same episodes, its rate is optimistic; with
    # best_episodes > 0 it is evaluated again on that many episodes no evaluation used, and
    # reported beside the final policy's rate ("selected").
    best_episodes: Annotated[int, Range(ge=0, le=SEED_STRIDE)] = 0


@dataclass
class RunSection:
    """What every run has, whatever its algorithm; RLConfig adds one section per algorithm."""

    algorithm: str = "bcq"
    # torch threads for the networks: at robomimic's sizes (300-400 MLPs, batch 100) one thread
    # runs a gradient step about twice as fast as two on a 2-core machine (per-op overheads);
    # 0 keeps torch's default. Run seeds or cells side by side instead (qsgf experiment's workers).
    threads: Annotated[int, Range(ge=0, le=4096)] = 1
    workers: Annotated[int, Range(ge=1, le=1024)] = 1  # seeds trained side by side, each in a process of its own
    # Where the encoder and the networks run: "auto" (CUDA if torch sees a GPU, else CPU), "cpu",
    # "cuda" or "cuda:N".
    device: str = "auto"
    out: str = "runs/rl"
    log_every: Annotated[int, Range(ge=1, le=MAX_STEPS)] = 100  # gradient steps between the losses' TensorBoard scalars (offline)
    dataset: str = ""  # offline data, or DAPG's demonstrations (a qsgf collect file)
    seeds: Annotated[tuple[int, ...], NonEmpty(), Unique(), Range(ge=0)] = (0,)
    encoder: EncoderSection = field(default_factory=EncoderSection)
    env: EnvSection = field(default_factory=EnvSection)
    eval: EvalSection = field(default_factory=EvalSection)


# The config of `qsgf train-rl`: RunSection's fields and, under each registered algorithm's
# name, its section (dapg, bcq, iql, iris, and any plugin's), built once from the registry.
RLConfig = make_dataclass(
    "RLConfig",
    [(name.replace("-", "_"), entry.config, field(default_factory=entry.config)) for name, entry in ALGORITHMS.items()],
    bases=(RunSection,),
    namespace={"__module__": __name__, "__doc__": "A train-rl config: RunSection's fields, then one section per algorithm."},
)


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


def make_env(cfg: RLConfig, encoder, seed: int, render_mode: str | None = None):
    """The simulator of `cfg` observed through `encoder` as in training: its cameras at the
    data's image size and mesh detail, reset from `seed`; `render_mode` "rgb_array" renders
    the encoder's input views side by side."""
    from qsgf.rl.latent_env import latent_env

    return latent_env(
        cfg.env.id,
        encoder,
        cfg.env.size,
        cfg.env.size,
        seed=seed,
        horizon=cfg.env.horizon or None,
        control_mode=cfg.env.control_mode,
        mesh_detail=1.0 if cfg.encoder.method == LOWDIM else dataset_mesh_detail(cfg.dataset),
        render_mode=render_mode,
    )
