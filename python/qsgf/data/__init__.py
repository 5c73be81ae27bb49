"""On-disk multi-view datasets (docs/DESIGN.md, "Datasets") and their collection."""

from qsgf.data.dataset import DatasetError, DatasetWriter, MultiViewDataset

__all__ = ["DatasetError", "DatasetWriter", "MultiViewDataset"]
