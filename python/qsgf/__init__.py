"""qsgf: query-based semantic Gaussian fields for scene representation in robot RL.

The renderer (`qsgf.rasterize`) is a Rust tile rasterizer of 3D Gaussians with any number
of feature channels, differentiable through torch autograd. `qsgf.load_encoder` gives a
pretrained scene encoder (camera arrays -> z) and `qsgf.LatentObservation` wraps a
`qsgf.MultiViewEnv` so that any RL library sees [z, proprio] (qsgf.representation);
`qsgf.load_policy` gives a trained agent back with the env it acts in.
"""

from typing import TYPE_CHECKING

from qsgf._splat import get_num_threads, set_num_threads
from qsgf.render import RenderOutput, rasterize

if TYPE_CHECKING:
    from qsgf.envs.gym_env import MultiViewEnv
    from qsgf.pretrained import save_pretrained
    from qsgf.representation import Encoder, LatentObservation, load_encoder
    from qsgf.rl.policy import load_policy

# The RL-facing API is imported on first use, so that `import qsgf` stays as light as the renderer.
_LAZY = {
    "load_encoder": "qsgf.representation",
    "Encoder": "qsgf.representation",
    "LatentObservation": "qsgf.representation",
    "MultiViewEnv": "qsgf.envs.gym_env",
    "load_policy": "qsgf.rl.policy",
    "save_pretrained": "qsgf.pretrained",
}


def _register_gym_ids() -> None:
    """gymnasium ids for every task (qsgf.representation.register_ids), made at import so that
    gym.make("qsgf/robosuite-Lift-v0") needs nothing but `import qsgf`: gymnasium's import and
    the adapters' task tables, about a tenth of torch's import time; no simulator starts."""
    from qsgf.representation import register_ids

    register_ids()


_register_gym_ids()


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'qsgf' has no attribute {name!r}")


__all__ = [
    "rasterize",
    "RenderOutput",
    "set_num_threads",
    "get_num_threads",
    "load_encoder",
    "Encoder",
    "LatentObservation",
    "MultiViewEnv",
    "load_policy",
    "save_pretrained",
]
__version__ = "0.1.0"
