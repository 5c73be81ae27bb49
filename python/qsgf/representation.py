"""The learned scene representation for RL code that is not qsgf's.

    enc = qsgf.load_encoder("runs/quickstart/pretrain/model.pt")
    z = enc.encode(rgb, depth, K, cam2world)          # one step's cameras -> (latent_dim,)
    env = qsgf.LatentObservation(qsgf.MultiViewEnv.for_encoder("robosuite:Lift", enc), enc)
    obs, info = env.reset(seed=0)                      # obs = [z, proprio], float32

`load_encoder` reads the model.pt of any `qsgf pretrain` run whose method has an encoder
Omega (QGFS, CNN-AE, CURL, NeRF-RL, SNeRL; GSRL's latent is the PointNet its RL run learns,
so its pretraining has none). The encoder is frozen, as the paper uses it (Sec. IV-B: z = Omega
of the input views, Eq. 1); `Encoder.omega` is the nn.Module for whoever wants to fine-tune it.
Checkpoints are read without executing anything in them (`qsgf.atomic.load_checkpoint`),
onto the CPU whatever device wrote them; the encoder then moves to `device` ("auto": CUDA when
torch sees a GPU; see qsgf.devices). `encode` runs Omega there and returns z where the arrays
came from: on the CPU for numpy arrays, on their device for tensors.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from qsgf.devices import module_device
from qsgf.model.views import Views

# Each camera array's dimensions for one step, and its shape.
DEFAULT_GYM_SIZE = 64  # the image side of a gymnasium id's env when neither size nor width and height is given
_ARRAYS = (
    ("rgb", 4, "(V, H, W, 3)"),
    ("depth", 3, "(V, H, W)"),
    ("K", 3, "(V, 3, 3)"),
    ("cam2world", 3, "(V, 4, 4)"),
    ("segmentation", 3, "(V, H, W)"),
)


def check_cameras(K: torch.Tensor, cam2world: torch.Tensor) -> None:
    """Refuses, in one line naming the array, intrinsics with a focal length that is not > 0 and
    a cam2world whose rotation is not orthonormal (not a rigid pose): the unprojection of depth
    would put the points elsewhere without a word."""
    if not K.numel():
        return
    focal = torch.stack([K[..., 0, 0], K[..., 1, 1]])
    if not (focal > 0).all():
        raise ValueError(f"K: fx and fy must be > 0 (pixels), got values down to {float(focal.min()):g}")
    R = cam2world[..., :3, :3].double()
    off = (R.transpose(-1, -2) @ R - torch.eye(3, dtype=R.dtype)).abs().max()
    if off > 1e-3:
        raise ValueError(f"cam2world: its rotation is not orthonormal (R^T R differs from I by {float(off):.3g}); give a rigid camera pose")


class Encoder(nn.Module):
    """A pretrained Omega as a torch module: the camera arrays of one step, or of a batch of
    steps, -> z. `forward` is differentiable (fine-tune it in your own learner, as DrQ and CURL
    users do: its parameters are Omega's); `encode` is the same under no_grad. `load_encoder`
    returns it in eval mode.

    It is also the frozen encoder of qsgf's own RL (the `qsgf.rl.encoders.SceneEncoder`
    interface: `prepare_steps` is z of each step, `latent` the identity, `lr` 0), so that a
    user's agent and qsgf's see the same z through the same code."""

    lr = 0.0  # frozen in qsgf's RL (the encoders of qsgf.rl.encoders that learn subclass it)
    standardise_latent = True  # a pretrained z is standardised by the agents (qsgf.rl.state)

    def __init__(
        self,
        omega: nn.Module,
        method: str,
        checkpoint: str,
        ring_views: int,
        input_views: list[int],
        latent_dim: int,
        image_size: tuple[int, int] | None = None,
    ):
        super().__init__()
        self.omega = omega
        self.method = method  # the pretraining method: "qgfs", "cnn-ae", "curl", "nerf-rl", "snerl"
        self.checkpoint = checkpoint  # the model.pt it was loaded from
        self.ring_views = ring_views  # cameras on the ring it was pretrained with
        self.input_views = input_views  # the ring positions `encode` takes, in this order
        self.latent_dim = latent_dim
        self.image_size = image_size  # (height, width) of the views it learnt from; None: not recorded (an older model.pt)

    @property
    def device(self) -> torch.device:
        """Where Omega runs."""
        return module_device(self.omega)

    @property
    def input_dim(self) -> int:
        """Length of `prepare`'s vector per step: z itself for the frozen encoder."""
        return self.latent_dim

    @torch.no_grad()
    def prepare(self, views: Views) -> torch.Tensor:
        """(B, input_dim) of a batch of Views on the encoder's device: z, without gradient."""
        return self.omega(*views)

    def prepare_steps(self, steps: dict[str, np.ndarray], chunk: int = 64) -> np.ndarray:
        """(T, input_dim) float32 of a run of T steps' arrays as a dataset stores them (rgb
        (T, V, H, W, 3) uint8, depth (T, V, H, W), K, cam2world, and segmentation where
        `needs_segmentation`), `prepare` in chunks of `chunk` steps on the encoder's device."""
        device = self.device
        return torch.cat([self.prepare(piece.to(device)).cpu() for piece in Views.of_steps(steps).chunks(chunk)]).numpy()

    def latent(self, inputs: torch.Tensor) -> torch.Tensor:
        """z (B, latent_dim) of `prepare`'s vectors (B, input_dim): the identity here."""
        return inputs

    def __repr__(self) -> str:
        return (
            f"Encoder(method={self.method!r}, latent_dim={self.latent_dim}, ring_views={self.ring_views}, "
            f"input_views={self.input_views}, checkpoint={self.checkpoint!r}, device={str(self.device)!r})"
        )

    @property
    def needs_segmentation(self) -> bool:
        """Whether `encode` needs the views' segmentation (NeRF-RL's object encoder)."""
        return hasattr(self.omega, "check_segmentation_table")

    def check_segmentation_table(self, table: dict[int, tuple[str, str]], where: str) -> None:
        """Raise unless an env's or dataset's segmentation ids name the objects the encoder
        was pretrained on (for an encoder that reads the segmentation; others take any)."""
        if self.needs_segmentation:
            self.omega.check_segmentation_table(table, where)

    def views(self, rgb, depth, K, cam2world, segmentation=None) -> tuple[Views, bool]:
        """The arrays as a batch of Views (rgb in [0, 1]) and whether they were one step."""
        if segmentation is None and self.needs_segmentation:
            raise ValueError(
                f"segmentation: the {self.method} encoder reads each view's object masks; give the simulator's "
                "segmentation ids (V, H, W) as the dataset or MultiViewEnv gives them"
            )
        arrays = {"rgb": rgb, "depth": depth, "K": K, "cam2world": cam2world}
        if segmentation is not None:
            arrays["segmentation"] = segmentation
        tensors = {}
        for name, value in arrays.items():
            if isinstance(value, np.ndarray):
                value = torch.from_numpy(np.ascontiguousarray(value))
            if not isinstance(value, torch.Tensor):
                raise TypeError(f"{name}: expected a numpy array or a torch tensor, got {type(value).__name__}")
            tensors[name] = value
        single = tensors["depth"].dim() == 3
        V = len(self.input_views)
        for name, dims, shape in _ARRAYS:
            if name not in tensors:
                continue
            t = tensors[name]
            if t.dim() != dims + (0 if single else 1):
                raise ValueError(f"{name}: expected {shape} for one step or (B, {shape[1:]} for a batch, got shape {tuple(t.shape)}")
            if single:
                tensors[name] = t = t[None]
            if t.shape[1] != V:
                raise ValueError(
                    f"{name}: the encoder takes {V} views (ring positions {self.input_views} of {self.ring_views}), got {t.shape[1]}"
                )
        B, _, H, W = tensors["depth"].shape
        self.check_image_size(H, W, "depth")
        for name, tail in (("rgb", (B, V, H, W, 3)), ("K", (B, V, 3, 3)), ("cam2world", (B, V, 4, 4)), ("segmentation", (B, V, H, W))):
            if name in tensors and tuple(tensors[name].shape) != tail:
                raise ValueError(
                    f"{name}: expected shape {tail} to match depth {tuple(tensors['depth'].shape)}, got {tuple(tensors[name].shape)}"
                )
        views = Views.from_arrays(*(tensors.get(name) for name in Views._fields))
        for name, t in zip(Views._fields, views):
            if t is not None and not torch.isfinite(t).all():
                raise ValueError(f"{name}: holds NaN or infinite values")
        if views.rgb.numel() and not (0 <= views.rgb.min() and views.rgb.max() <= 1):
            raise ValueError(
                f"rgb: {str(tensors['rgb'].dtype).removeprefix('torch.')} values must lie in [0, 1] (uint8 arrays are read as 0-255), "
                f"got {float(views.rgb.min()):g}..{float(views.rgb.max()):g}"
            )
        check_cameras(views.K, views.cam2world)
        if views.depth.numel() and views.depth.min() < 0:
            raise ValueError(
                f"depth: metres along the optical axis, 0 where there is no surface; got values down to {float(views.depth.min()):g}"
            )
        return views, single

    def check_image_size(self, height: int, width: int, what: str) -> None:
        """Refuses views of another size than the encoder learnt from (its z of them is not the
        representation it was trained to give), in one line naming `what` gives the size."""
        if self.image_size is not None and (height, width) != tuple(self.image_size):
            h, w = self.image_size
            raise ValueError(f"{what}: the {self.method} encoder learnt from {w}x{h} views ({self.checkpoint}), got {width}x{height}")

    @staticmethod
    def from_pretrained(name: str | os.PathLike, device: str | torch.device = "auto") -> "Encoder":
        """`load_encoder`: a model.pt, a folder of `qsgf.save_pretrained`, or its Hub id in the local cache."""
        return load_encoder(name, device)

    def save_pretrained(self, folder: str | os.PathLike) -> Path:
        """The shareable folder of the model.pt this encoder was loaded from (`qsgf.save_pretrained`)."""
        from qsgf.pretrained import save_pretrained

        return save_pretrained(self.checkpoint, folder)

    def forward(self, rgb, depth, K, cam2world, segmentation=None) -> torch.Tensor:
        """z (latent_dim,) of one step's arrays as a dataset stores them (rgb (V, H, W, 3)
        uint8, depth (V, H, W) metres, K (V, 3, 3), cam2world (V, 4, 4), numpy or torch), or
        z (B, latent_dim) of a batch with a leading dimension B. Float rgb is taken as [0, 1], and
        refused outside it; depth is >= 0, finite, 0 where there is no surface.
        `segmentation` (V, H, W) ids is needed by NeRF-RL's object encoder only
        (`needs_segmentation`). Omega runs on the encoder's `device`; z is returned where the
        arrays are (the CPU for numpy arrays), with its graph to Omega's parameters."""
        views, single = self.views(rgb, depth, K, cam2world, segmentation)
        z = self.omega(*views.to(self.device)).to(views.depth.device)
        return z[0] if single else z

    @torch.no_grad()
    def encode(self, rgb, depth, K, cam2world, segmentation=None) -> torch.Tensor:
        """`forward` without a graph: z for an agent that keeps the encoder frozen."""
        return self.forward(rgb, depth, K, cam2world, segmentation)


def load_encoder(path: str | os.PathLike, device: str | torch.device = "auto") -> Encoder:
    """The frozen encoder Omega of a `qsgf pretrain` run's model.pt (any method that has one),
    on `device` ("auto", "cpu", "cuda" or "cuda:N"; "auto" = CUDA when torch sees a GPU).
    Built on one torch thread (`one_torch_thread`: the network's initialisation would otherwise
    start torch's OpenMP pool, and a process that forks env workers afterwards hangs)."""
    from qsgf.pretraining import load_model

    with one_torch_thread():
        return encoder_of(*load_model(path, device), path)


def encoder_of(model: nn.Module, cfg, path: str | os.PathLike) -> Encoder:
    """The Encoder of a pretrained model and its PretrainConfig, loaded from `path`."""
    from qsgf.pretraining import input_positions

    if model.encoder is None:
        raise ValueError(
            f"path: {path} was pretrained with method {cfg.method!r}, which has no encoder Omega "
            "(GSRL's latent is learnt by its RL run: `qsgf train-rl` with this checkpoint)"
        )
    omega = model.encoder
    latent = int(getattr(omega, "latent_dim", cfg.model.encoder.latent))  # NeRF-RL's: objects x object latent
    size = getattr(model, "image_size", None)
    return Encoder(omega, cfg.method, str(Path(path)), int(cfg.data.ring_views), input_positions(cfg.data), latent, size).eval()


class LatentObservation(gym.ObservationWrapper):
    """A `qsgf.MultiViewEnv` whose observation becomes [encoder input, proprio] (float32): for a
    `qsgf.Encoder` that is [z, proprio], the state the paper's agents see; for the encoders of
    qsgf's RL that learn (qsgf.rl.encoders) it is what they take in, and their `latent` maps it
    to z. The env must render the encoder's input cameras (`MultiViewEnv.for_encoder`).
    `one_thread`: encode on one torch thread (`one_torch_thread`), which a process that forks
    env workers needs; qsgf's own evaluation encodes on the run's threads instead."""

    def __init__(self, env: gym.Env, encoder, one_thread: bool = True):
        super().__init__(env)
        ring = getattr(env.unwrapped, "ring_views", None)
        if ring is not None and ring != encoder.ring_views:
            raise ValueError(
                f"env: a ring of {ring} views, the encoder's is {encoder.ring_views} (its positions are other cameras there; "
                "make it with MultiViewEnv.for_encoder)"
            )
        cameras = getattr(env.unwrapped, "ring_positions", None)
        if cameras is not None and list(cameras) != list(encoder.input_views):
            raise ValueError(
                f"env: renders ring positions {list(cameras)}, the encoder takes {list(encoder.input_views)} "
                f"(make it with MultiViewEnv.for_encoder)"
            )
        if getattr(encoder, "image_size", None) is not None and "depth" in env.observation_space.spaces:
            encoder.check_image_size(*env.observation_space["depth"].shape[1:3], "env: its cameras")
        adapter = getattr(env.unwrapped, "adapter", None)
        if adapter is not None and getattr(encoder, "needs_segmentation", False):
            encoder.check_segmentation_table(adapter.segmentation_table, f"env {env.unwrapped.env_id}")
        self.encoder, self.one_thread = encoder, one_thread
        proprio = env.observation_space["proprio"].shape[0]
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (encoder.input_dim + proprio,), np.float32)

    @property
    def horizon(self) -> int:
        return int(self.env.unwrapped.horizon)

    def observation(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        steps = {k: v[None] for k, v in observation.items() if k != "proprio"}
        with one_torch_thread() if self.one_thread else contextlib.nullcontext():
            scene = self.encoder.prepare_steps(steps)[0]
        return np.concatenate([scene, observation["proprio"]]).astype(np.float32)


@contextlib.contextmanager
def one_torch_thread():
    """torch on one intra-op thread inside the block, restored after. An env encodes one
    observation at a time, where threads gain little, and a process whose OpenMP pool has
    never started forks safely: gymnasium's AsyncVectorEnv builds one env in the parent (its
    reset encodes) and then forks the workers, which hang in OpenMP when the parent's pool
    exists."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def make_gym_env(env_id: str, encoder=None, size: int | None = None, **options) -> gym.Env:
    """The env of a registered id: `env_id`'s camera arrays (`MultiViewEnv`, `options` its
    arguments), or with `encoder` (a pretrained model.pt, or a `qsgf.Encoder`) the latent
    env [z, proprio] of `qsgf.LatentObservation`, rendering the encoder's input cameras at
    size x size (64 when not given). `size` sets width and height: a width or height beside
    a size that differs from it is refused, as is either beside an encoder."""
    from qsgf.envs.gym_env import MultiViewEnv, check_image_side

    sides = {side: options[side] for side in ("width", "height") if side in options}
    for side, value in sides.items():
        if encoder is not None:
            raise ValueError(f"{side}: the encoder's env renders size x size views; give size, got {side}={value!r}")
        if size is not None and value != size:
            raise ValueError(f"size and {side}: give one (size sets width and height), got size={size!r}, {side}={value!r}")
    size = check_image_side(DEFAULT_GYM_SIZE if size is None else size, "size")
    if encoder is None:
        return MultiViewEnv(env_id, **{"width": size, "height": size, **options})
    enc = encoder if isinstance(encoder, Encoder) else load_encoder(encoder, "cpu")
    enc.check_image_size(size, size, "size")  # before the simulator starts
    return LatentObservation(MultiViewEnv.for_encoder(env_id, enc, size, **options), enc)


def register_ids() -> list[str]:
    """Register qsgf/<simulator>-<Task>-v0 with gymnasium for every task of every simulator
    (robomimic's short names, Can and Square, as well); the ids, sorted."""
    from qsgf.envs.registry import SIMULATORS

    ids = []
    for name, sim in SIMULATORS.items():
        for task in sorted(sim.task_names(runnable=True)):
            gym_id = f"qsgf/{name}-{task}-v0"
            if gym_id not in gym.registry:
                gym.register(gym_id, entry_point="qsgf.representation:make_gym_env", kwargs={"env_id": f"{name}:{task}"})
            ids.append(gym_id)
    return ids
