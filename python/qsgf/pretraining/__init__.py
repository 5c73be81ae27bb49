"""Pretraining of scene encoders (`qsgf pretrain`): QGFS and the baselines.

The library part, which RL and `qsgf.load_encoder` use:
- `config`: `PretrainConfig` and `resolve`, which fills it from the dataset in one read;
- `methods`: the method registry (name -> factory of a `PretrainMethod`) and `build_model`;
- `checkpoint`: `model.pt` and resume checkpoints (`load_model`);
- `samples`: the (input views, target view) samples of a dataset.

The commands' parts: `train` (the loop, logging, held-out evaluation) and `render` (`qsgf
render`'s novel views); nothing in the library imports them.
"""

from qsgf.pretraining.checkpoint import load_model
from qsgf.pretraining.config import DataSection, PretrainConfig, TrainSection, input_positions, resolve, scene_bounds
from qsgf.pretraining.methods import METHODS, build_model

__all__ = [
    "DataSection",
    "METHODS",
    "PretrainConfig",
    "TrainSection",
    "build_model",
    "input_positions",
    "load_model",
    "resolve",
    "scene_bounds",
]
