"""The `SceneEncoder` interface every RL algorithm sees: one time step's observation -> a latent z.

An encoder works in two stages, so that stored observations cost what they must:
`prepare_steps(steps)` turns the arrays of a run of time steps (the encoder's input cameras'
rgb, depth, K, cam2world, and the privileged `object` state) into a vector per step (no
gradient; what the environments return and the offline data holds), and `latent(inputs)` maps
those vectors to z (differentiable where the encoder learns during RL, at `lr`).

  * `LowDimEncoder` (`encoder.method = "lowdim"`): no camera; the simulator's privileged object
    state (robomimic's `object` observation) is z. The upper bound of every results table: a
    learned encoder is measured by how close it comes to it on the same data and budget.

  * `qsgf.Encoder`, the public encoder type: Omega of a `qsgf pretrain` run (QGFS or a
    baseline; the method is read from the checkpoint), frozen: `prepare` is Omega, `latent`
    the identity. A user's agent and qsgf's see the same z through it.
  * `FineTunedSceneEncoder`, a `qsgf.Encoder` whose Omega is fine-tuned by the RL loss at a
    small learning rate (the paper: "we set the learning rate of the pretrained 3D-aware
    encoder to be a very small value, i.e. 1e-7"): `prepare` packs the views, `latent` runs
    Omega on them.
  * `CURLSceneEncoder`: a CURL checkpoint's Omega as CURL trains it (Srinivas et al. 2020):
    learning from the critic's loss and, beside it, from CURL's contrastive loss between two
    random shifts of the batch's views, the keys from a momentum copy (`auxiliary_loss` and
    `after_step`, called by the offline loop). The pretraining is its warm start.
  * `GSRLSceneEncoder`: the GSRL baseline: `prepare` turns the views into Gaussians with the
    pretrained (frozen) GSRL network, `latent` is a PointNet trained from scratch by RL.

`input_views` are the ring positions the encoder was pretrained on, in order (`input_views` of
the pretraining ring); environments render only those cameras.

`load_scene_encoder` puts the encoder on the run's device (RLConfig.device): `prepare_steps`
takes numpy arrays, runs on that device and returns numpy arrays on the CPU; `latent` takes
and returns tensors on the device.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Protocol

import numpy as np
import torch
from torch import nn

from qsgf.baselines.curl import MAX_SHIFT
from qsgf.config import Range
from qsgf.devices import module_device, resolve_device
from qsgf.model.views import Views
from qsgf.pretrained import model_config
from qsgf.representation import Encoder, load_encoder
from qsgf.rl.nets import HIDDEN, LEARNING_RATE, LOSS_WEIGHT

# Encoder methods that need no `qsgf pretrain` checkpoint.
LOWDIM = "lowdim"


class SceneEncoder(Protocol):
    """What the RL code needs of an encoder (an nn.Module; `qsgf.Encoder` is one)."""

    checkpoint: str  # the `qsgf pretrain` model.pt it came from
    latent_dim: int  # length of z
    input_dim: int  # length of `prepare`'s vector per observation
    lr: float  # its learning rate during RL; 0 = frozen
    standardise_latent: bool  # whether the agents standardise z (qsgf.rl.state)
    ring_views: int  # size of the camera ring it was pretrained on
    input_views: list[int]  # the ring positions `prepare` expects, in order

    def prepare_steps(self, steps: dict[str, np.ndarray]) -> np.ndarray:
        """(T, input_dim) float32 for T steps: `steps` holds rgb (T, V, H, W, 3) uint8, depth
        (T, V, H, W), K (T, V, 3, 3) and cam2world (T, V, 4, 4) of `input_views`, object
        (T, D), and segmentation (T, V, H, W) where there is one (NeRF-RL's object encoder,
        `needs_segmentation`, reads it); without gradient."""

    def latent(self, inputs: torch.Tensor) -> torch.Tensor:
        """(B, input_dim) -> z (B, latent_dim); differentiable in the parameters that learn."""

    # Optional, for encoders trained by a loss of their own during RL (CURL):
    #   augment(inputs (B, input_dim), generator) -> inputs: what the offline agents learn on
    #     instead of the stored inputs (CURL's random shift; evaluation sees them unchanged);
    #   auxiliary_loss(inputs (B, input_dim), generator[, query]) -> (loss, stats): in offline
    #     RL added to the critic's loss, so that both reach the encoder in one backward pass
    #     (with `augment`, `query` is the encoder's z of augment(inputs), the critic's own);
    #     in DAPG added to every PPO minibatch's loss;
    #   after_step(), called after the encoder's optimiser step (CURL's momentum update).


@dataclass
class GSRLSection:
    # Gaussians per observation seen by the PointNet, drawn from the views' pixels, 14 numbers
    # each in every stored step: 65536 is every pixel of sixteen 64x64 views.
    points: Annotated[int, Range(ge=1, le=65_536)] = 512
    hidden: Annotated[tuple[int, ...], HIDDEN] = (64, 128, 256)
    latent: Annotated[int, HIDDEN] = 64
    lr: Annotated[float, LEARNING_RATE] = 3e-4  # the PointNet learns from scratch with the RL loss


@dataclass
class CURLSection:
    """CURL during RL, for an encoder pretrained with `method = "curl"` (CURL's paper's values)."""

    auxiliary: bool = True  # train the contrastive loss beside the critic's (false: as any other checkpoint)
    lr: Annotated[float, LEARNING_RATE] = 1e-3  # the encoder's and W's learning rate, as CURL's for most DMControl tasks
    weight: Annotated[float, LOSS_WEIGHT] = 1.0  # of the contrastive loss against the critic's
    momentum: Annotated[float, Range(gt=0, le=1)] = 0.05  # the key encoder's EMA rate (CURL's encoder_tau), a share
    shift: Annotated[int, Range(ge=0, le=MAX_SHIFT)] = 4  # random-shift augmentation, pixels (pretraining's default)


@dataclass
class EncoderSection:
    # "lowdim": the privileged low-dimensional state, no checkpoint; "": the checkpoint's method.
    method: str = ""
    checkpoint: str = ""  # model.pt of a `qsgf pretrain` run, a folder of `qsgf save-pretrained`, or its Hub id in the local cache
    # Learning rate of a pretrained encoder during RL: 0 = frozen; the paper fine-tunes at 1e-7.
    lr: Annotated[float, Range(ge=0, le=1)] = 0.0
    gsrl: GSRLSection = field(default_factory=GSRLSection)
    curl: CURLSection = field(default_factory=CURLSection)


class LowDimEncoder(nn.Module):
    """The privileged state as z: robomimic's `object` observation (object poses and their
    offsets from the gripper) for robosuite tasks; nothing is rendered and nothing learns."""

    method = LOWDIM
    checkpoint = LOWDIM
    lr = 0.0
    standardise_latent = True
    ring_views = 0  # no camera
    input_views: list[int] = []

    def __init__(self, object_dim: int):
        super().__init__()
        if object_dim < 1:
            raise ValueError(f"object_dim: the low-dimensional state needs the task's object state, got {object_dim} numbers")
        self.latent_dim = self.input_dim = int(object_dim)

    def prepare_steps(self, steps: dict[str, np.ndarray]) -> np.ndarray:
        obj = steps.get("object")
        if obj is None or obj.ndim != 2 or obj.shape[1] != self.input_dim:
            raise ValueError(
                f"steps: the low-dimensional encoder needs object states (T, {self.input_dim}), got {None if obj is None else obj.shape}"
            )
        return np.asarray(obj, dtype=np.float32)

    def latent(self, inputs: torch.Tensor) -> torch.Tensor:
        return inputs


class FineTunedSceneEncoder(Encoder):
    """A pretrained Omega learning at `lr` during RL; an observation is its packed views (`pack_views`)."""

    def __init__(self, checkpoint: str | os.PathLike, lr: float, width: int, height: int):
        frozen = load_encoder(checkpoint, "cpu")  # load_scene_encoder moves it
        super().__init__(
            frozen.omega, frozen.method, frozen.checkpoint, frozen.ring_views, frozen.input_views, frozen.latent_dim, frozen.image_size
        )
        if self.needs_segmentation:
            raise ValueError(
                f"encoder.lr: {checkpoint} is NeRF-RL's object encoder, which stays frozen during RL here "
                "(the packed views that fine-tuning stores carry no segmentation); set encoder.lr = 0"
            )
        self.lr = lr
        self.omega.requires_grad_(True)
        self.shape = (len(self.input_views), height, width)

    @property
    def input_dim(self) -> int:
        V, H, W = self.shape
        return V * H * W * 4 + V * 25

    @torch.no_grad()
    def prepare(self, views: Views) -> torch.Tensor:
        if tuple(views.depth.shape[1:]) != self.shape:
            raise ValueError(f"views: the encoder was set up for (views, height, width) = {self.shape}, got {tuple(views.depth.shape[1:])}")
        return pack_views(views)

    def latent(self, inputs: torch.Tensor) -> torch.Tensor:
        v = unpack_views(inputs, *self.shape)
        return self.omega(v.rgb, v.depth, v.K, v.cam2world)


class CURLSceneEncoder(FineTunedSceneEncoder):
    """A CURL checkpoint's Omega (the query encoder), its momentum key encoder and bilinear W,
    all warm-started from the pretraining; Omega and W learn at `section.lr`."""

    def __init__(self, checkpoint: str | os.PathLike, section: CURLSection, width: int, height: int):
        from qsgf.pretraining import load_model

        if section.lr <= 0 or section.weight < 0 or not 0 < section.momentum <= 1 or section.shift < 0:
            raise ValueError(
                f"encoder.curl: lr must be > 0, weight >= 0, momentum in (0, 1] and shift >= 0, got lr {section.lr}, "
                f"weight {section.weight}, momentum {section.momentum}, shift {section.shift}"
            )
        super().__init__(checkpoint, section.lr, width, height)
        model, _ = load_model(checkpoint, "cpu")
        self.key_omega = model.key_encoder.requires_grad_(False)
        self.W = nn.Parameter(model.W.detach().clone())
        self.section = section

    def augment(self, inputs: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """A random shift of each of the packed views (qsgf.baselines.curl.random_shift): CURL's
        agents learn on shifted observations, and the query of its loss is that shift."""
        from qsgf.baselines.curl import random_shift

        shifted = random_shift(self._batch(inputs), self.section.shift, generator)
        return pack_views(Views(shifted["rgb"], shifted["depth"], shifted["K"], shifted["cam2world"]))

    def _batch(self, inputs: torch.Tensor) -> dict[str, torch.Tensor]:
        v = unpack_views(inputs, *self.shape)
        return {"rgb": v.rgb, "depth": v.depth, "K": v.K, "cam2world": v.cam2world}

    def auxiliary_loss(
        self, inputs: torch.Tensor, generator: torch.Generator, query: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """CURL's InfoNCE on the batch's packed views, times `section.weight`. `query`: Omega's
        latents of the shift of them the agents learn on (the anchor), when the caller has
        them; the anchor is drawn and encoded here otherwise."""
        from qsgf.baselines.curl import contrastive_logits, contrastive_loss

        logits, _, _ = contrastive_logits(self.omega, self.key_omega, self.W, self._batch(inputs), self.section.shift, generator, query)
        loss, accuracy = contrastive_loss(logits)
        return self.section.weight * loss, {"loss/contrastive": float(loss.detach()), "curl/accuracy": float(accuracy)}

    def after_step(self) -> None:
        from qsgf.baselines.curl import momentum_update

        momentum_update(self.omega, self.key_omega, self.section.momentum)


def pack_views(views: Views) -> torch.Tensor:
    """(B, V*H*W*4 + V*25): RGB, depth, K and cam2world of each view, flattened."""
    B = views.rgb.shape[0]
    return torch.cat(
        [views.rgb.reshape(B, -1), views.depth.reshape(B, -1), views.K.float().reshape(B, -1), views.cam2world.float().reshape(B, -1)],
        dim=1,
    )


def unpack_views(packed: torch.Tensor, V: int, H: int, W: int) -> Views:
    B = packed.shape[0]
    rgb, depth, K, pose = packed.split([V * H * W * 3, V * H * W, V * 9, V * 16], dim=1)
    return Views(rgb.reshape(B, V, H, W, 3), depth.reshape(B, V, H, W), K.reshape(B, V, 3, 3), pose.reshape(B, V, 4, 4))


class GSRLSceneEncoder(nn.Module):
    """GSRL: Gaussians from the frozen pretrained network, a PointNet over them (qsgf.baselines.gsrl)."""

    standardise_latent = False  # LayerNorm + tanh already fix the PointNet's scale

    def __init__(self, checkpoint: str | os.PathLike, section: GSRLSection):
        super().__init__()
        from qsgf.baselines.gsrl import POINT_FEATURES, PointNetEncoder
        from qsgf.pretraining import input_positions, load_model

        model, cfg = load_model(checkpoint, "cpu")  # load_scene_encoder moves it
        if cfg.method != "gsrl":
            raise ValueError(f"encoder.checkpoint: {checkpoint} was pretrained with method {cfg.method!r}, not 'gsrl'")
        self.method, self.checkpoint, self.lr = "gsrl", str(Path(checkpoint)), section.lr
        self.gaussians = model.qgfs.requires_grad_(False).eval()
        self.points = section.points
        self.pointnet = PointNetEncoder(section.latent, tuple(section.hidden))
        self.latent_dim = section.latent
        self.input_dim = section.points * POINT_FEATURES
        self.ring_views = int(cfg.data.ring_views)
        self.input_views = input_positions(cfg.data)

    @torch.no_grad()
    def prepare_steps(self, steps: dict[str, np.ndarray], chunk: int = 64) -> np.ndarray:
        """The Gaussians of each step's views, `points` of them flattened, in chunks on the encoder's device."""
        from qsgf.baselines.gsrl import gaussian_points

        device = module_device(self)
        pieces = [
            gaussian_points(self.gaussians, v.to(device), self.points).reshape(len(v.rgb), -1).cpu()
            for v in Views.of_steps(steps).chunks(chunk)
        ]
        return torch.cat(pieces).numpy()

    def latent(self, inputs: torch.Tensor) -> torch.Tensor:
        return self.pointnet(inputs.reshape(len(inputs), self.points, -1))


def load_scene_encoder(
    section: EncoderSection, width: int = 0, height: int = 0, object_dim: int = 0, device: str | torch.device = "cpu"
) -> SceneEncoder:
    """The encoder of an RL config on `device` (a qsgf.devices spec): the low-dimensional state
    (`method` "lowdim", of `object_dim` numbers), GSRL if the checkpoint is a GSRL run,
    otherwise the pretrained Omega, frozen (`lr` 0) or fine-tuned at `lr` on views of width x
    height. Weights are read onto the CPU and then moved (GSRL's PointNet is initialised there)."""
    return _load_scene_encoder(section, width, height, object_dim).to(resolve_device(device))


def check_reads_its_checkpoint(section: EncoderSection) -> None:
    """Refuses, in one line, an encoder.checkpoint the encoder would not read: the low-dimensional
    state (`method` "lowdim") has no checkpoint, so the one named would be ignored."""
    if section.method == LOWDIM and section.checkpoint:
        raise ValueError(
            f'encoder.checkpoint: encoder.method = "{LOWDIM}" learns from the privileged state and reads no checkpoint, '
            f"got {section.checkpoint!r}; leave one of the two out"
        )


def _load_scene_encoder(section: EncoderSection, width: int, height: int, object_dim: int) -> SceneEncoder:
    if section.method == LOWDIM:
        return LowDimEncoder(object_dim)
    if section.method:
        raise ValueError(f"encoder.method must be {LOWDIM!r} or empty (the checkpoint's method), got {section.method!r}")
    if not section.checkpoint:
        raise ValueError("encoder.checkpoint: give the model.pt of a `qsgf pretrain` run")
    if section.lr < 0:
        raise ValueError(f"encoder.lr must be >= 0 (0 = frozen), got {section.lr}")
    method = model_config(section.checkpoint, "encoder.checkpoint")["method"]  # a model.pt or a shared folder (qsgf.pretrained)
    if method == "gsrl":
        return GSRLSceneEncoder(section.checkpoint, section.gsrl)
    curl = method == "curl" and section.curl.auxiliary
    if (section.lr > 0 or curl) and (width <= 0 or height <= 0):
        raise ValueError("an encoder that learns during RL needs the image size (env.size)")
    if curl:
        return CURLSceneEncoder(section.checkpoint, section.curl, width, height)
    if section.lr > 0:
        return FineTunedSceneEncoder(section.checkpoint, section.lr, width, height)
    return load_encoder(section.checkpoint, "cpu")
