"""qsgf: query-based semantic Gaussian fields for scene representation in robot RL.

The renderer (`qsgf.rasterize`) is a Rust tile rasterizer of 3D Gaussians with any number
of feature channels, differentiable through torch autograd.
"""

from qsgf._splat import get_num_threads, set_num_threads
from qsgf.render import RenderOutput, rasterize

__all__ = ["rasterize", "RenderOutput", "set_num_threads", "get_num_threads"]
__version__ = "0.1.0"
