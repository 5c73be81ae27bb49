"""Any adapter as a gymnasium env whose observation is a dict of its cameras' arrays, the way a
qsgf dataset stores one step: rgb (V, H, W, 3) uint8, depth (V, H, W) metres, K (V, 3, 3),
cam2world (V, 4, 4), segmentation (V, H, W) int32 (the simulator's ids, named by the
adapter's `segmentation_table`), proprio (P,), and `object` (the privileged object state) where
the simulator gives one. Wrap it with `qsgf.LatentObservation` for [z, proprio].

Every task is a gymnasium id once qsgf is imported (qsgf.representation.register_ids).
`info["is_success"]` repeats `info["success"]` under the name gymnasium's and SB3's tools read,
and `render_mode="rgb_array"` gives the input views side by side."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from qsgf.envs.base import MAX_HORIZON, MAX_VIEWS, MultiViewObservation, check_count
from qsgf.envs.registry import make_env, simulator

MAX_IMAGE_SIDE = 2048  # as the commands' --size


def check_image_side(value, what: str) -> int:
    """`value` as an image side in pixels, 8..MAX_IMAGE_SIDE, or a one-line ValueError naming `what`."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 8 <= value <= MAX_IMAGE_SIDE:
        raise ValueError(f"{what}: an image side in pixels, an integer 8..{MAX_IMAGE_SIDE}, got {value!r}")
    return int(value)


class MultiViewEnv(gym.Env):
    """`env_id` ("robosuite:Lift", "maniskill:PickCube") rendered by the `views`-camera ring,
    or only its positions `ring_subset`, at width x height; `horizon` 0 keeps the task's own.
    Position `views` is the gripper's camera (robosuite), which `wrist` adds to the full ring."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}  # robosuite's and ManiSkill's control rate

    def __init__(
        self,
        env_id: str,
        views: int = 2,
        ring_subset: list[int] | None = None,
        width: int = 64,
        height: int = 64,
        horizon: int = 0,
        control_mode: str = "",
        seed: int = 0,
        mesh_detail: float = 1.0,
        render_mode: str | None = None,
        wrist: bool = False,
    ):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode: {render_mode!r} is not one of {self.metadata['render_modes']} (or None)")
        for name, value in (("width", width), ("height", height)):
            check_image_side(value, name)
        check_count(views, "views", MAX_VIEWS)
        check_count(horizon, "horizon", MAX_HORIZON)
        if isinstance(mesh_detail, bool) or not isinstance(mesh_detail, (int, float)) or not 0.01 <= mesh_detail <= 1.0:
            raise ValueError(f"mesh_detail: the share of the visual meshes' faces kept, 0.01..1.0, got {mesh_detail!r}")
        self.render_mode = render_mode
        options: dict[str, Any] = {"width": width, "height": height, "views": views}
        if mesh_detail < 1.0:  # robosuite: its robot's visual meshes simplified in the images
            options["mesh_detail"] = mesh_detail
        if ring_subset is not None:
            options["ring_subset"] = list(ring_subset)
        if not isinstance(wrist, bool):
            raise ValueError(f"wrist: True or False (the gripper's camera after the ring's), got {wrist!r}")
        if wrist or (ring_subset is not None and views in ring_subset):
            if not simulator(env_id).wrist_camera:
                raise ValueError(
                    f"wrist: {env_id}'s robot has no camera of its own here (ring position {views} is robosuite's gripper camera)"
                )
            options["wrist"] = wrist
        if horizon:
            options["horizon"] = horizon
        if control_mode:
            options["control_mode"] = control_mode
        self.adapter = make_env(env_id, **options)
        self.env_id = env_id
        self.ring_views = views  # cameras on the ring, of which ring_positions are rendered
        self.ring_positions = list(ring_subset) if ring_subset is not None else list(range(views)) + ([views] if wrist else [])
        first = self.adapter.reset(seed=seed)
        self._last_rgb = first.rgb
        V, H, W = first.depth.shape
        spaces = {
            "rgb": gym.spaces.Box(0, 255, (V, H, W, 3), np.uint8),
            "depth": gym.spaces.Box(0.0, np.inf, (V, H, W), np.float32),
            "K": gym.spaces.Box(-np.inf, np.inf, (V, 3, 3), np.float64),
            "cam2world": gym.spaces.Box(-np.inf, np.inf, (V, 4, 4), np.float64),
            "segmentation": gym.spaces.Box(0, np.iinfo(np.int32).max, (V, H, W), np.int32),
            "proprio": gym.spaces.Box(-np.inf, np.inf, first.proprio.shape, np.float32),
        }
        if "object" in first.extras:
            spaces["object"] = gym.spaces.Box(-np.inf, np.inf, first.extras["object"].shape, np.float32)
        self.observation_space = gym.spaces.Dict(spaces)
        low, high = self.adapter.action_bounds
        self.action_space = gym.spaces.Box(np.asarray(low, np.float32), np.asarray(high, np.float32), dtype=np.float32)

    @classmethod
    def for_encoder(cls, env_id: str, encoder, size: int = 64, **options) -> "MultiViewEnv":
        """The env rendering exactly the encoder's input cameras (its ring positions) at size x size."""
        return cls(env_id, views=encoder.ring_views, ring_subset=list(encoder.input_views) or None, width=size, height=size, **options)

    @property
    def horizon(self) -> int:
        return int(self.adapter.horizon)

    @staticmethod
    def arrays(obs: MultiViewObservation) -> dict[str, np.ndarray]:
        out = {
            "rgb": obs.rgb,
            "depth": obs.depth.astype(np.float32),
            "K": obs.K.astype(np.float64),
            "cam2world": obs.cam2world.astype(np.float64),
            "segmentation": obs.segmentation.astype(np.int32),
            "proprio": obs.proprio.astype(np.float32),
        }
        if "object" in obs.extras:
            out["object"] = np.asarray(obs.extras["object"], np.float32)
        return out

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        obs = self.adapter.reset(seed=seed)
        self._last_rgb = obs.rgb
        return self.arrays(obs), {}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.adapter.step(np.asarray(action, dtype=np.float64))
        self._last_rgb = obs.rgb
        info = {**info, "is_success": bool(info.get("success", False))}
        return self.arrays(obs), float(reward), bool(terminated), bool(truncated), info

    def render(self) -> np.ndarray | None:
        """With render_mode "rgb_array": the last observation's views side by side, (H, V * W, 3)
        uint8, as gymnasium's RecordVideo takes them; None otherwise."""
        if self.render_mode != "rgb_array":
            return None
        return np.concatenate(list(self._last_rgb), axis=1)

    def close(self):
        self.adapter.close()
