"""Export of a robosuite dataset to robomimic's HDF5 layout, for offline RL (BCQ, IQL, IRIS)
and so that robomimic's own tooling can read our demonstrations.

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
import tempfile
from pathlib import Path

import numpy as np

from qsgf.data.dataset import DatasetError, MultiViewDataset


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
        out.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=out.parent, suffix=".tmp")
        os.close(fd)
        try:
            with h5py.File(tmp, "w") as f:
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
            os.replace(tmp, out)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    return out
