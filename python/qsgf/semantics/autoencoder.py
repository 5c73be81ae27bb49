"""The MLP autoencoder of HSE: G_phi maps a D-dimensional semantic embedding (512 for CLIP
ViT) to l = 3 dimensions and D_theta maps it back, trained with the paper's L_ae (squared
reconstruction error, eq. "autoencoder loss").

Decisions where the paper is silent: hidden widths 256-128-64-32 (as LangSplat's 512->3
autoencoder); the encoder ends in tanh so that its codes live in [-1, 1], the range of the
QGFS feature head (tanh), which L_feat compares them with; Adam, lr 5e-4, 200 epochs by
default (the paper's numbers), minibatches of pixels.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import nn

from qsgf.atomic import HSE_AUTOENCODER, atomic_save, load_checkpoint
from qsgf.devices import resolve_device
from qsgf.progress import bar as progress_bar


@dataclass
class AutoencoderConfig:
    dim: int = 512
    latent: int = 3
    hidden: tuple[int, ...] = (256, 128, 64, 32)


def _mlp(widths: list[int], last_activation: nn.Module | None) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(widths) - 1):
        layers.append(nn.Linear(widths[i], widths[i + 1]))
        if i < len(widths) - 2:
            layers.append(nn.ReLU())
    if last_activation is not None:
        layers.append(last_activation)
    return nn.Sequential(*layers)


class SemanticAutoencoder(nn.Module):
    """G_phi (`encode`) and D_theta (`decode`)."""

    def __init__(self, config: AutoencoderConfig = AutoencoderConfig()):
        super().__init__()
        self.config = config
        widths = [config.dim, *config.hidden, config.latent]
        self.encoder = _mlp(widths, nn.Tanh())
        self.decoder = _mlp(widths[::-1], None)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        return self.encoder(x)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return self.decoder(z)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode(x))


@dataclass
class TrainConfig:
    epochs: int = 200
    lr: float = 5e-4
    batch_size: int = 4096
    seed: int = 0


def train_autoencoder(
    features: torch.Tensor,
    config: AutoencoderConfig | None = None,
    train: TrainConfig | None = None,
    progress: bool = False,
    device: str | torch.device = "cpu",
) -> tuple[SemanticAutoencoder, list[float]]:
    """Fits the autoencoder to (P, D) pixel features (valid pixels only) with L_ae on `device`
    (a qsgf.devices spec; initialised and shuffled on the CPU, so a seed is the same start
    anywhere); returns the model, on that device, and the mean loss of every epoch."""
    if features.dim() != 2 or features.shape[0] == 0:
        raise ValueError(f"features must be a non-empty (P, D) tensor, got {tuple(features.shape)}")
    config = config or AutoencoderConfig(dim=features.shape[1])
    train = train or TrainConfig()
    if features.shape[1] != config.dim:
        raise ValueError(f"features have D = {features.shape[1]} but the autoencoder expects {config.dim}")
    device = resolve_device(device)
    gen = torch.Generator().manual_seed(train.seed)
    torch.manual_seed(train.seed)
    model = SemanticAutoencoder(config).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=train.lr)
    data = features.float().to(device)
    bar = progress_bar(train.epochs, "autoencoder", progress, unit="epoch")
    history = []
    for _ in range(train.epochs):
        order = torch.randperm(len(data), generator=gen).to(device)
        total = 0.0
        for start in range(0, len(data), train.batch_size):
            batch = data[order[start : start + train.batch_size]]
            # L_ae: squared L2 reconstruction error, averaged over the batch.
            loss = ((model(batch) - batch) ** 2).sum(-1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(batch)
        history.append(total / len(data))
        bar.update()
    bar.close()
    return model, history


def save_autoencoder(model: SemanticAutoencoder, path: str | os.PathLike) -> Path:
    """Writes config and weights to `path` atomically (temporary file, then rename)."""
    return atomic_save({"config": asdict(model.config), "state_dict": model.state_dict()}, path, HSE_AUTOENCODER)


def load_autoencoder(path: str | os.PathLike, device: str | torch.device = "cpu") -> SemanticAutoencoder:
    """The autoencoder saved at `path` (read onto the CPU whatever device wrote it), on `device`."""
    target = resolve_device(device)
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no autoencoder checkpoint at {path}")
    blob = load_checkpoint(path, "autoencoder", (HSE_AUTOENCODER,))
    cfg = blob["config"]
    model = SemanticAutoencoder(AutoencoderConfig(dim=cfg["dim"], latent=cfg["latent"], hidden=tuple(cfg["hidden"])))
    model.load_state_dict(blob["state_dict"])
    return model.to(target)
