"""The pretraining methods: name -> `Method`, the factory of the method's module (of the
`PretrainMethod` shape) with the config section it owns, and `build_model`, which builds one
from a resolved config. qsgf.pretraining.config builds PretrainConfig from this registry; a
method of another package joins by one entry point in "qsgf.pretraining_methods" (qsgf.plugins)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable, Protocol

import numpy as np
import torch
from torch import nn

from qsgf.baselines.cnn_ae import CNNAEConfig
from qsgf.baselines.curl import CURLConfig
from qsgf.baselines.nerf import NeRFConfig, object_slots
from qsgf.plugins import plugins
from qsgf.pretraining.samples import input_count

# Each factory takes a resolved qsgf.pretraining.config.PretrainConfig (which this registry
# assembles, so it is not imported here).


class PretrainMethod(Protocol):
    """What `qsgf pretrain` trains: QGFS and every baseline."""

    encoder: nn.Module | None  # Omega, the scene encoder RL uses (None for GSRL)

    def forward(self, batch: dict[str, torch.Tensor], step: int) -> dict[str, torch.Tensor]:
        """The losses of a batch of pretraining samples, their sum under "total"."""

    def metrics(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        """Held-out metrics (QGFS: novel-view PSNR / SSIM; CNN-AE: PSNR; CURL: accuracy)."""

    def picture_rows(self, batch: dict[str, torch.Tensor]) -> list[list[torch.Tensor]]:
        """Image rows for the run's PNG grids."""


def _qgfs(cfg) -> nn.Module:
    from qsgf.model.objective import QGFSObjective

    return QGFSObjective(cfg.model, cfg.loss)


def _cnn_ae(cfg) -> nn.Module:
    from qsgf.baselines.cnn_ae import CNNAE

    return CNNAE(cfg.model.encoder, cfg.cnn_ae)


def _curl(cfg) -> nn.Module:
    from qsgf.baselines.curl import CURL

    return CURL(cfg.model.encoder, cfg.curl)


def _nerf(semantic: bool) -> Callable[[Any], nn.Module]:
    def build(cfg) -> nn.Module:
        from qsgf.baselines.nerf import NeRFRL

        nerf = dataclasses.replace(cfg.snerl, semantic=True) if semantic else cfg.nerf
        encoder = dataclasses.replace(cfg.model.encoder, depth=nerf.depth_input)
        return NeRFRL(encoder, nerf, cfg.model.workspace, cfg.model.scene_center, cfg.model.scene_scale)

    return build


def _nerf_slots(cfg, ds) -> None:
    """NeRF-RL's object slots, where the config leaves them unset: the objects the dataset's
    first episode shows (qsgf.baselines.nerf.object_slots)."""
    if cfg.nerf.per_object and not cfg.nerf.slots:
        seen = {int(i) for i in np.unique(ds.episode(0)["segmentation"])}
        cfg.nerf.slots, cfg.nerf.slot_of_id = object_slots(ds.segmentation_table, seen, tuple(cfg.nerf.objects))


def _snerl_sizes(cfg, ds) -> None:
    """SNeRL's class count (the dataset's objects and the background) and its teacher's feature
    size, where the config leaves them unset."""
    table = ds.segmentation_table
    cfg.snerl.classes = cfg.snerl.classes or 1 + len({o for i, (o, _) in table.items() if i != 0})
    cfg.snerl.feature_dim = cfg.snerl.feature_dim or teacher_dim(cfg.snerl, ds.episode_names)


def teacher_dim(snerl: NeRFConfig, episode_names: list[str]) -> int:
    """The feature size of SNeRL's teacher: EfficientNet-Lite0's, or the feature file's."""
    from qsgf.baselines.nerf import TEACHERS
    from qsgf.baselines.teachers import EFFICIENTNET_DIM, FeatureFile

    if snerl.teacher == "efficientnet":
        return EFFICIENTNET_DIM
    if snerl.teacher == "file":
        if not snerl.teacher_file:
            raise ValueError('snerl.teacher_file: teacher = "file" needs the HDF5 file of the teacher\'s feature maps')
        return FeatureFile(snerl.teacher_file, episode_names).dim
    raise ValueError(f"snerl.teacher must be one of {TEACHERS}, got {snerl.teacher!r}")


def _snerl_teacher(cfg) -> str | None:
    return cfg.snerl.teacher_file if cfg.snerl.teacher == "file" else None


def _gsrl(cfg) -> nn.Module:
    """QGFS's Gaussians without z and semantics; GSRL's PointNet is trained in RL."""
    from qsgf.baselines.gsrl import gsrl_model_config
    from qsgf.model.objective import QGFSObjective

    return QGFSObjective(gsrl_model_config(cfg.model), cfg.loss)


@dataclass(frozen=True)
class Method:
    """A pretraining method: `build` (resolved PretrainConfig -> its module), the section of
    the config it reads its own settings from (`section`, of dataclass `config`, defaults from
    `default` or `config()`), and its hooks into the generic path (`resolve`, `teacher`);
    every method also reads data, model (whose `encoder` is Omega), loss and train."""

    build: Callable[[Any], nn.Module]
    section: str = ""
    config: type | None = None
    default: Callable[[], Any] | None = None
    # The method's own settings filled from the dataset (an open MultiViewDataset) by
    # qsgf.pretraining.config.resolve, in place, where the config leaves them unset.
    resolve: Callable[[Any, Any], None] | None = None
    # The feature file its samples carry as "target_teacher" (SNeRL's distillation), or None.
    teacher: Callable[[Any], str | None] | None = None


METHODS: dict[str, Method] = {
    "qgfs": Method(_qgfs),
    "cnn-ae": Method(_cnn_ae, "cnn_ae", CNNAEConfig),
    "curl": Method(_curl, "curl", CURLConfig),
    "nerf-rl": Method(_nerf(False), "nerf", NeRFConfig, resolve=_nerf_slots),
    # SNeRL: its semantic fields are always on; one scene latent, as its paper.
    "snerl": Method(_nerf(True), "snerl", NeRFConfig, lambda: NeRFConfig(per_object=False), _snerl_sizes, _snerl_teacher),
    "gsrl": Method(_gsrl),
}
METHODS.update(plugins("qsgf.pretraining_methods", Method, METHODS))


def build_model(cfg) -> nn.Module:
    """The module of `cfg.method` (a PretrainMethod), its encoder taking the config's number
    of input views; `cfg` is not changed."""
    if cfg.method not in METHODS:
        raise ValueError(f"method must be one of {list(METHODS)}, got {cfg.method!r}")
    encoder = dataclasses.replace(cfg.model.encoder, views=input_count(cfg.data))
    return METHODS[cfg.method].build(dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, encoder=encoder)))
