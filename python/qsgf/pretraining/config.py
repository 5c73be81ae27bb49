"""The config of `qsgf pretrain` and `resolve`, which fills what the dataset decides (ring size,
workspace, scene bounds, input-view count, SNeRL's classes, the HSE maps file) in one read.

A config file leaves those fields unset; `resolve` returns a filled copy and never changes the
config it is given, so what a run stores in its checkpoint is exactly what built its model.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field, make_dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np

from qsgf.config import MAX_STEPS, Range
from qsgf.model.encoder import EncoderConfig
from qsgf.model.losses import LossWeights
from qsgf.model.qgfs import WORLD_LIMIT, QGFSConfig
from qsgf.pretraining.methods import METHODS
from qsgf.pretraining.samples import input_count, split_episodes, view_groups


@dataclass
class DataSection:
    dataset: str = ""
    # HSE maps: "auto" = the file `qsgf semantics DATASET` writes by default, if present;
    # "" = none (RGB only); or a path.
    semantics: str = "auto"
    inputs: Annotated[int, Range(ge=1, le=64)] = 2
    input_views: Annotated[tuple[int, ...], Range(ge=0)] = ()
    holdout_episodes: Annotated[int, Range(ge=0, le=1_000_000)] = 1
    # World box (xmin, ymin, zmin, xmax, ymax, zmax) of the scene to represent; () = the
    # dataset's "workspace" attribute (written by `qsgf collect`).
    workspace: Annotated[tuple[float, ...], Range(ge=-WORLD_LIMIT, le=WORLD_LIMIT)] = ()
    ring_views: Annotated[int, Range(ge=0)] = 0  # set from the dataset: how many ring cameras each state has
    # The gripper's own camera (ring position ring_views, a dataset collected with --wrist) as an
    # input of every view group, after the ring's: a departure (the paper's cameras are global).
    wrist: bool = False


@dataclass
class TrainSection:
    out: str = "runs/pretrain"
    epochs: Annotated[int, Range(ge=1, le=MAX_STEPS)] = 10
    max_steps: Annotated[int, Range(ge=0, le=MAX_STEPS)] = 0  # > 0: stop after this many steps (whatever epochs says)
    lr: Annotated[float, Range(gt=0, le=1)] = 5e-5
    batch_size: Annotated[int, Range(ge=1, le=65536)] = 4
    seed: Annotated[int, Range(ge=0, le=2**32 - 1)] = 0  # 32 bits: each epoch's permutation is seeded with seed * 100_003 + epoch, in 64
    # Rasterizer and torch threads per process; 0 = torch's count in this process (all cores
    # for a command, a worker's share in `qsgf experiment`), divided among DDP processes.
    threads: Annotated[int, Range(ge=0, le=4096)] = 0
    # Keep freed memory in the process for the next step's buffers instead of unmapping it
    # (qsgf.memory): NeRF-RL's and SNeRL's steps 1.5x faster on a CPU, at a resident size near the peak.
    retain_freed_memory: bool = True
    # Where the model and batches live: "auto" (CUDA if torch sees a GPU, else CPU), "cpu",
    # "cuda" or "cuda:N" (qsgf.devices). Not part of the run's identity: a run may resume elsewhere.
    device: str = "auto"
    # Arithmetic of the networks' forward and backward: "fp32", or "bf16" (torch.autocast;
    # the rendering and the losses stay in float32, and so do the weights and the optimiser).
    # bf16 pays where the CPU has AMX or AVX-512 BF16 units, or on a GPU (benches/RESULTS-pretrain.md).
    precision: Literal["fp32", "bf16"] = "fp32"
    log_every: Annotated[int, Range(ge=1, le=MAX_STEPS)] = 10
    image_every: Annotated[int, Range(ge=1, le=MAX_STEPS)] = 200
    checkpoint_every: Annotated[int, Range(ge=1, le=MAX_STEPS)] = 200
    eval_every: Annotated[int, Range(ge=1, le=MAX_STEPS)] = 200
    eval_samples: Annotated[int, Range(ge=1, le=100_000)] = 16
    # A dataset of the task seen by the encoder's input cameras, with the object state (e.g. the
    # RL data, episodes the pretraining never sees): at every evaluation, the linear probe's
    # held-out error of z (qsgf.probe) is logged beside the held-out PSNR (probe/position_mm,
    # probe/orientation_deg). "" = no probe during training. Not part of the run's identity.
    probe_dataset: str = ""


@dataclass
class RunSections:
    """What every method reads; PretrainConfig adds each method's own section (`METHODS`)."""

    method: str = "qgfs"  # a name of qsgf.pretraining.methods.METHODS
    data: DataSection = field(default_factory=DataSection)
    # QGFS; its `encoder` section is the encoder Omega of every method.
    model: QGFSConfig = field(default_factory=QGFSConfig)
    loss: LossWeights = field(default_factory=LossWeights)
    train: TrainSection = field(default_factory=TrainSection)


# The config of `qsgf pretrain`: RunSections and the section each method owns (cnn_ae, curl,
# nerf for NeRF-RL, snerl, and any plugin's), built once from the method registry.
PretrainConfig = make_dataclass(
    "PretrainConfig",
    [(m.section, m.config, field(default_factory=m.default or m.config)) for m in METHODS.values() if m.section],
    bases=(RunSections,),
    namespace={"__module__": __name__, "__doc__": "A pretrain config: RunSections, then one section per method that owns one."},
)

# The section of the config each method reads its own settings from.
METHOD_SECTIONS = {name: m.section for name, m in METHODS.items() if m.section}


def own_sections(cfg: dict) -> dict:
    """A stored config (a dict) without the sections of methods other than its own: a QGFS
    checkpoint stays loadable, and a run resumable, when a baseline's settings change."""
    own = METHOD_SECTIONS.get(cfg.get("method", ""))
    return {k: v for k, v in cfg.items() if k not in METHOD_SECTIONS.values() or k == own}


@dataclass
class Resolved:
    """A config filled from its dataset, the HSE maps file it uses and the episode split."""

    config: PretrainConfig
    semantics: Path | None
    train_episodes: list[int]
    eval_episodes: list[int]


def input_positions(data: DataSection) -> list[int]:
    """The ring positions the encoder takes, in order (the first view group's inputs)."""
    return [int(v) for v in view_groups(data.ring_views, data.inputs, data.input_views, data.wrist)[0][:-1]]


# The smallest side of a workspace box, in metres: a box thinner than a millimetre holds no
# surface the cameras resolve, and its half-diagonal would scale positions past gamma(x)'s range.
MIN_WORKSPACE_SIDE = 1e-3
# The smallest scene_scale (metres) a config may give: positions enter gamma(x) divided by it.
MIN_SCENE_SCALE = MIN_WORKSPACE_SIDE / 2


def scene_bounds(workspace: tuple[float, ...]) -> tuple[tuple[float, float, float], float]:
    """Centre and half-diagonal of the workspace box: positions enter gamma(x) within [-1, 1]."""
    lo, hi = np.asarray(workspace[:3]), np.asarray(workspace[3:])
    return tuple(float(c) for c in (lo + hi) / 2), float(np.linalg.norm(hi - lo) / 2)


def check_workspace(box: tuple[float, ...], key: str) -> tuple[float, ...]:
    """`box` when it is [xmin, ymin, zmin, xmax, ymax, zmax] metres within WORLD_LIMIT of the origin,
    each max at least MIN_WORKSPACE_SIDE above its min; else a one-line error naming `key`."""
    box = tuple(float(v) for v in box)
    if (
        len(box) != 6
        or any(not abs(v) <= WORLD_LIMIT for v in box)  # also NaN (a dataset attribute is not read through the config)
        or any(not hi - lo >= MIN_WORKSPACE_SIDE for lo, hi in zip(box[:3], box[3:]))
    ):
        raise ValueError(
            f"{key} must be [xmin, ymin, zmin, xmax, ymax, zmax] metres with min < max (by at least {MIN_WORKSPACE_SIDE:g}) "
            f"and every value within {WORLD_LIMIT:g} of the origin, got {list(box)}"
        )
    return box


def _workspace(given: tuple[float, ...], attrs: dict, dataset: str) -> tuple[float, ...]:
    """The box of `data.workspace`, or the dataset's workspace attribute where it gives none."""
    box = given or tuple(attrs.get("workspace", ()))
    if not box:
        raise ValueError(
            f"data.workspace: {dataset} has no workspace attribute (collected by an older qsgf); "
            "give the box as [xmin, ymin, zmin, xmax, ymax, zmax] in metres"
        )
    return check_workspace(box, "data.workspace" if given else f"data.workspace ({dataset}'s workspace attribute)")


def _scene_bounds(model: QGFSConfig) -> tuple[tuple[float, float, float], float]:
    """The scene centre and scale the model is given, or both measured from its workspace; a
    one-line error for one given without the other (the measured pair would replace it) or a
    scale too small to divide positions by."""
    given = {"model.scene_center": model.scene_center is not None, "model.scene_scale": model.scene_scale > 0}
    if not any(given.values()):
        return scene_bounds(model.workspace)
    if not all(given.values()):
        alone, missing = sorted(given, key=given.get, reverse=True)
        raise ValueError(f"{alone} is given without {missing}: give both, or neither (then both are measured from the workspace)")
    if model.scene_scale < MIN_SCENE_SCALE:
        raise ValueError(
            f"model.scene_scale must be >= {MIN_SCENE_SCALE:g} metres (0: measured from the workspace), got {model.scene_scale!r}"
        )
    return model.scene_center, model.scene_scale


def _encoder_views(cfg: PretrainConfig, views: int) -> int:
    """The encoder's view count, which the data section decides (`input_count`); a one-line
    error for a model.encoder.views set to another count (the default stands for "unset")."""
    given = cfg.model.encoder.views
    if given not in (views, EncoderConfig.views):
        raise ValueError(
            f"model.encoder.views is set from the data section (data.inputs / data.input_views give {views} views): "
            f"leave it out, got {given}"
        )
    return views


def _semantics(data: DataSection, dataset: Path) -> Path | None:
    """The maps file pretraining renders against, checked to be made from `dataset`."""
    from qsgf.semantics.maps import check_maps_of, default_output

    if data.semantics != "auto":
        path = Path(data.semantics) if data.semantics else None
        if path is not None and not path.exists():
            raise FileNotFoundError(f"data.semantics: {path} does not exist (run `qsgf semantics {dataset}`)")
    else:
        path = default_output(dataset, "sim", "text", "clip+mask+part")
        path = path if path.exists() else None
    if path is not None:
        check_maps_of(path, dataset)
    return path


def resolve(cfg: PretrainConfig) -> Resolved:
    """`cfg` filled from its dataset (read once): ring size, workspace, scene centre and scale,
    the encoder's view count, and the method's own settings (its `Method.resolve`: SNeRL's class
    count, NeRF-RL's object slots) where the config leaves them unset."""
    from qsgf.data.dataset import MultiViewDataset

    if not cfg.data.dataset:
        raise ValueError("data.dataset: give the multi-view dataset to pretrain on (qsgf collect writes one)")
    dataset = Path(cfg.data.dataset)
    out = copy.deepcopy(cfg)
    with MultiViewDataset(dataset) as ds:
        attrs, episodes = ds.attrs, len(ds)
        ring = ds.full_ring("data.dataset")  # (size, wrist) of a camera ring; None: named cameras
        own = METHODS[cfg.method].resolve
        if own is not None:  # the method's own settings from the dataset (its registry entry)
            own(out, ds)
    cameras = list(attrs["cameras"])
    size, wrist = ring or (len(cameras), False)
    if cfg.data.ring_views and cfg.data.ring_views != size:
        raise ValueError(
            f"data.ring_views: {dataset} holds a ring of {size} cameras, got {cfg.data.ring_views} (leave it out: it is set from the dataset)"
        )
    out.data.ring_views = size
    if out.data.wrist and not wrist:
        raise ValueError(
            f"data.wrist: {dataset} has cameras {cameras}, not a ring of {size} and the gripper's camera after it "
            f"(collect with --views {size} --wrist)"
        )
    if out.model.workspace:
        out.model.workspace = check_workspace(out.model.workspace, "model.workspace")
    else:
        out.model.workspace = _workspace(out.data.workspace, attrs, cfg.data.dataset)
    out.model.scene_center, out.model.scene_scale = _scene_bounds(out.model)
    out.model.encoder.views = _encoder_views(cfg, input_count(out.data))
    semantics = _semantics(out.data, dataset)
    train_eps, eval_eps = split_episodes(episodes, out.data.holdout_episodes)
    return Resolved(out, semantics, train_eps, eval_eps)
