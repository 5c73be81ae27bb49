"""On-disk multi-view datasets (shared/DESIGN.md, "Data") and their collection."""

from qsgf.data.dataset import DatasetError, DatasetWriter, MultiViewDataset

__all__ = ["DatasetError", "DatasetWriter", "MultiViewDataset"]
