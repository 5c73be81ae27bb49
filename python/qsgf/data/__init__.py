"""On-disk multi-view datasets (docs/DESIGN.md, "Datasets") and their collection: `dataset`
(the format, writer and reader), `collect` (`qsgf collect`), `scripted` (the robosuite
demonstrators), `demos` (ManiSkill's motion-planning demonstrations), `robomimic_export`
(robomimic's layout both ways, re-rendering stored states), `sheets` (contact sheets)."""

from qsgf.data.dataset import DatasetError, DatasetWriter, MultiViewDataset

__all__ = ["DatasetError", "DatasetWriter", "MultiViewDataset"]
