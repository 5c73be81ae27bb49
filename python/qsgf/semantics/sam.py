"""SAM automatic masks as an HSE mask source (paper: "we use the Segment Anything Model (SAM) to
generate a set of part-level masks for each object").

`segment-anything`'s automatic generator prompts SAM with a grid of points_per_side^2 points
and keeps, after its quality filters and box NMS, a flat set of masks at SAM's three
granularities (whole, part, sub-part), which overlap. `nest_masks` organises them:

  - a mask covering more than `max_object_fraction` of the image (table, floor, the whole
    view) is dropped: the SCENE level (the whole image) already stands for it;
  - masks are visited from the largest to the smallest; a mask with at least `containment`
    of its pixels inside an OBJECT mask kept before it becomes a PART of the object holding
    most of it, clipped to that object, so parts nest exactly; any other mask is an OBJECT;
  - a sub-part (a mask inside a part) is a PART of the same object: the hierarchy has the
    paper's three levels, and its pooling averages every part a pixel lies in.

The weights come from a checkpoint file the user gives (`--sam-checkpoint`, Meta's
sam_vit_b_01ec64.pth, sam_vit_l_0b3195.pth or sam_vit_h_4b8939.pth); nothing is downloaded.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from qsgf.devices import resolve_device
from qsgf.semantics.checkpoints import LOAD_ERRORS, SAM_MODELS, ModelOptions, require_file, wrong_weights
from qsgf.semantics.hierarchy import MaskHierarchy
from qsgf.semantics.pooling import Level


def nest_masks(masks: np.ndarray, containment: float = 0.9, max_object_fraction: float = 0.9) -> MaskHierarchy:
    """(N, H, W) bool masks in any order -> scene (the whole image), objects and parts, by the
    rule in the module docstring."""
    if masks.ndim != 3 or masks.dtype != bool:
        raise ValueError(f"masks must be a (N, H, W) bool array, got {masks.shape} {masks.dtype}")
    _, h, w = masks.shape
    areas = masks.sum((1, 2))
    order = [i for i in np.argsort(-areas, kind="stable") if 0 < areas[i] <= max_object_fraction * h * w]
    objects: list[np.ndarray] = []
    parts: list[tuple[np.ndarray, int]] = []  # (mask, index of its object in `objects`)
    for i in order:
        inside = np.array([(masks[i] & obj).sum() for obj in objects], dtype=np.int64)
        if len(inside) and inside.max() >= containment * areas[i]:
            owner = int(inside.argmax())
            parts.append((masks[i] & objects[owner], owner))
        else:
            objects.append(masks[i])
    stacked = [np.ones((h, w), dtype=bool), *objects, *(m for m, _ in parts)]
    levels = [Level.SCENE] + [Level.OBJECT] * len(objects) + [Level.PART] * len(parts)
    parents = [-1] + [0] * len(objects) + [1 + owner for _, owner in parts]
    return MaskHierarchy(np.stack(stacked), np.array(levels, dtype=np.int64), np.array(parents, dtype=np.int64))


def sam_checkpoint_file(checkpoint: str | os.PathLike | None, model_type: str) -> Path:
    """`checkpoint` as an existing file, else a one-line error naming the model type or --sam-checkpoint."""
    if model_type not in SAM_MODELS:
        raise ValueError(f"SAM model type must be one of {list(SAM_MODELS)}, got {model_type!r}")
    return require_file(checkpoint, f"a SAM {model_type} checkpoint (Meta's {SAM_MODELS[model_type]})", "--sam-checkpoint")


def load_sam(checkpoint: str | os.PathLike | None, model_type: str = "vit_b") -> torch.nn.Module:
    """A SAM model of `model_type` (vit_b, vit_l, vit_h) with the weights in `checkpoint`."""
    path = sam_checkpoint_file(checkpoint, model_type)
    try:
        from segment_anything import sam_model_registry
    except ImportError as err:
        raise RuntimeError("SAM masks need the segment-anything package: pip install 'qsgf[semantics]'") from err
    model = sam_model_registry[model_type]()
    # Loaded here rather than by the registry's `checkpoint=`, which has no map_location and so
    # fails on a CPU machine for a checkpoint saved from a GPU.
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        model.load_state_dict(state)
    except LOAD_ERRORS as err:
        raise wrong_weights(path, "--sam-checkpoint", f"SAM {model_type}", err) from err
    return model.eval()


class SamMasks:
    """Mask source: SAM's automatic masks of each RGB image, nested by `nest_masks`."""

    name = "sam"

    def __init__(
        self,
        model: torch.nn.Module,
        points_per_side: int = 32,
        containment: float = 0.9,
        max_object_fraction: float = 0.9,
        device: str | torch.device = "cpu",
        **generator_options,
    ):
        """`model` moves to `device` (a qsgf.devices spec), where segment_anything runs it;
        `generator_options` go to its SamAutomaticMaskGenerator (its own defaults otherwise:
        pred_iou_thresh 0.88, stability_score_thresh 0.95, box NMS 0.7)."""
        from segment_anything import SamAutomaticMaskGenerator

        model = model.to(resolve_device(device))
        self.generator = SamAutomaticMaskGenerator(model, points_per_side=points_per_side, **generator_options)
        self.containment = containment
        self.max_object_fraction = max_object_fraction

    @classmethod
    def from_options(cls, options: ModelOptions) -> SamMasks:
        return cls(load_sam(options.sam_checkpoint, options.sam_model), points_per_side=options.sam_points_per_side, device=options.device)

    def hierarchy(self, rgb: np.ndarray | None, segmentation: np.ndarray | None = None) -> MaskHierarchy:
        if rgb is None or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError("SAM masks need the view's RGB image as a (H, W, 3) uint8 array")
        with torch.no_grad():
            records = self.generator.generate(rgb)
        masks = np.stack([r["segmentation"] for r in records]) if records else np.zeros((0, *rgb.shape[:2]), dtype=bool)
        return nest_masks(masks.astype(bool), self.containment, self.max_object_fraction)
