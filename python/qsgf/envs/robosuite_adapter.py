"""robosuite (MuJoCo) tasks as multi-view RGBD observations: Lift, Can, Square, Transport.

The cameras are rendered here with `qsgf.envs.mujoco_camera` (RGB, metric depth and geom
segmentation in two passes, equal to mujoco.Renderer's three) rather than through robosuite's
camera observations: with MuJoCo 3.x, robosuite 1.5.2's `get_real_depth_map` misreads the
depth buffer by ~0.5 % (the table top at 0.8 m unprojects to 0.805 m from the front view),
while mujoco.Renderer's depth puts it at 0.8000 m from every camera. Images come top row first; `get_camera_extrinsic_matrix`
gives camera->world in OpenCV axes; segmentation stores geom id + 1, so 0 is background. The
table names each id's object (the robosuite model instance owning the geom - Panda0,
PandaGripper0_right, cube, ... - or, for arena geoms, the top-level body) and part (the
MuJoCo body of the geom: an arm link, a finger, the nut's handle). Sites and collision geoms
(group 0) are not rendered, as in robosuite's own cameras.

A ring of `views` free cameras around the table (`views` other than 2, or any `ring_subset`)
replaces the named ones; ring position `views`, one past the ring, is the gripper's own camera
(`robot0_eye_in_hand`, `wrist`), whose pose is read from the simulator at every step.

`views=0` renders nothing: the observation is then robomimic's low-dimensional state alone
(`proprio`: each robot's eef position, eef quaternion and gripper joint positions;
`extras["object"]`: the task's object state), which is what privileged-state RL needs and
steps several times faster. The episode length defaults to robomimic's rollout horizon.

Kept fast and flat in memory, as measured on CPU (docs/DESIGN.md): hard_reset=False
(a hard reset grows memory ~330 MB each time), no multisampling and no reflections on the
sensor cameras. MuJoCo renders with MUJOCO_GL=egl unless the caller chose another backend.
"""

from __future__ import annotations

import os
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

os.environ.setdefault("MUJOCO_GL", "egl")

# How far the ring cameras stand from the table's centre, metres (1.0 where not listed). On
# Lift the whole task happens within a few centimetres of the centre: at 1.0 m the cube is 3
# pixels wide at 64x64 and its start positions differ by 1-2 pixels; at 0.7 m it is 4-5 pixels
# wide, with the arm seen from the moment it comes down to the cube.
RING_DISTANCE = {"Lift": 0.7}

# Task -> robots; the paper's names as aliases.
TASKS: dict[str, Any] = {
    "Lift": "Panda",
    "PickPlaceCan": "Panda",
    "NutAssemblySquare": "Panda",
    "TwoArmTransport": ["Panda", "Panda"],
}
ALIASES = {"Can": "PickPlaceCan", "Square": "NutAssemblySquare", "Transport": "TwoArmTransport"}
# robomimic's rollout horizons (its configs' experiment.rollout.horizon): the default episode length.
# The gripper's own camera in robosuite's Panda models, ring position `views` of a ring (qsgf.envs.base.WRIST_CAMERA)
WRIST_MODEL_CAMERA = "robot0_eye_in_hand"
HORIZONS = {"Lift": 400, "PickPlaceCan": 400, "NutAssemblySquare": 400, "TwoArmTransport": 700}
# robomimic's low-dimensional proprioception, per robot (robot{i}_...) and its sizes for the
# Panda: the `proprio` of every observation, in this order.
PROPRIO_KEYS = {"eef_pos": 3, "eef_quat": 4, "gripper_qpos": 2}


def proprio_keys(proprio: np.ndarray) -> dict[str, np.ndarray]:
    """robomimic's observation keys (robot0_eef_pos, ...) of `proprio` (..., 9 x robots)."""
    per_robot = sum(PROPRIO_KEYS.values())
    if proprio.shape[-1] % per_robot:
        raise ValueError(f"proprio: expected a multiple of {per_robot} numbers per step, got {proprio.shape[-1]}")
    out, i = {}, 0
    for r in range(proprio.shape[-1] // per_robot):
        for key, size in PROPRIO_KEYS.items():
            out[f"robot{r}_{key}"] = proprio[..., i : i + size]
            i += size
    return out


DEFAULT_CAMERAS = ["agentview", "frontview"]
MUJOCO_RANGE = ((3, 3), (3, 10))  # robosuite 1.5.2 loads models with 3.3 <= mujoco < 3.10


def import_robosuite():
    """robosuite and its controller utilities, imported with its logging quiet, after checking
    that MuJoCo is there and of a version it runs with; a one-line error otherwise."""
    try:
        import mujoco
    except ImportError as err:
        raise RuntimeError("robosuite tasks need MuJoCo: pip install 'mujoco>=3.3,<3.10' robosuite==1.5.2") from err
    version = tuple(int(x) for x in mujoco.__version__.split(".")[:2])
    if not (MUJOCO_RANGE[0] <= version < MUJOCO_RANGE[1]):
        raise RuntimeError(
            f"mujoco {mujoco.__version__} is installed, but robosuite 1.5.2 needs 3.3 <= mujoco < 3.10 "
            "(newer versions fail in its model loading): pip install 'mujoco>=3.3,<3.10'"
        )
    import logging

    # robosuite logs a page of warnings when imported (no private macro file, optional robot
    # models) and a line per env created: none of it is for a qsgf user. Errors still show.
    logging.disable(logging.WARNING)
    try:
        import robosuite
        from robosuite.utils import camera_utils
    except ImportError as err:
        raise RuntimeError("robosuite is not installed: pip install robosuite==1.5.2") from err
    finally:
        logging.disable(logging.NOTSET)
    logging.getLogger("robosuite_logs").setLevel(logging.ERROR)
    return robosuite, camera_utils


def make_kwargs(task: str, horizon: int | None = None, control_freq: int = 20, model_seed: int = 0) -> dict[str, Any]:
    """The keyword arguments of `robosuite.make(task, ...)` for the simulation qsgf runs: no
    robosuite cameras (qsgf renders its own), the object state observed, soft resets, and the
    scene built from `model_seed` (docs/DESIGN.md, "Simulator settings"). What a robomimic export
    records as its env_kwargs, so that robosuite rebuilds the same env."""
    return {
        "robots": TASKS[task],
        "has_renderer": False,
        "has_offscreen_renderer": False,
        "use_camera_obs": False,
        "use_object_obs": True,
        "hard_reset": False,
        "horizon": horizon or HORIZONS[task],
        "control_freq": control_freq,
        "ignore_done": False,
        # robosuite draws some of the scene once, when it builds the model, from the env's
        # generator: Lift's cube size (half-sides 2.0-2.2 cm, each drawn). Unseeded, every
        # process had another cube, so a policy was evaluated on another cube than its
        # demonstrations held (measured: one IQL checkpoint 0.75-1.00 over 20 episodes from
        # process to process). Seeded, every process builds the same scene; `reset(seed)` then
        # reseeds placements and joint noise.
        "seed": model_seed,
    }


class RobosuiteAdapter:
    """One robosuite environment with V cameras, RGB + depth + element segmentation."""

    def __init__(
        self,
        task: str,
        cameras: list[str] | None = None,
        width: int = 128,
        height: int = 128,
        views: int | None = None,
        horizon: int | None = None,
        control_freq: int = 20,
        ring_subset: list[int] | None = None,
        model_seed: int = 0,
        mesh_detail: float = 1.0,
        wrist: bool = False,
    ):
        task = ALIASES.get(task, task)
        if task not in TASKS:
            raise ValueError(f"unknown robosuite task {task!r}; known: {sorted(TASKS)} (aliases {sorted(ALIASES)})")
        if width < 8 or height < 8:
            raise ValueError(f"camera images must be at least 8x8, got {width}x{height}")
        suite, self._cu = import_robosuite()
        self.env_id = f"robosuite:{task}"
        if views is not None and cameras:
            raise ValueError("give either camera names or a number of ring views, not both")
        if views is not None:
            check_count(views, "views", MAX_VIEWS)  # 0: no cameras, low-dimensional state only
        if horizon is not None and check_count(horizon, "horizon", MAX_HORIZON) < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self._ring = views
        if not isinstance(wrist, bool):
            raise ValueError(f"wrist: True or False (the gripper's camera after the ring's), got {wrist!r}")
        if wrist and not views:
            raise ValueError(f"wrist: the gripper's camera is rendered after a camera ring: give views (--views N), got views {views}")
        # ring_subset: render only these positions of the `views` ring (e.g. an RL agent's two
        # input cameras of a 12-view pretraining ring), named as in the full ring. Position
        # `views`, one past the ring, is the gripper's own camera (robot0_eye_in_hand), which
        # `wrist` adds to the full ring.
        self._ring_positions = list(range(views)) + ([views] if wrist else []) if views else []
        if ring_subset is not None:
            if not views:
                raise ValueError(
                    "ring_subset selects positions of a camera ring: give views (--views N, N other than 2, which means "
                    f"robosuite's named cameras), got views {views}"
                )
            self._ring_positions = check_ring_positions(list(ring_subset), views, wrist=True)
            if wrist and views not in self._ring_positions:
                raise ValueError(f"wrist: the gripper's camera is ring position {views}; add it to ring_subset {list(ring_subset)}")
        self.camera_names = ring_camera_names(self._ring_positions, views) if views is not None else list(cameras or DEFAULT_CAMERAS)
        self.horizon = horizon or HORIZONS[task]
        self.width, self.height = width, height
        try:
            self._env = suite.make(task, **make_kwargs(task, self.horizon, control_freq, model_seed))
        except ValueError as err:
            raise ValueError(f"{self.env_id}: {err}") from err
        sim = self._env.sim
        model = sim.model._model
        known = [model.camera(i).name for i in range(model.ncam)]
        wanted = [WRIST_MODEL_CAMERA] if views in self._ring_positions else [] if self._ring else self.camera_names
        unknown = [c for c in wanted if c not in known]
        if unknown:
            raise ValueError(f"{self.env_id} has no camera {unknown}; its cameras: {known}")
        import mujoco

        self._camera = None  # no cameras (views=0): low-dimensional state only, nothing rendered
        # mesh_detail < 1: rendered from a twin whose visual meshes keep that share of their faces
        # (qsgf.envs.mesh_detail); the simulation keeps every mesh.
        self.mesh_detail = float(mesh_detail)
        self._twin = None
        if self.camera_names:
            model.vis.quality.offsamples = 0
            model.mat_reflectance[:] = 0
            model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
            model.vis.global_.offheight = max(model.vis.global_.offheight, height)
            if self.mesh_detail < 1.0:
                from qsgf.envs.mesh_detail import RenderTwin

                self._twin = RenderTwin(model, sim.model.get_xml(), self.mesh_detail)
            try:
                from qsgf.envs.mujoco_camera import MujocoCamera

                self._camera = MujocoCamera(self._twin.model if self._twin else model, height, width)
            except Exception as err:
                raise RuntimeError(
                    f"MuJoCo cannot render (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {err}. "
                    "Install the system renderer: apt-get install libegl1 libgl1-mesa-dri "
                    "(or libosmesa6 and MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa)."
                ) from err
        self._scene_option = mujoco.MjvOption()
        self._scene_option.sitegroup[:] = 0
        self._scene_option.geomgroup[0] = 0  # robosuite's collision geoms; its visual geoms are group 1
        # (MuJoCo camera, the model's camera name) per rendered camera; a free ring camera has no name
        self._cameras = (
            [self._ring_camera(i, views) for i in self._ring_positions] if views else [self._fixed_camera(c) for c in self.camera_names]
        )
        low, high = self._env.action_spec
        self._action_low, self._action_high = np.asarray(low), np.asarray(high)
        self.action_dim = int(self._action_low.shape[0])
        self.segmentation_table = self._segmentation_table()
        self.workspace = self._workspace()
        self._robot_prefixes = [r.robot_model.naming_prefix for r in self._env.robots]
        # The pieces of extras["object"] (robosuite's object-state), in order: name and length.
        first = self._env._get_observations(force_update=True)
        self.object_layout = [
            (name, int(np.asarray(first[name]).size))
            for name, o in self._env._observables.items()
            if o.modality == "object" and o.is_enabled() and o.is_active()
        ]

    def _segmentation_table(self) -> SegmentationTable:
        sim = self._env.sim
        model = sim.model
        instances = getattr(self._env.model, "geom_ids_to_instances", {}) or {}
        table: SegmentationTable = {0: ("background", "background")}
        for g in range(model.ngeom):
            body = int(model.geom_bodyid[g])
            part = model.body_id2name(body) or f"body{body}"
            root = body
            while int(model.body_parentid[root]) != 0:
                root = int(model.body_parentid[root])
            obj = instances.get(g) or model.body_id2name(root) or "world"
            table[g + 1] = (str(obj), str(part))
        return table

    def _workspace(self) -> tuple[float, ...]:
        """The table top (robosuite's `table_full_size` at `table_offset`) widened by 0.4 m
        behind it for the robot, up to 0.8 m above it; arenas without one table (Can's bins,
        Transport's two tables) get 1 m around the origin from 0.6 to 1.8 m up."""
        offset = getattr(self._env, "table_offset", None)
        size = getattr(self._env, "table_full_size", None)
        if offset is None or size is None:
            return (-1.0, -1.0, 0.6, 1.0, 1.0, 1.8)
        (ox, oy, oz), (hx, hy) = np.asarray(offset, dtype=float), np.asarray(size, dtype=float)[:2] / 2
        return (ox - hx - 0.4, oy - hy - 0.1, oz - 0.05, ox + hx + 0.1, oy + hy + 0.1, oz + 0.8)

    def _ring_camera(self, i: int, views: int) -> tuple[Any, str | None]:
        """Ring position `i`: the gripper's camera when `i` is `views`, else a free MuJoCo
        camera on a ring around the table: RING_DISTANCE from its centre (1.0 m,
        0.7 m on Lift), 40 degrees above it, facing the robot from the table's far side as
        robomimic's agentview does.
        Two views look from front-left and front-right; a larger ring starts with the pair
        either side of the front (positions 0 and 1: the encoder's input cameras) and goes round.
        MuJoCo's azimuth is the direction the camera looks in: 180 looks along -x, at the robot."""
        if i == views:
            return self._fixed_camera(WRIST_MODEL_CAMERA)
        import mujoco

        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = np.asarray(getattr(self._env, "table_offset", (0.0, 0.0, 0.8))) + [0.0, 0.0, 0.05]
        cam.distance = RING_DISTANCE.get(self.env_id.partition(":")[2], 1.0)
        cam.elevation = -40.0
        cam.azimuth = {1: [180.0], 2: [145.0, 215.0]}.get(views, [180.0 + 360.0 * (k - 0.5) / views for k in range(views)])[i]
        return cam, None

    def _fixed_camera(self, name: str) -> tuple[Any, str]:
        """The model's camera `name` as a MuJoCo camera to render from, with its name."""
        import mujoco

        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        cam.fixedcamid = self._env.sim.model.camera_name2id(name)
        return cam, name

    def _free_camera_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """K and OpenCV cam2world of the camera the renderer's scene was last built for, read
        from MuJoCo's own GL camera (position, forward and up), with the model's free-camera fovy."""
        gl = self._camera.scene.camera[0]
        forward, up = np.asarray(gl.forward, dtype=np.float64), np.asarray(gl.up, dtype=np.float64)
        down = -up
        right = np.cross(down, forward)
        c2w = np.eye(4)
        c2w[:3, :3] = np.stack([right, down, forward], axis=1)
        c2w[:3, 3] = gl.pos
        fovy = np.radians(self._env.sim.model._model.vis.global_.fovy)
        f = 0.5 * self.height / np.tan(fovy / 2)
        K = np.array([[f, 0.0, self.width / 2], [0.0, f, self.height / 2], [0.0, 0.0, 1.0]])
        return K, c2w

    def privileged_state(self) -> dict[str, np.ndarray]:
        """robosuite's low-dimensional observations of the last step (object and end-effector
        poses): for scripted demonstration policies, not for the learning agents."""
        return dict(self._last_obs)

    def _convert(self, obs: dict[str, np.ndarray]) -> MultiViewObservation:
        self._last_obs = {k: np.asarray(v) for k, v in obs.items()}
        sim = self._env.sim
        rgb, depth, seg, K, c2w = [], [], [], [], []
        data = self._twin.sync(sim.data._data) if self._twin else sim.data._data
        for cam, name in self._cameras:
            r, d, s = self._camera.render(data, cam, self._scene_option)
            rgb.append(r)
            depth.append(d)
            seg.append(s)
            if name is None:
                k, c = self._free_camera_matrices()
            else:
                k = self._cu.get_camera_intrinsic_matrix(sim, name, self.height, self.width)
                c = self._cu.get_camera_extrinsic_matrix(sim, name)
            K.append(k)
            c2w.append(c)
        proprio = np.concatenate([obs[f"{p}{k}"] for p in self._robot_prefixes for k in PROPRIO_KEYS]).astype(np.float32)
        h, w = self.height, self.width
        return MultiViewObservation(
            rgb=np.stack(rgb) if rgb else np.zeros((0, h, w, 3), np.uint8),
            depth=np.stack(depth) if depth else np.zeros((0, h, w), np.float32),
            K=np.stack(K).astype(np.float64) if K else np.zeros((0, 3, 3)),
            cam2world=np.stack(c2w).astype(np.float64) if c2w else np.zeros((0, 4, 4)),
            segmentation=np.stack(seg) if seg else np.zeros((0, h, w), np.int32),
            proprio=proprio,
            extras={"object": obs["object-state"].astype(np.float32)},
        )

    def reset(self, seed: int | None = None) -> MultiViewObservation:
        if seed is not None:
            # robosuite 1.5 draws object placements and the robots' initial joint noise from its
            # own generator (env.rng, shared by the samplers and robots): reseed it in place.
            self._env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
            np.random.seed(seed)
        self._env.reset()
        return self._convert(self._observations())

    def step(self, action: np.ndarray) -> tuple[MultiViewObservation, float, bool, bool, dict[str, Any]]:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (self.action_dim,):
            raise ValueError(f"action must have shape ({self.action_dim},), got {action.shape}")
        _, reward, done, info = self._env.step(action)
        # After mj_step the body poses still describe the last substep's start: recompute them
        # (no effect on the physics) so that the observation, low-dim and images alike, is
        # exactly that of the stored state, as a re-render from the state gives it.
        self._env.sim.forward()
        obs = self._observations()
        success = bool(self._env._check_success())
        return self._convert(obs), float(reward), False, bool(done), {**info, "success": success}

    @property
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self._action_low, self._action_high

    @property
    def task(self):
        """The robosuite environment itself (its `sim`, robots and task geometry), for code
        that reads what the adapter does not convert, such as the scripted demonstrators'
        fixed targets (qsgf.data.scripted)."""
        return self._env

    def sample_action(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(self._action_low, self._action_high)

    def observe_state(self, state: np.ndarray) -> MultiViewObservation:
        """Sets the simulator to a flattened MuJoCo state (robomimic's `states`) and renders it."""
        sim = self._env.sim
        sim.set_state_from_flattened(np.asarray(state, dtype=np.float64))
        sim.forward()
        return self._convert(self._observations())

    def _observations(self) -> dict[str, np.ndarray]:
        """robosuite's observations of the current state. Two passes: the object-to-gripper
        sensors of Can, Square and Transport read the end-effector pose from a cache that the
        first pass refreshes (after reset they read 0, after a step the pose before
        `forward`: up to 3 mm off on Square)."""
        self._env._get_observations(force_update=True)
        return self._env._get_observations(force_update=True)

    def sim_state(self) -> np.ndarray:
        """The flattened MuJoCo state (robomimic's `states`), to re-render a step later."""
        return np.asarray(self._env.sim.get_state().flatten())

    def versions(self) -> dict[str, str]:
        import mujoco
        import robosuite

        return {"robosuite": robosuite.__version__, "mujoco": mujoco.__version__}

    def close(self) -> None:
        if self._camera is not None:
            self._camera.close()
        self._env.close()
