"""One dataset = one HDF5 file, written so that nothing finished is ever lost.

While collecting, every finished episode is saved as its own file in `<out>.partial/`
(written under a temporary name, then renamed), next to a `meta.json`; an interrupted run
is resumed by pointing the same command at the same output. When all episodes are there
they are assembled into `<out>` under a temporary name and renamed, and the partial folder
is removed. A reader therefore sees either no file or a complete one.

Layout of the HDF5 file (format "qsgf-multiview-1"):
  /            attrs: format, env_id, seed, cameras (JSON), segmentation_table (JSON:
               id -> [object, part]), versions (JSON), width, height, extra meta, and
               object_layout (JSON [[name, length], ...]: the pieces of `object`, in order,
               e.g. Lift's cube_pos 3, cube_quat 4, gripper_to_cube_pos 3; robosuite only)
  /episodes/ep_000000/
      rgb (T+1, V, H, W, 3) uint8       depth (T+1, V, H, W) float32 metres
      K (T+1, V, 3, 3) float64          cam2world (T+1, V, 4, 4) float64, OpenCV axes
      segmentation (T+1, V, H, W) int32 proprio (T+1, P) float32
      actions (T, A) float32  rewards (T,) float32  terminated, truncated, success (T,) bool
      optional: states (T+1, S) float64 (simulator states, to re-render), object (T+1, O),
      reset_seed () int64 (the seed the simulator was reset with, qsgf.reset_seeds; FOREIGN_RESET
      for an episode that came from elsewhere, e.g. a robomimic file)
Observations include the one after the last action, so an episode of T steps has T + 1.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from qsgf.atomic import QSGF_DATASET, atomic_path, check_writable_folder, file_kind, read_json
from qsgf.envs.base import WRIST_CAMERA, ring_camera_names

FORMAT = "qsgf-multiview-1"
OBSERVATION_KEYS = ("rgb", "depth", "K", "cam2world", "segmentation", "proprio")
STEP_KEYS = ("actions", "rewards", "terminated", "truncated", "success")
FOREIGN_RESET = -1  # an episode's reset_seed when no seed of ours reset it (a robomimic demo's initial state)


def stack_observations(observations) -> dict[str, np.ndarray]:
    """The per-episode observation arrays of a list of MultiViewObservation, with the
    privileged `object` state when every observation has one."""
    out = {k: np.stack([getattr(o, k) for o in observations]) for k in OBSERVATION_KEYS}
    if all("object" in o.extras for o in observations):
        out["object"] = np.stack([o.extras["object"] for o in observations])
    return out


class DatasetError(RuntimeError):
    """A dataset file is missing, incomplete or not ours; the message says what to do."""


def _check_episode(arrays: dict[str, np.ndarray]) -> None:
    missing = [k for k in OBSERVATION_KEYS + STEP_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"episode is missing {missing}")
    n_obs, n_steps = len(arrays["rgb"]), len(arrays["actions"])
    if n_obs != n_steps + 1:
        raise ValueError(f"an episode of {n_steps} steps needs {n_steps + 1} observations, got {n_obs}")
    for k in OBSERVATION_KEYS:
        if len(arrays[k]) != n_obs:
            raise ValueError(f"{k} has {len(arrays[k])} entries, expected {n_obs}")
    for k in STEP_KEYS:
        if len(arrays[k]) != n_steps:
            raise ValueError(f"{k} has {len(arrays[k])} entries, expected {n_steps}")
    for k, a in arrays.items():
        a = np.asarray(a)
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise ValueError(f"{k} holds NaN or infinite values (first at index {np.argwhere(~np.isfinite(a))[0].tolist()})")


class DatasetWriter:
    """Collects episodes for `path`, resumably; see the module docstring."""

    def __init__(self, path: str | os.PathLike, meta: dict[str, Any], overwrite: bool = False, origin: dict[str, str] | None = None):
        """`meta` is the collection's settings: an interrupted run resumes only with the same.
        `origin` (e.g. the path of a re-rendered source) is stored in the file beside them but
        not compared, so that a source moved with its bytes unchanged resumes; the caller puts
        that source's content identity in `meta`."""
        self.path = Path(path)
        self.partial = self.path.with_name(self.path.name + ".partial")
        if self.path.is_dir():
            raise IsADirectoryError(f"out: {self.path} is a directory; give the dataset's file name, e.g. {self.path / 'data.h5'}")
        if self.path.is_symlink():
            raise FileExistsError(f"out: {self.path} is a link; qsgf writes no dataset over or through a link: give another out")
        if self.path.exists():
            kind = file_kind(self.path)
            if kind != QSGF_DATASET:  # --overwrite makes a dataset again, never replaces a file of another kind
                raise FileExistsError(
                    f"out: {self.path} exists and is a {kind}, not a qsgf dataset; --overwrite replaces a dataset only: give another out"
                )
            if not overwrite:
                raise FileExistsError(f"{self.path} already exists; choose another output or pass --overwrite")
        if self.partial.is_symlink() or (self.partial.exists() and not self.partial.is_dir()):
            what = f"a link (to {os.readlink(self.partial)})" if self.partial.is_symlink() else "not a folder"
            raise FileExistsError(f"out: {self.partial}, where an interrupted collection is kept, is {what}: remove it")
        check_writable_folder(self.path.parent, "out")
        self.meta = json.loads(json.dumps(meta))  # what will be stored, normalised through JSON
        self.origin = dict(origin or {})
        meta_file = self.partial / "meta.json"
        if meta_file.exists():
            previous = read_json(meta_file, "the interrupted collection's settings")
            if previous != self.meta:
                changed = sorted(k for k in set(previous) | set(self.meta) if previous.get(k) != self.meta.get(k))
                raise ValueError(
                    f"{self.partial} holds an interrupted collection with different settings ({', '.join(changed)}); "
                    f"resume with the same settings, or delete {self.partial} to start over"
                )
        else:
            self.partial.mkdir(parents=True, exist_ok=True)
            with atomic_path(meta_file) as tmp:
                Path(tmp).write_text(json.dumps(self.meta, indent=1))

    def _episode_file(self, index: int) -> Path:
        return self.partial / f"ep_{index:06d}.npz"

    def completed(self) -> list[int]:
        """Indices of the episodes already saved (by this or an interrupted earlier run)."""
        return sorted(int(p.stem[3:]) for p in self.partial.glob("ep_*.npz"))

    def write_episode(self, index: int, arrays: dict[str, np.ndarray]) -> None:
        _check_episode(arrays)

        with atomic_path(self._episode_file(index)) as tmp, open(tmp, "wb") as f:
            np.savez(f, **arrays)

    def discard_if_empty(self) -> None:
        """Removes the partial folder if it holds nothing but its settings (no episode, no
        generated demonstrations): a collection that failed at once leaves no trace."""
        if self.partial.is_dir() and {p.name for p in self.partial.iterdir()} <= {"meta.json"}:
            shutil.rmtree(self.partial)

    def finalize(self, expected: int) -> Path:
        """Assembles the saved episodes 0..expected-1 into the HDF5 file and removes the partial folder."""
        import h5py

        done = self.completed()
        if done != list(range(expected)):
            raise DatasetError(f"cannot finalize {self.path}: have episodes {done}, expected 0..{expected - 1}")
        for i in done:
            try:
                with np.load(self._episode_file(i)) as ep:
                    ep.files
            except (OSError, ValueError, EOFError) as err:
                raise DatasetError(
                    f"{self._episode_file(i)}, a kept episode of the interrupted run, is unreadable ({type(err).__name__}): "
                    "delete it and run the same command again to redo that episode"
                ) from None

        with atomic_path(self.path) as tmp, h5py.File(tmp, "w") as f:
            f.attrs["format"] = FORMAT
            for k, v in {**self.meta, **self.origin}.items():
                f.attrs[k] = v if isinstance(v, (int, float, str)) else json.dumps(v)
            group = f.create_group("episodes")
            for i in done:
                with np.load(self._episode_file(i)) as ep:
                    g = group.create_group(f"ep_{i:06d}")
                    for k in ep.files:
                        a = ep[k]
                        big = a.ndim >= 3 and a.nbytes > 1 << 16
                        g.create_dataset(k, data=a, compression="lzf" if big else None, chunks=True if big else None)
        shutil.rmtree(self.partial)
        return self.path


class MultiViewDataset:
    """Read access to a finished dataset file."""

    def __init__(self, path: str | os.PathLike):
        import h5py

        self.path = Path(path)
        if self.path.is_dir():
            raise DatasetError(f"{self.path} is a directory, not a dataset file")
        if self.path.exists() and not self.path.is_file():
            raise DatasetError(f"{self.path} is not a regular file (a pipe, socket or device), not a dataset file")
        if not self.path.exists():
            partial = self.path.with_name(self.path.name + ".partial")
            hint = f" ({partial} holds an interrupted collection: re-run the same collect command to finish it)" if partial.exists() else ""
            raise DatasetError(f"no dataset at {self.path}{hint}")
        try:
            self._file = h5py.File(self.path, "r")
        except OSError as err:
            raise DatasetError(f"{self.path} is not a readable HDF5 file (truncated or corrupted?): {str(err).splitlines()[0]}") from None
        fmt = self._file.attrs.get("format")
        if fmt != FORMAT:
            self._file.close()
            raise DatasetError(f"{self.path} is not a {FORMAT} dataset (format attribute: {fmt!r})")
        if "episodes" not in self._file:
            self._file.close()
            raise DatasetError(f"{self.path} has the {FORMAT} format attribute but no episodes (a foreign or unfinished file)")
        self.episode_names = sorted(self._file["episodes"].keys())
        if not self.episode_names:
            self._file.close()
            raise DatasetError(f"{self.path} holds no episodes (an empty episodes group): collect it again")
        for name in self.episode_names:
            group = self._file["episodes"][name]
            missing = [k for k in OBSERVATION_KEYS + STEP_KEYS if not isinstance(group, h5py.Group) or k not in group]
            if missing:
                self._file.close()
                raise DatasetError(f"{self.path}: episode {name} lacks {missing} (a damaged or foreign file): collect it again")

    @property
    def attrs(self) -> dict[str, Any]:
        out = {}
        for k, v in self._file.attrs.items():
            if isinstance(v, str) and v[:1] in "[{":
                v = json.loads(v)
            out[k] = v
        return out

    def ring_size(self) -> int | None:
        """The size of the camera ring this dataset's ring cameras belong to (`collect --views N`,
        whatever `--ring-subset` rendered of it), None for named cameras."""
        names = list(self.attrs["cameras"])
        if not any(n.startswith("ring") for n in names):
            return None
        return int(self.attrs.get("ring_views", sum(n.startswith("ring") for n in names)))

    def full_ring(self, what: str = "dataset") -> tuple[int, bool] | None:
        """(ring size, whether the gripper's camera follows it) of a dataset holding a whole
        camera ring in order (`collect --views N [--wrist]`, no `--ring-subset`), None for named
        cameras; a one-line DatasetError naming `what` for part of a ring."""
        names, size = list(self.attrs["cameras"]), self.ring_size()
        if size is None:
            return None
        wrist = WRIST_CAMERA in names
        if names != ring_camera_names(list(range(size)) + ([size] if wrist else []), size):
            raise DatasetError(
                f"{what}: {self.path} holds cameras {names} of a ring of {size}, not the whole ring in order "
                f"(collect with --views {size}{' --wrist' if wrist else ''} and no --ring-subset)"
            )
        return size, wrist

    def ring_columns(self, positions: Sequence[int], ring_views: int) -> list[int]:
        """The columns of this dataset's cameras that hold ring positions `positions` (of a
        ring of `ring_views`), in that order; a one-line error saying how to collect them when
        some are missing, or when its cameras belong to a ring of another size."""
        if not positions:  # an encoder of no camera (the privileged state)
            return []
        names = list(self.attrs["cameras"])
        size = self.ring_size()
        if size is not None and size != ring_views:
            raise DatasetError(
                f"dataset: {self.path} holds cameras of a ring of {size}, the encoder's ring has {ring_views} (collect with "
                f"--views {ring_views} --ring-subset {','.join(map(str, positions))})"
            )
        wanted = ring_camera_names(positions, ring_views)
        missing = [n for n in wanted if n not in names]
        if missing:
            raise DatasetError(
                f"dataset: {self.path} has cameras {names}, not ring positions {list(positions)} (collect with "
                f"--views {ring_views} --ring-subset {','.join(map(str, positions))})"
            )
        return [names.index(n) for n in wanted]

    @property
    def segmentation_table(self) -> dict[int, tuple[str, str]]:
        return {int(k): tuple(v) for k, v in self.attrs["segmentation_table"].items()}

    def __len__(self) -> int:
        return len(self.episode_names)

    def __getitem__(self, key: tuple[int, int]) -> dict[str, np.ndarray]:
        """`ds[e, t]`: step t of episode e (t < its number of actions), read alone: every
        observation array the file holds at t, with its action, reward and success
        (`qsgf.data.steps.StepDataset` is the same items as a flat torch Dataset, for a
        DataLoader)."""
        if not (isinstance(key, tuple) and len(key) == 2 and all(isinstance(i, (int, np.integer)) for i in key)):
            raise TypeError(
                f"index: a dataset is indexed by (episode, step), e.g. ds[0, 5]; got {key!r} (ds.episode(e) loads a whole episode)"
            )
        e, t = (int(i) for i in key)
        if not -len(self) <= e < len(self):
            raise IndexError(f"episode {e} is out of range for {len(self)} episodes of {self.path}")
        group = self.group(e)
        steps = len(group["actions"])
        if not -steps <= t < steps:
            raise IndexError(f"step {t} is out of range for the {steps} steps of episode {e} of {self.path}")
        return step_item(group, t % steps, [k for k in (*OBSERVATION_KEYS, "object") if k in group])

    def episode(self, index: int) -> dict[str, np.ndarray]:
        """All arrays of one episode, loaded."""
        g = self.group(index)
        return {k: g[k][()] for k in g.keys()}

    def group(self, index: int):
        """The HDF5 group of one episode: its arrays by name, read only where indexed."""
        return self._file["episodes"][self.episode_names[index]]

    def reset_seeds(self) -> list[int] | None:
        """Each episode's reset seed (FOREIGN_RESET where none of ours), or None when an episode
        does not record one (a dataset collected before they were)."""
        groups = [self._file["episodes"][n] for n in self.episode_names]
        if not all("reset_seed" in g for g in groups):
            return None
        return [int(g["reset_seed"][()]) for g in groups]

    def check_finite(self, arrays: Sequence[str], episodes: Sequence[int] | None = None, chunk: int = 64) -> None:
        """Refuses, in one line naming the file, the episode, the step and the array, a NaN or
        infinite value in any of `arrays` (those an episode holds) of `episodes` (all when None):
        what a command learns from is checked before it writes anything. Each array is read once,
        `chunk` steps at a time."""
        for e in range(len(self)) if episodes is None else episodes:
            group = self.group(e)
            for name in arrays:
                if name not in group or group[name].dtype.kind != "f":
                    continue
                data = group[name]
                for start in range(0, len(data), chunk):
                    bad = ~np.isfinite(data[start : start + chunk])
                    if bad.any():
                        step = start + int(np.argwhere(bad)[0][0])
                        raise ValueError(f"dataset: {self.path} episode {e} step {step} has NaN or infinite values in {name}")

    def observations(self, index: int) -> int:
        """Number of observations (steps + 1) of one episode, without loading it."""
        return len(self._file["episodes"][self.episode_names[index]]["rgb"])

    def steps(self) -> int:
        return sum(len(self._file["episodes"][n]["actions"]) for n in self.episode_names)

    def close(self) -> None:
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


STEP_VALUES = {"actions": "action", "rewards": "reward", "success": "success"}  # per-step arrays, by their item names


def step_item(group, t: int, keys: Sequence[str], next_observation: bool = False) -> dict[str, np.ndarray]:
    """Step t of an episode's HDF5 group: the observation arrays `keys` at t, its action,
    reward and success, and with `next_observation` the arrays at t + 1 under "next_" keys."""
    item = {k: group[k][t] for k in keys}
    item.update({name: group[k][t] for k, name in STEP_VALUES.items()})
    if next_observation:
        item.update({f"next_{k}": group[k][t + 1] for k in keys})
    return item


def check_disjoint(seeds: list[int], dataset: str | os.PathLike) -> None:
    """Refuses, in one line, evaluation reset seeds that `dataset` (the training data) used,
    or a dataset that does not record its reset seeds."""
    with MultiViewDataset(dataset) as ds:
        used = ds.reset_seeds()
    if used is None:
        raise ValueError(
            f"dataset: {dataset} does not record its episodes' reset seeds (collected before they were recorded), so an "
            "evaluation cannot be shown to start elsewhere: collect it again"
        )
    shared = sorted(set(seeds) & set(used))
    if shared:
        raise ValueError(
            f"evaluation: {len(shared)} of its {len(seeds)} reset seeds (first {shared[0]}) start episodes of the training "
            f"dataset {dataset}: evaluate from other seeds"
        )
