"""robomimic's HDF5 layout: export of our robosuite datasets (for offline RL with BCQ, IQL,
IRIS, and robomimic's own tooling), and import of robomimic datasets - ours or its published
ones - re-rendered from their stored simulator states with our cameras, metric depth and
segmentation.

robomimic's layout (robomimic.utils.dataset.SequenceDataset):
  data/               attrs: total (samples), env_args (JSON: env_name, type = 1 for robosuite, env_kwargs)
  data/demo_i/        attrs: num_samples
      obs/<key>, next_obs/<key>   per-step observations and their successors
      actions (T, A), rewards (T,), dones (T,) int, states (T, S)
  mask/train, mask/valid          demo names of the filter keys robomimic splits on
Observation keys follow robosuite's names: `<camera>_image` (T, H, W, 3) uint8,
`<camera>_depth` (T, H, W, 1) float32 metres, robomimic's low-dim keys `robot0_eef_pos`,
`robot0_eef_quat`, `robot0_gripper_qpos` (per robot) and `object`. Our datasets
hold T + 1 observations per episode; `obs` are the first T and `next_obs` the last T.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable

import numpy as np

from qsgf.atomic import atomic_path, check_writable_folder, read_json
from qsgf.data.dataset import FOREIGN_RESET, DatasetError, MultiViewDataset, stack_observations
from qsgf.envs.registry import simulator
from qsgf.envs.robosuite_adapter import proprio_keys
from qsgf.provenance import content_id


def export_robomimic(source: str | os.PathLike, out: str | os.PathLike, valid_fraction: float = 0.1, overwrite: bool = False) -> Path:
    import h5py

    out = Path(out)
    if out.resolve() == Path(source).resolve():
        raise ValueError(f"out: {out} is the source dataset itself; give another file")
    if out.is_dir():
        raise IsADirectoryError(f"out: {out} is a directory; give the robomimic file's name, e.g. {out / 'demo.hdf5'}")
    if out.exists() and not overwrite:
        raise FileExistsError(f"out: {out} exists (pass --overwrite to replace it)")
    if not 0.0 <= valid_fraction < 1.0:
        raise ValueError(f"valid_fraction must be in [0, 1), got {valid_fraction}")
    check_writable_folder(out.parent, "out")  # before robosuite is imported for the env's arguments
    with MultiViewDataset(source) as ds:
        attrs = ds.attrs
        env_id = str(attrs.get("env_id", ""))
        if not simulator(env_id).robomimic:
            raise DatasetError(f"{source} holds {env_id!r}; robomimic export is for robosuite datasets")
        cameras = list(attrs["cameras"])
        first = ds.episode(0) if cameras else {}
        env_args = {
            "env_name": env_id.split(":", 1)[1],
            "type": 1,  # robomimic's EnvType.ROBOSUITE_TYPE
            "env_kwargs": robosuite_env_kwargs(env_id),
            # qsgf's cameras are its own (a ring of free cameras, or robosuite's named ones seen
            # through qsgf's renderer), not robosuite's: their intrinsics and poses at the first
            # step, so that another renderer can place them.
            "qsgf_cameras": {
                "names": cameras,
                "width": int(attrs["width"]),
                "height": int(attrs["height"]),
                "K": first["K"][0].tolist() if cameras else [],
                "cam2world": first["cam2world"][0].tolist() if cameras else [],
            },
        }
        names = [f"demo_{i}" for i in range(len(ds))]
        n_valid = int(round(valid_fraction * len(names))) if len(names) > 1 else 0
        with atomic_path(out) as tmp, h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            total = 0
            for i, name in enumerate(names):
                ep = ds.episode(i)
                T = len(ep["actions"])
                g = data.create_group(name)
                full = proprio_keys(ep["proprio"])
                if "object" in ep:
                    full["object"] = ep["object"]
                for v, cam in enumerate(cameras):
                    full[f"{cam}_image"] = ep["rgb"][:, v]
                    full[f"{cam}_depth"] = ep["depth"][:, v, ..., None]
                for key, series in full.items():
                    g.create_dataset(f"obs/{key}", data=series[:T])
                    g.create_dataset(f"next_obs/{key}", data=series[1 : T + 1])
                g.create_dataset("actions", data=ep["actions"])
                g.create_dataset("rewards", data=ep["rewards"])
                dones = (ep["terminated"] | ep["success"]).astype(np.int64)
                dones[-1] = 1
                g.create_dataset("dones", data=dones)
                if "states" in ep:
                    g.create_dataset("states", data=ep["states"][:T])
                # What robomimic's layout has no place for, for a lossless import (robomimic's
                # readers ignore the group): the state after the last action, qsgf's own flags.
                own = g.create_group("qsgf")
                if "states" in ep:
                    own.create_dataset("final_state", data=ep["states"][T])
                for key in ("terminated", "truncated", "success"):
                    own.create_dataset(key, data=ep[key])
                if "reset_seed" in ep:
                    own.create_dataset("reset_seed", data=ep["reset_seed"])
                g.attrs["num_samples"] = T
                total += T
            data.attrs["total"] = total
            data.attrs["env_args"] = json.dumps(env_args)
            mask = f.create_group("mask")
            mask.create_dataset("train", data=np.array(names[: len(names) - n_valid], dtype="S"))
            mask.create_dataset("valid", data=np.array(names[len(names) - n_valid :], dtype="S"))
    return out


def _env_name(env_args, source: Path) -> str:
    """The robosuite env name of a robomimic file's `data.attrs["env_args"]`, or a one-line DatasetError naming the file."""
    try:
        args = json.loads(env_args)
    except (TypeError, ValueError) as err:
        raise DatasetError(f"{source}: data.attrs['env_args'] is not JSON ({err})") from None
    if not isinstance(args, dict) or not isinstance(args.get("env_name"), str):
        raise DatasetError(f"{source}: data.attrs['env_args'] names no env (robomimic's is a JSON object with an env_name string)")
    return args["env_name"]


def _demo_names(data, source: Path) -> list[str]:
    """The demos of a robomimic file's data group in order (demo_0, demo_1, ...), each with its
    states, actions and rewards; a one-line DatasetError naming the file and the first that is not."""
    import h5py

    names = list(data.keys())
    bad = [n for n in names if not (n.startswith("demo_") and n[5:].isdigit())]
    if bad:
        raise DatasetError(f"{source}: data holds {bad[:3]}, not demos named demo_N as robomimic writes them")
    if not names:
        raise DatasetError(f"{source} has no demos with stored states to re-render")
    names.sort(key=lambda n: int(n[5:]))
    for n in names:
        missing = [k for k in ("states", "actions", "rewards") if not isinstance(data[n], h5py.Group) or k not in data[n]]
        if missing:
            raise DatasetError(f"{source}: data/{n} lacks {missing}; every demo needs its stored states to re-render")
    return names


def robosuite_env_kwargs(env_id: str) -> dict:
    """`robosuite.make(task, **kwargs)` of the env qsgf simulated (qsgf.envs.robosuite_adapter's
    make_kwargs), with the robot's controller written out (robosuite's default for it, which
    the adapter runs) as robomimic's env_args carry it."""
    from qsgf.envs.robosuite_adapter import ALIASES, TASKS, import_robosuite, make_kwargs

    _, _, task = env_id.partition(":")
    task = ALIASES.get(task, task)
    import_robosuite()  # robosuite imported with its logging quiet, as the adapter imports it
    from robosuite.controllers import load_composite_controller_config

    robot = TASKS[task] if isinstance(TASKS[task], str) else TASKS[task][0]
    return {**make_kwargs(task), "controller_configs": load_composite_controller_config(robot=robot)}


def _rerender(env, states: np.ndarray, steps: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """An episode of `env`'s observations at each stored simulator state, with `steps` (the
    actions, rewards, ... of the T = len(states) - 1 steps between them)."""
    episode = stack_observations([env.observe_state(s) for s in states])
    episode.update(steps, states=states)
    return episode


def _check_partial_source(partial: Path, source: Path, source_content: str) -> None:
    """Refuses, in one line, to resume the interrupted run kept in `partial` when it was started
    from another content of `source` (the file replaced since, or another file of that name):
    its episodes would be mixed with the current file's."""
    meta_file = partial / "meta.json"
    if partial.is_symlink() or not meta_file.is_file():
        return  # nothing to resume (DatasetWriter refuses a link)
    if read_json(meta_file, "the interrupted run's settings").get("source_content") != source_content:
        raise ValueError(
            f"{partial} holds an interrupted run made from another file than {source} (its content differs, or was not "
            f"recorded): put back the file it was made from, or delete {partial} to start over"
        )


def _rerender_all(
    env,
    source: Path,
    out,
    meta: dict,
    origin: dict[str, str],
    episodes: list[Callable[[], tuple[np.ndarray, dict]]],
    overwrite: bool,
    progress: bool,
    desc: str,
) -> Path:
    """Every episode of `source` re-rendered into `out`, resuming its interrupted run (OUT.partial)
    only if that was made from the same content of `source`, wherever `source` lies now (`origin`,
    its name or path, is recorded in the file but does not decide)."""
    from qsgf.data.dataset import DatasetWriter

    source_content = content_id(source)
    _check_partial_source(Path(out).with_name(Path(out).name + ".partial"), source, source_content)
    writer = DatasetWriter(out, {**meta, "source_content": source_content}, overwrite=overwrite, origin=origin)
    done = set(writer.completed())
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(episodes), initial=len(done), desc=desc, unit="episode")
    for i, read in enumerate(episodes):
        if i not in done:
            writer.write_episode(i, _rerender(env, *read()))
            if bar is not None:
                bar.update()
    if bar is not None:
        bar.close()
    return writer.finalize(len(episodes))


def _meta(env, width: int, height: int, policy: str, **extra) -> dict:
    return {
        "env_id": env.env_id,
        "seed": 0,
        "policy": policy,
        "steps": 0,
        "cameras": env.camera_names,
        "width": width,
        "height": height,
        "segmentation_table": {str(k): list(v) for k, v in env.segmentation_table.items()},
        "versions": env.versions(),
        **({"object_layout": [list(piece) for piece in env.object_layout]} if getattr(env, "object_layout", None) else {}),
        **extra,
    }


def import_robomimic(
    source: str | os.PathLike,
    out: str | os.PathLike,
    cameras: list[str] | None = None,
    views: int | None = None,
    width: int = 128,
    height: int = 128,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Re-renders every demo of a robomimic file from its `states`. A demo of T states gives T
    observations and its first T - 1 actions (robomimic stores no state after the last action),
    unless qsgf exported it: then its `qsgf` group holds that state and the episode's own flags,
    and every transition comes back."""
    import h5py

    from qsgf.envs import make_env

    source = Path(source)
    try:
        f = h5py.File(source, "r")
    except OSError as err:
        raise DatasetError(f"{source} is not a readable HDF5 file: {err}") from err
    with f:
        if "data" not in f or "env_args" not in f["data"].attrs:
            raise DatasetError(f"{source} is not a robomimic dataset (no data group with env_args)")
        env_name = _env_name(f["data"].attrs["env_args"], source)
        demos = _demo_names(f["data"], source)

        def reader(name: str) -> Callable[[], tuple[np.ndarray, dict]]:
            def read():
                g = f["data"][name]
                states = g["states"][()]
                own = g.get("qsgf")
                if own is not None and "final_state" in own:
                    states = np.concatenate([states, own["final_state"][()][None]])
                T = len(states) - 1
                dones = g["dones"][()].astype(bool) if "dones" in g else np.zeros(T + 1, bool)
                steps = {
                    "actions": g["actions"][:T].astype(np.float32),
                    "rewards": g["rewards"][:T].astype(np.float32),
                    "terminated": np.zeros(T, bool),
                    "truncated": np.zeros(T, bool),
                    "success": dones[:T],
                    "reset_seed": np.int64(FOREIGN_RESET),
                }
                if own is not None:
                    steps.update({k: own[k][()][:T] for k in ("terminated", "truncated", "success") if k in own})
                    if "reset_seed" in own:
                        steps["reset_seed"] = np.int64(own["reset_seed"][()])
                return states, steps

            return read

        env = make_env(f"robosuite:{env_name}", cameras=cameras, views=views, width=width, height=height)
        try:
            return _rerender_all(
                env,
                source,
                out,
                _meta(env, width, height, "robomimic"),
                {"policy": f"robomimic:{source.name}"},
                [reader(n) for n in demos],
                overwrite,
                progress,
                f"re-render {source.name}",
            )
        finally:
            env.close()


def rerender_dataset(
    source: str | os.PathLike,
    out: str | os.PathLike,
    views: int,
    ring_subset: list[int] | None = None,
    width: int = 64,
    height: int = 64,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """A qsgf robosuite dataset seen by other cameras: every stored simulator state rendered
    again (e.g. a fast low-dimensional collection, `collect --views 0`, rendered for the
    encoders' ring later), with its actions, rewards and flags kept."""
    from qsgf.envs import make_env

    source = Path(source)
    if Path(out).resolve() == source.resolve():
        raise ValueError(f"out: {out} is the source dataset; write the re-rendered copy elsewhere")
    with MultiViewDataset(source) as ds:
        attrs = ds.attrs
        env_id = str(attrs.get("env_id", ""))
        if not simulator(env_id).robomimic:
            raise DatasetError(f"{source} holds {env_id!r}; re-rendering from states is for robosuite datasets")

        def reader(i: int) -> Callable[[], tuple[np.ndarray, dict]]:
            def read():
                ep = ds.episode(i)
                if "states" not in ep:
                    raise DatasetError(f"{source} episode {i} stores no simulator states to re-render")
                kept = ("actions", "rewards", "terminated", "truncated", "success", "reset_seed")
                return ep["states"], {k: ep[k] for k in kept if k in ep}

            return read

        env = make_env(env_id, views=views, ring_subset=ring_subset, width=width, height=height)
        try:
            meta = _meta(
                env,
                width,
                height,
                str(attrs.get("policy", "")),
                seed=int(attrs.get("seed", 0)),
                ring_views=views,
                workspace=list(env.workspace),
                action_noise=attrs.get("action_noise", 0.0),
            )
            episodes = [reader(i) for i in range(len(ds))]
            origin = {"rendered_from": str(source)}
            return _rerender_all(env, source, out, meta, origin, episodes, overwrite, progress, f"re-render {source.name}")
        finally:
            env.close()
