"""Hierarchical Semantics Encoding (HSE, paper section "Hierarchical Semantics Encoding"):
per-mask embeddings pooled into per-pixel feature maps over a scene / object / part
hierarchy (`pooling`), compressed to 3 dimensions by an MLP autoencoder (`autoencoder`)."""

from qsgf.semantics.autoencoder import SemanticAutoencoder, load_autoencoder, save_autoencoder, train_autoencoder
from qsgf.semantics.pooling import MODES, Level, hierarchical_feature_map

__all__ = [
    "Level",
    "MODES",
    "hierarchical_feature_map",
    "SemanticAutoencoder",
    "train_autoencoder",
    "save_autoencoder",
    "load_autoencoder",
]
