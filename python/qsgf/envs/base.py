"""The multi-view observation type and the adapter interface shared by all simulators.

Conventions (docs/DESIGN.md): images uint8 (H, W, 3) top row first; depth float32 metres
along the optical axis, 0 where there is no surface; K (3, 3) in pixels; cam2world (4, 4)
in OpenCV axes (x right, y down, z forward); segmentation int32 ids, 0 = background, with a
table id -> (object, part) names.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

# Segmentation table: id -> (object name, part name). Id 0 is always ("background", "background").
SegmentationTable = dict[int, tuple[str, str]]

MAX_VIEWS = 64  # cameras on a ring, as `qsgf collect --views` bounds them (qsgf.cli.FLAG_BOUNDS)
MAX_HORIZON = 100_000  # steps of an episode, as the RL config's env.horizon bounds them


def check_count(value, what: str, high: int) -> int:
    """`value` as an integer 0..high, or a one-line ValueError naming `what`."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 0 <= value <= high:
        raise ValueError(f"{what}: an integer 0..{high}, got {value!r}")
    return int(value)


@dataclass
class MultiViewObservation:
    """One time step seen by V cameras."""

    rgb: np.ndarray  # (V, H, W, 3) uint8
    depth: np.ndarray  # (V, H, W) float32 metres
    K: np.ndarray  # (V, 3, 3) float64
    cam2world: np.ndarray  # (V, 4, 4) float64
    segmentation: np.ndarray  # (V, H, W) int32
    proprio: np.ndarray  # (P,) float32
    extras: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        v, h, w = self.depth.shape
        expected = {"rgb": (v, h, w, 3), "K": (v, 3, 3), "cam2world": (v, 4, 4), "segmentation": (v, h, w)}
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"MultiViewObservation.{name} has shape {getattr(self, name).shape}, expected {shape}")


class EnvAdapter(Protocol):
    """What collection and RL code needs from a simulator."""

    env_id: str
    camera_names: list[str]
    action_dim: int
    segmentation_table: SegmentationTable
    # World box (xmin, ymin, zmin, xmax, ymax, zmax) holding the robot and the task's objects:
    # scene representations model what is inside it (floor and walls beyond are left out).
    workspace: tuple[float, float, float, float, float, float]

    def reset(self, seed: int | None = None) -> MultiViewObservation: ...

    def step(self, action: np.ndarray) -> tuple[MultiViewObservation, float, bool, bool, dict[str, Any]]:
        """Returns (observation, reward, terminated, truncated, info); info["success"] is a bool."""

    def sample_action(self, rng: np.random.Generator) -> np.ndarray: ...

    @property
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) of the action vector."""

    def versions(self) -> dict[str, str]: ...

    def close(self) -> None: ...


WRIST_CAMERA = "wrist"  # the name datasets give the gripper's own camera (robosuite's robot0_eye_in_hand)


def ring_camera_names(positions: list[int], views: int | None = None) -> list[str]:
    """The adapters' camera names of ring positions (both simulators): ring{i}; with the
    ring's size `views`, position `views` (one past the ring) is the gripper's camera, "wrist"."""
    return [WRIST_CAMERA if p == views else f"ring{p}" for p in positions]


def check_ring_positions(positions: list[int], views: int, wrist: bool) -> list[int]:
    """`positions` when they index the `views` ring, each once; `wrist`: the adapter has the
    gripper's camera, which is position `views`. A one-line error naming ring_subset otherwise."""
    top = views + 1 if wrist else views
    if any(isinstance(p, bool) or not isinstance(p, (int, np.integer)) or not 0 <= p < top for p in positions) or len(
        set(positions)
    ) != len(positions):
        where = f"positions 0..{views - 1}" + (f" and {views} (the gripper's camera)" if wrist else "")
        raise ValueError(f"ring_subset must index the {views} ring views ({where}), each once, got {list(positions)}")
    return [int(p) for p in positions]
