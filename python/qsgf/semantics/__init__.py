"""Hierarchical Semantics Encoding (HSE, paper section "Hierarchical Semantics Encoding"):
per-mask embeddings pooled into per-pixel feature maps over a scene / object / part
hierarchy (`pooling`, the MAP equation), compressed to 3 dimensions by an MLP autoencoder
(`autoencoder`, L_ae).

Masks come from a mask source (`masks`, the registry: the simulator's segmentation in
`simulator_masks`, or SAM in `sam`) as a `hierarchy.MaskHierarchy`, vectors from an
`embedders.Embedder` (CLIP in `clip`, EfficientNet-Lite0 in `efficientnet`, or text on
the simulator's names), both on masked crops (`crops`); `checkpoints` holds the model files a
user gives; `maps` runs it all over a dataset (`qsgf semantics`).
"""

from qsgf.semantics.autoencoder import SemanticAutoencoder, load_autoencoder, save_autoencoder, train_autoencoder
from qsgf.semantics.checkpoints import CheckpointError, ModelOptions
from qsgf.semantics.hierarchy import MaskHierarchy
from qsgf.semantics.pooling import MODES, Level, hierarchical_feature_map, pooled_regions
from qsgf.semantics.simulator_masks import SimulatorMasks

__all__ = [
    "Level",
    "MODES",
    "hierarchical_feature_map",
    "pooled_regions",
    "MaskHierarchy",
    "SimulatorMasks",
    "ModelOptions",
    "CheckpointError",
    "SemanticAutoencoder",
    "train_autoencoder",
    "save_autoencoder",
    "load_autoencoder",
]
