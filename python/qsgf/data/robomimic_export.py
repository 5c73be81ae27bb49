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
`<camera>_depth` (T, H, W, 1) float32 metres, `robot0_proprio-state`, `object`. Our datasets
hold T + 1 observations per episode; `obs` are the first T and `next_obs` the last T.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from qsgf.atomic import atomic_path
from qsgf.data.dataset import DatasetError, MultiViewDataset, stack_observations


def export_robomimic(source: str | os.PathLike, out: str | os.PathLike, valid_fraction: float = 0.1) -> Path:
    import h5py

    out = Path(out)
    with MultiViewDataset(source) as ds:
        attrs = ds.attrs
        env_id = str(attrs.get("env_id", ""))
        if not env_id.startswith("robosuite:"):
            raise DatasetError(f"{source} holds {env_id!r}; robomimic export is for robosuite datasets")
        cameras = list(attrs["cameras"])
        env_args = {
            "env_name": env_id.split(":", 1)[1],
            "type": 1,  # robomimic's EnvType.ROBOSUITE_TYPE
            "env_kwargs": {
                "camera_names": cameras,
                "camera_heights": int(attrs["height"]),
                "camera_widths": int(attrs["width"]),
                "camera_depths": True,
                "use_camera_obs": True,
                "has_offscreen_renderer": True,
                "control_freq": 20,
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
                full = {"robot0_proprio-state": ep["proprio"]}
                if "object" in ep:
                    full["object"] = ep["object"]
                for v, cam in enumerate(cameras):
                    full[f"{cam}_image"] = ep["rgb"][:, v]
                    full[f"{cam}_depth"] = ep["depth"][:, v, ..., None]
                for key, series in full.items():
                    g.create_dataset(f"obs/{key}", data=series[:T])
                    g.create_dataset(f"next_obs/{key}", data=series[1:T + 1])
                g.create_dataset("actions", data=ep["actions"])
                g.create_dataset("rewards", data=ep["rewards"])
                dones = (ep["terminated"] | ep["success"]).astype(np.int64)
                dones[-1] = 1
                g.create_dataset("dones", data=dones)
                if "states" in ep:
                    g.create_dataset("states", data=ep["states"][:T])
                g.attrs["num_samples"] = T
                total += T
            data.attrs["total"] = total
            data.attrs["env_args"] = json.dumps(env_args)
            mask = f.create_group("mask")
            mask.create_dataset("train", data=np.array(names[: len(names) - n_valid], dtype="S"))
            mask.create_dataset("valid", data=np.array(names[len(names) - n_valid:], dtype="S"))
    return out


def import_robomimic(source: str | os.PathLike, out: str | os.PathLike, cameras: list[str] | None = None, views: int | None = None,
                     width: int = 128, height: int = 128, overwrite: bool = False, progress: bool = True) -> Path:
    """Re-renders every demo of a robomimic file from its `states`. A demo of T states gives T
    observations and its first T - 1 actions (the state after the last action is not stored)."""
    import h5py

    from qsgf.data.dataset import DatasetWriter
    from qsgf.envs import make_env

    source = Path(source)
    try:
        f = h5py.File(source, "r")
    except OSError as err:
        raise DatasetError(f"{source} is not a readable HDF5 file: {err}") from err
    with f:
        if "data" not in f or "env_args" not in f["data"].attrs:
            raise DatasetError(f"{source} is not a robomimic dataset (no data group with env_args)")
        env_name = json.loads(f["data"].attrs["env_args"])["env_name"]
        demos = sorted(f["data"].keys(), key=lambda n: int(n.split("_")[-1]))
        if not demos or "states" not in f["data"][demos[0]]:
            raise DatasetError(f"{source} has no demos with stored states to re-render")
        env = make_env(f"robosuite:{env_name}", cameras=cameras, views=views, width=width, height=height)
        try:
            meta = {"env_id": env.env_id, "seed": 0, "policy": f"robomimic:{source.name}", "steps": 0, "cameras": env.camera_names,
                    "width": width, "height": height, "segmentation_table": {str(k): list(v) for k, v in env.segmentation_table.items()},
                    "versions": env.versions()}
            writer = DatasetWriter(out, meta, overwrite=overwrite)
            done = set(writer.completed())
            bar = None
            if progress:
                from tqdm import tqdm

                bar = tqdm(total=len(demos), desc=f"re-render {source.name}", unit="demo")
            for i, name in enumerate(demos):
                if i not in done:
                    g = f["data"][name]
                    states = g["states"][()]
                    obs = [env.observe_state(s) for s in states]
                    T = len(states) - 1
                    dones = g["dones"][()].astype(bool) if "dones" in g else np.zeros(T + 1, bool)
                    episode = stack_observations(obs)
                    episode.update(
                        actions=g["actions"][:T].astype(np.float32), rewards=g["rewards"][:T].astype(np.float32),
                        terminated=np.zeros(T, bool), truncated=np.zeros(T, bool), success=dones[:T], states=states,
                    )
                    writer.write_episode(i, episode)
                if bar is not None:
                    bar.update()
            if bar is not None:
                bar.close()
            return writer.finalize(len(demos))
        finally:
            env.close()
