"""ManiSkill3 (SAPIEN) tasks as multi-view RGBD observations: one env on the CPU, or many in one
GPU simulation.

The paper's ManiSkill tasks: StackCube, PickSingleYCB, PlugCharger, OpenCabinetDrawer (the
paper's OpenDrawer), TurnFaucet; PickSingleEGAD exists only in ManiSkill2, whose SAPIEN 2 cannot
be installed beside ManiSkill3's SAPIEN 3 (both are the `sapien` package), so it is not offered.
Tasks that ship their assets run offline; the others fail with the asset to download.

Cameras: the task's own sensors are replaced by V views on a ring around the workspace
(default V = 2, the paper's two global cameras; V = 12 gives the pretraining ring), each
looking at the workspace centre. Conversions made here, once: depth from int16 millimetres to
float32 metres (0 = no surface); cam2world = inverse of `extrinsic_cv` (OpenCV axes; ManiSkill's
`cam2world_gl` uses OpenGL axes); segmentation ids as ManiSkill numbers them (0 = background),
named through `segmentation_id_map`: links get their articulation as object (the robot, a
cabinet) and their own name as part; rigid actors are objects of one part.

`views=0` renders nothing (ManiSkill's `state_dict` observation, render backend "none"): the
observation is then `proprio` (qpos, qvel) and `extras["object"]`, ManiSkill's `extra`
observation flattened (tcp pose, object poses, goal positions); together they are ManiSkill's
flat `state` observation, the privileged low-dimensional state of the `lowdim` encoder.

`device="cuda[:N]"` simulates `num_envs` copies of the task together on that GPU (ManiSkill3's
PhysX GPU backend) and renders their cameras in one batch there; the CPU simulates one env
(ManiSkill's CPU physics takes no more, so a CPU run vectorises over processes instead). The
single-env methods (`reset`, `step`, ...) read env 0; `reset_batch` and `step_batch` give every
env's arrays at once as tensors on the simulation's device (`qsgf.rl.latent_env.LatentVectorEnv`
is the gymnasium vector env over them).

Rendering needs a Vulkan driver with descriptor indexing: on Debian 12, Mesa 25's lavapipe
from bookworm-backports (scripts/install-vulkan.sh); VK_ICD_FILENAMES points SAPIEN at it.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from qsgf.envs.base import (
    MAX_HORIZON,
    MAX_VIEWS,
    MultiViewObservation,
    SegmentationTable,
    check_count,
    check_ring_positions,
    ring_camera_names,
)

LAVAPIPE_ICD = Path("/usr/share/vulkan/icd.d/lvp_icd.json")
if LAVAPIPE_ICD.exists() and "VK_ICD_FILENAMES" not in os.environ and "VK_DRIVER_FILES" not in os.environ:
    os.environ["VK_ICD_FILENAMES"] = str(LAVAPIPE_ICD)

# Our names -> ManiSkill3 ids; the paper's names as aliases.
TASKS = {
    "StackCube": "StackCube-v1",
    "PickSingleYCB": "PickSingleYCB-v1",
    "PlugCharger": "PlugCharger-v1",
    "OpenCabinetDrawer": "OpenCabinetDrawer-v1",
    "TurnFaucet": "TurnFaucet-v1",
    "PickCube": "PickCube-v1",
    "PushCube": "PushCube-v1",
    "PullCube": "PullCube-v1",
    "PegInsertionSide": "PegInsertionSide-v1",
    "LiftPegUpright": "LiftPegUpright-v1",
    "PokeCube": "PokeCube-v1",
}
ALIASES = {"OpenDrawer": "OpenCabinetDrawer", "PickYCB": "PickSingleYCB"}
NOT_IN_MANISKILL3 = {"PickSingleEGAD", "PickEGAD"}


def ring_poses(views: int, radius: float = 0.6, height: float = 0.4, target=(-0.1, 0.0, 0.05)) -> list[tuple[list[float], list[float]]]:
    """(eye, target) of `views` cameras facing the robot from the workspace's far side (+x):
    two views look from front-left and front-right (+-40 degrees about +x); a larger ring
    starts with the pair either side of +x (positions 0 and 1: the encoder's input cameras)
    and goes round."""
    if views == 1:
        angles = [0.0]
    elif views == 2:
        angles = [-40.0, 40.0]
    else:
        angles = [(i - 0.5) * 360.0 / views for i in range(views)]
    eyes = [
        [target[0] + radius * math.cos(math.radians(a)), target[1] + radius * math.sin(math.radians(a)), target[2] + height] for a in angles
    ]
    return [(eye, list(target)) for eye in eyes]


def _import_maniskill():
    # SAPIEN loads GL libraries that make a later MuJoCo EGL context fail (gladLoadGL error),
    # so that both simulators work in one process, MuJoCo (if installed) is loaded first.
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import mujoco  # noqa: F401
    except ImportError:
        pass
    try:
        import gymnasium  # noqa: F401
        import mani_skill.envs  # noqa: F401  (registers the tasks)
        from mani_skill.utils.registration import REGISTERED_ENVS
    except ImportError as err:
        raise RuntimeError("ManiSkill tasks need mani-skill 3.0.x: pip install 'mani-skill==3.0.1' 'numpy<2'") from err
    return REGISTERED_ENVS


def missing_assets(ms_id: str) -> list[str]:
    """ManiSkill data sources the task needs that are not under MS_ASSET_DIR."""
    from mani_skill.utils.assets import data
    from mani_skill.utils.registration import REGISTERED_ENVS

    missing = []
    for group in REGISTERED_ENVS[ms_id].asset_download_ids:
        ids = [group] if group in data.DATA_SOURCES else data.expand_data_group_into_individual_data_source_ids(group)
        if not all(data.is_data_source_downloaded(i) for i in ids):
            missing.append(group)
    return missing


class ManiSkillAdapter:
    """A ManiSkill3 environment with V ring cameras: one env with CPU physics and rendering, or
    `num_envs` envs simulated and rendered together on a CUDA `device`."""

    # The table-top scene's table surface (z = 0) around the robot at x = -0.615, 0.8 m up.
    workspace = (-0.8, -0.6, -0.02, 0.5, 0.6, 0.8)

    def __init__(
        self,
        task: str,
        cameras: list[str] | None = None,
        width: int = 128,
        height: int = 128,
        views: int = 2,
        fov: float = 1.0,
        control_mode: str = "pd_joint_delta_pos",
        horizon: int | None = None,
        ring_subset: list[int] | None = None,
        num_envs: int = 1,
        device: str = "cpu",
    ):
        import torch

        task = ALIASES.get(task, task)
        if task in NOT_IN_MANISKILL3:
            raise ValueError(
                f"{task} exists only in ManiSkill2, whose SAPIEN 2 cannot be installed beside ManiSkill3's SAPIEN 3; "
                f"available tasks: {sorted(TASKS)}"
            )
        if task not in TASKS:
            raise ValueError(f"unknown ManiSkill task {task!r}; known: {sorted(TASKS)} (aliases {sorted(ALIASES)})")
        if cameras:
            raise ValueError("ManiSkill tasks take `views` (ring cameras), not camera names")
        check_count(views, "views", MAX_VIEWS)  # 0: no cameras, the state observation only
        if horizon is not None:
            check_count(horizon, "horizon", MAX_HORIZON)
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.device = torch.device(device)
        if self.device.type not in ("cpu", "cuda"):
            raise ValueError(f"device must be a CPU or CUDA torch device, got {device!r}")
        if self.device.type == "cpu" and num_envs != 1:
            raise ValueError(
                f"num_envs = {num_envs} needs ManiSkill's GPU simulation (device cuda); its CPU physics simulates one env per process"
            )
        registry = _import_maniskill()
        ms_id = TASKS[task]
        missing = missing_assets(ms_id)
        if missing:
            raise RuntimeError(
                f"{ms_id} needs the ManiSkill assets {missing}, which are not under "
                f"{os.environ.get('MS_ASSET_DIR', '~/.maniskill/data')}. Download them with "
                + " and ".join(f"`python -m mani_skill.utils.download_asset {m}`" for m in missing)
                + " (or copy them there and set MS_ASSET_DIR)."
            )
        from mani_skill.sensors.camera import CameraConfig
        from mani_skill.utils import sapien_utils

        # ring_subset: only these positions of the `views` ring, named as in the full ring.
        positions = list(range(views)) if ring_subset is None else check_ring_positions(list(ring_subset), views, wrist=False)
        poses = [ring_poses(views)[i] for i in positions]
        names = ring_camera_names(positions)

        base = registry[ms_id].cls

        class WithRingCameras(base):  # the task with our cameras instead of its own sensors
            @property
            def _default_sensor_configs(self):
                return [
                    CameraConfig(n, sapien_utils.look_at(eye, target), width, height, fov, 0.01, 100)
                    for n, (eye, target) in zip(names, poses)
                ]

            @property
            def _default_human_render_camera_configs(self):
                return []

        self.env_id = f"maniskill:{task}"
        self.camera_names = names
        self.width, self.height = width, height
        self.horizon = horizon or registry[ms_id].max_episode_steps or 100
        self.num_envs = num_envs
        on_gpu = "cpu" if self.device.type == "cpu" else f"cuda:{self.device.index or 0}"
        try:
            # views=0: the state observation only, nothing rendered (render_backend "none").
            self._env = WithRingCameras(
                obs_mode="rgb+depth+segmentation" if names else "state_dict",
                sim_backend="physx_cpu" if on_gpu == "cpu" else on_gpu,
                render_backend=on_gpu if names else "none",
                num_envs=num_envs,
                control_mode=control_mode,
            )
        except RuntimeError as err:
            if "physical device" in str(err) or "Vulkan" in str(err) or "vk" in str(err).lower():
                raise RuntimeError(
                    f"SAPIEN cannot render: {err}. It needs a Vulkan driver with descriptor indexing: "
                    "on Debian 12 run `sudo bash scripts/install-vulkan.sh` (Mesa 25 lavapipe from bookworm-backports)."
                ) from err
            raise
        space = self._env.action_space
        self._low, self._high = np.asarray(space.low, dtype=np.float64).reshape(-1), np.asarray(space.high, dtype=np.float64).reshape(-1)
        self.action_dim = int(self._low.shape[0])
        self._steps = 0
        self.segmentation_table: SegmentationTable = self._table()  # known before the first reset

    def _table(self) -> SegmentationTable:
        table: SegmentationTable = {0: ("background", "background")}
        for i, obj in self._env.unwrapped.segmentation_id_map.items():
            name = str(getattr(obj, "name", f"id{i}"))
            art = getattr(obj, "articulation", None)
            table[int(i)] = (str(art.name), name) if art is not None else (name, name)
        return table

    def _arrays(self, obs: dict[str, Any]) -> dict[str, Any]:
        """Every env's step as a qsgf dataset stores one, tensors on the simulation's device with
        the envs first: rgb (N, V, H, W, 3) uint8, depth (N, V, H, W) float32 metres,
        segmentation (N, V, H, W) int32, K (N, V, 3, 3) and cam2world (N, V, 4, 4) float64,
        proprio (N, P) float32, and `object` (N, D) float32 when nothing is rendered."""
        import torch

        n, h, w = self.num_envs, self.height, self.width
        data = [obs["sensor_data"][cam] for cam in self.camera_names]
        params = [obs["sensor_param"][cam] for cam in self.camera_names]
        empty = lambda *shape, dtype: torch.zeros((n, 0, *shape), dtype=dtype, device=self.device)  # noqa: E731
        if data:
            ext = torch.stack([p["extrinsic_cv"] for p in params], 1).to(torch.float64)
            bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64, device=ext.device).expand(*ext.shape[:2], 1, 4)
            arrays = {
                "rgb": torch.stack([d["rgb"] for d in data], 1),
                "depth": torch.stack([d["depth"][..., 0] for d in data], 1).to(torch.float32) / 1000.0,
                "segmentation": torch.stack([d["segmentation"][..., 0] for d in data], 1).to(torch.int32),
                "K": torch.stack([p["intrinsic_cv"] for p in params], 1).to(torch.float64),
                "cam2world": torch.linalg.inv(torch.cat([ext, bottom], 2)),
            }
        else:
            arrays = {
                "rgb": empty(h, w, 3, dtype=torch.uint8),
                "depth": empty(h, w, dtype=torch.float32),
                "segmentation": empty(h, w, dtype=torch.int32),
                "K": empty(3, 3, dtype=torch.float64),
                "cam2world": empty(4, 4, dtype=torch.float64),
            }
        agent = obs["agent"]
        arrays["proprio"] = torch.cat([agent["qpos"], agent["qvel"]], 1).to(torch.float32)
        if not self.camera_names:
            # The task's privileged state: ManiSkill's `extra` observation (tcp pose, object
            # poses, goals), which with `proprio` makes up its flat `state` observation.
            arrays["object"] = torch.cat([v.reshape(n, -1).to(torch.float32) for v in obs["extra"].values()], 1)
        return arrays

    def _convert(self, obs: dict[str, Any]) -> MultiViewObservation:
        """Env 0's step as numpy arrays."""
        first = {k: v[0].cpu().numpy() for k, v in self._arrays(obs).items()}
        extras = {"object": first.pop("object")} if "object" in first else {}
        return MultiViewObservation(
            rgb=first["rgb"],
            depth=first["depth"],
            K=first["K"],
            cam2world=first["cam2world"],
            segmentation=first["segmentation"],
            proprio=first["proprio"],
            extras=extras,
        )

    def reset_batch(self, seed: int | None = None, env_idx=None) -> dict[str, Any]:
        """Resets every env (`env_idx` None) or the envs `env_idx` (a tensor of indices; the
        others keep their state) and returns every env's arrays (see `_arrays`). A seed resets
        all envs, each from its own seed derived from it."""
        obs, _ = self._env.reset(seed=seed, options={} if env_idx is None else {"env_idx": env_idx})
        return self._arrays(obs)

    def step_batch(self, actions) -> tuple[dict[str, Any], Any, Any, Any]:
        """One step of every env with `actions` (N, action_dim): (arrays, reward (N,),
        terminated (N,) bool, success (N,) bool), tensors on the simulation's device. Keeps no
        horizon: the caller counts steps."""
        import torch

        actions = torch.as_tensor(actions, dtype=torch.float32, device=self.device)
        if actions.shape != (self.num_envs, self.action_dim):
            raise ValueError(f"actions must have shape ({self.num_envs}, {self.action_dim}), got {tuple(actions.shape)}")
        obs, reward, terminated, _, info = self._env.step(actions)
        flat = lambda t: torch.as_tensor(t, device=self.device).reshape(self.num_envs)  # noqa: E731
        return self._arrays(obs), flat(reward).float(), flat(terminated).bool(), flat(info["success"]).bool()

    def reset(self, seed: int | None = None) -> MultiViewObservation:
        obs, _ = self._env.reset(seed=seed)
        self._steps = 0
        self.segmentation_table = self._table()  # tasks that reconfigure on reset change it
        return self._convert(obs)

    def observe_state(self, state: dict, action: np.ndarray | None = None) -> tuple[MultiViewObservation, float, bool]:
        """Sets the simulator to `state` ({"actors": {name: pose and velocities},
        "articulations": {name: ...}}, as ManiSkill's trajectory files store it) and renders
        it; returns the observation, the task's reward for `action` there, and success."""
        import torch

        env = self._env.unwrapped
        env.set_state_dict({kind: {k: torch.as_tensor(np.asarray(v))[None] for k, v in items.items()} for kind, items in state.items()})
        obs = env.get_obs()
        info = env.get_info()
        reward = 0.0
        if action is not None:
            reward = float(np.asarray(env.get_reward(obs=obs, action=torch.as_tensor(action)[None], info=info)).reshape(-1)[0])
        return self._convert(obs), reward, bool(np.asarray(info["success"]).reshape(-1)[0])

    def step(self, action: np.ndarray) -> tuple[MultiViewObservation, float, bool, bool, dict[str, Any]]:
        import torch

        if self.num_envs != 1:
            raise ValueError(f"step is one env's; this adapter simulates {self.num_envs}: use step_batch")
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (self.action_dim,):
            raise ValueError(f"action must have shape ({self.action_dim},), got {action.shape}")
        obs, reward, terminated, truncated, info = self._env.step(torch.as_tensor(action[None], device=self.device))
        self._steps += 1
        first = lambda v: torch.as_tensor(v).reshape(-1)[0].item()  # noqa: E731
        truncated = bool(first(truncated)) or self._steps >= self.horizon
        clean = {k: (first(v) if isinstance(v, torch.Tensor) and v.numel() == 1 else v) for k, v in info.items()}
        return (
            self._convert(obs),
            float(first(reward)),
            bool(first(terminated)),
            truncated,
            {**clean, "success": bool(first(info["success"]))},
        )

    def tcp_position(self) -> np.ndarray:
        """The tool centre point's world position (m)."""
        return self._env.unwrapped.agent.tcp.pose.p[0].cpu().numpy().astype(np.float64)

    @property
    def translation_scale(self) -> float:
        """Metres per unit of the ee-delta arm controller's translation command (its frame is
        the robot's root, which must be aligned with the world for world-frame targets)."""
        agent = self._env.unwrapped.agent
        config = agent.controller.controllers["arm"].config
        if not hasattr(config, "pos_upper") or not getattr(config, "use_delta", False):
            raise ValueError(f"{self.env_id}: the arm controller {type(config).__name__} takes no ee translation deltas")
        if not np.allclose(agent.robot.pose.q[0].cpu().numpy(), [1, 0, 0, 0], atol=1e-6):
            raise ValueError(f"{self.env_id}: the robot's root is rotated; ee-delta commands are not world-frame translations")
        return float(config.pos_upper)

    def sample_action(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(self._low, self._high)

    @property
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self._low, self._high

    def sim_state(self) -> np.ndarray:
        """The flattened simulator state, to replay or re-render a step later."""
        return self._env.unwrapped.get_state()[0].cpu().numpy().astype(np.float64)

    def versions(self) -> dict[str, str]:
        import mani_skill
        import sapien

        return {"mani_skill": mani_skill.__version__, "sapien": sapien.__version__}

    def close(self) -> None:
        self._env.close()
