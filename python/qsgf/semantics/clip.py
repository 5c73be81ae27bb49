"""CLIP image embeddings of masked crops: the paper's masked CLIP MC(I|M) in the MAP equation,
through open_clip, from a checkpoint file the user gives.

This is the embedder closest to the paper: CLIP ViT (the paper: "we constantly select the
CLIP-ViT as our extractor"), 512-d, applied to the masked image of every mask. Architectures:
ViT-B-32 and ViT-B-16 (open_clip's GELU configs, for LAION/DataComp weights) and their
-quickgelu variants (for OpenAI's weights, trained with QuickGELU). The checkpoint is a state
dict as open_clip saves and publishes it (open_clip_pytorch_model.bin, a .safetensors file, or
`torch.save(model.state_dict())`); OpenAI's TorchScript .pt files are not read.
Crops follow `qsgf.semantics.crops`; pixels are normalised with the model's own preprocessing
mean and std; embeddings are L2-normalised.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from qsgf.devices import resolve_device
from qsgf.semantics.checkpoints import CLIP_MODELS, LOAD_ERRORS, ModelOptions, require_file, wrong_weights
from qsgf.semantics.crops import masked_crops
from qsgf.semantics.hierarchy import MaskHierarchy


def clip_checkpoint_file(checkpoint: str | os.PathLike | None, model_name: str) -> Path:
    """`checkpoint` as an existing file, else a one-line CheckpointError naming --clip-checkpoint."""
    return require_file(checkpoint, f"a CLIP {model_name} checkpoint (open_clip's open_clip_pytorch_model.bin)", "--clip-checkpoint")


def load_clip(checkpoint: str | os.PathLike | None, model_name: str = "ViT-B-32") -> torch.nn.Module:
    """The open_clip model `model_name` with the weights in `checkpoint`, in eval mode."""
    path = clip_checkpoint_file(checkpoint, model_name)
    try:
        import open_clip
    except ImportError as err:
        raise RuntimeError("the CLIP embedder needs open_clip: pip install 'qsgf[semantics]'") from err
    if open_clip.get_model_config(model_name) is None:
        raise ValueError(f"unknown CLIP architecture {model_name!r}; use one of {list(CLIP_MODELS)}")
    try:
        model = open_clip.create_model(model_name, pretrained=str(path))
    except LOAD_ERRORS as err:
        raise wrong_weights(path, "--clip-checkpoint", model_name, err) from err
    return model.eval()


class ClipEmbedder:
    """MC(I|M): CLIP image embeddings of masked crops, unit vectors of the model's width."""

    name = "clip"
    reads_pixels = True

    def __init__(self, model: torch.nn.Module, batch_size: int = 32, device: str | torch.device = "cpu"):
        """`model` moves to `device` (a qsgf.devices spec); crops are cut on the CPU and
        embedded there."""
        self.device = resolve_device(device)
        self.model = model.to(self.device).eval()
        self.dim = int(model.visual.output_dim)
        self.size = int(model.visual.image_size[0])
        cfg = model.visual.preprocess_cfg
        self.mean = torch.tensor(cfg["mean"]).view(1, 3, 1, 1)
        self.std = torch.tensor(cfg["std"]).view(1, 3, 1, 1)
        self.batch_size = batch_size

    @classmethod
    def from_options(cls, options: ModelOptions) -> ClipEmbedder:
        return cls(load_clip(options.clip_checkpoint, options.clip_model), device=options.device)

    def embed(self, rgb: np.ndarray, hierarchy: MaskHierarchy) -> np.ndarray:
        """(M, dim) unit vectors, one per mask of `hierarchy`."""
        crops = (masked_crops(rgb, hierarchy, self.size) - self.mean) / self.std
        out = [np.zeros((0, self.dim), dtype=np.float32)]
        with torch.no_grad():
            for start in range(0, len(crops), self.batch_size):
                batch = crops[start : start + self.batch_size].to(self.device)
                out.append(self.model.encode_image(batch, normalize=True).float().cpu().numpy())
        return np.concatenate(out)
