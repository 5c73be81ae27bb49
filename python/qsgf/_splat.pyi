"""Type stubs of the Rust extension (crates/splat-py). Arrays are numpy, C-contiguous.

Gaussians (means, quats, scales, opacities, features) share one dtype, float32 or float64;
cameras and the background are float64. Errors name the argument: TypeError for a wrong
type or dtype, ValueError for a wrong shape, layout or value.
"""

import numpy as np
import numpy.typing as npt

TILE_SIZE: int
ALPHA_MIN: float
ALPHA_MAX: float
T_MIN: float

class RenderTooLarge(ValueError, MemoryError):
    """A call whose tile-Gaussian pairs would need more bytes than the limit
    (QSGF_MAX_RENDER_BYTES, default 8 GiB), raised before they are allocated."""

class RasterState:
    """Saved by `forward` for `backward`: tile lists, per-pixel transmittance and stops."""

    @property
    def pairs(self) -> int:
        """Number of (tile, Gaussian) pairs over the batch."""
    @property
    def dtype(self) -> str: ...

def forward(
    means: npt.NDArray[np.floating],  # (B, N, 3)
    quats: npt.NDArray[np.floating],  # (B, N, 4), w x y z, any norm > 0
    scales: npt.NDArray[np.floating],  # (B, N, 3), activated
    opacities: npt.NDArray[np.floating],  # (B, N), activated
    features: npt.NDArray[np.floating],  # (B, N, C), C >= 1
    viewmats: npt.NDArray[np.float64],  # (B, 4, 4) world -> camera, OpenCV axes
    Ks: npt.NDArray[np.float64],  # (B, 3, 3) [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
    width: int,
    height: int,
    near: float = 0.01,
    eps2d: float = 0.3,
    background: npt.NDArray[np.float64] | None = None,  # (C,)
) -> tuple[np.ndarray, np.ndarray, np.ndarray, RasterState]:
    """Returns features (B, H, W, C), alpha (B, H, W), depth (B, H, W) and the state."""

def backward(
    state: RasterState,
    means: np.ndarray,
    quats: np.ndarray,
    scales: np.ndarray,
    opacities: np.ndarray,
    features: np.ndarray,
    grad_features: np.ndarray,  # (B, H, W, C)
    grad_alpha: np.ndarray,  # (B, H, W)
    grad_depth: np.ndarray,  # (B, H, W)
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Gradients for means, quats, scales, opacities, features (the inputs' shapes)."""

def set_num_threads(n: int) -> None: ...
def get_num_threads() -> int: ...
