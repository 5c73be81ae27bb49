"""`qsgf render MODEL DATASET`: a QGFS model's renders of every camera of a dataset state
(RGB, semantics, depth) beside the ground truth, as PNG grids."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from qsgf.data.dataset import MultiViewDataset
from qsgf.devices import resolve_device
from qsgf.model.views import Views
from qsgf.pretraining.checkpoint import load_model
from qsgf.pretraining.config import input_positions


def render_novel_views(
    model_path: str | os.PathLike,
    dataset: str | os.PathLike,
    out: str | os.PathLike,
    episode: int = 0,
    steps: tuple[int, ...] = (0,),
    device: str | torch.device = "auto",
) -> list[Path]:
    """`qsgf render`: encode a state's input views (the first group's inputs of the model's
    config) and render every view of the dataset's cameras; one PNG per state with rows
    ground truth | rendered RGB | rendered semantics | rendered depth, one column per view.
    The model runs on `device` (a qsgf.devices spec)."""
    from qsgf.atomic import check_no_links, check_sibling
    from qsgf.viz import codes_to_rgb, depth_to_gray, save_grid

    device = resolve_device(device)
    method, cfg = load_model(model_path, device)
    if cfg.method != "qgfs":
        raise ValueError(f"qsgf render draws QGFS models; {model_path} was pretrained with method {cfg.method!r}")
    model = method.qgfs
    out = Path(out)
    written = []
    with MultiViewDataset(dataset) as ds:
        if not 0 <= episode < len(ds):
            raise ValueError(f"episode: {dataset} has episodes 0..{len(ds) - 1}, got {episode}")
        ep = ds.episode(episode)
        ring = ds.full_ring()
    num_views, H, W = ep["rgb"].shape[1:4]
    if num_views != cfg.data.ring_views + cfg.data.wrist or (ring is not None and ring[0] != cfg.data.ring_views):
        raise ValueError(
            f"dataset: {dataset} has {num_views} cameras per state, the model was pretrained on a ring of {cfg.data.ring_views}"
            + (" and the gripper's camera" if cfg.data.wrist else "")
        )
    learnt_size = getattr(method, "image_size", None)  # (height, width); None: not recorded (an older model.pt)
    if learnt_size is not None and (H, W) != tuple(learnt_size):
        h, w = learnt_size
        raise ValueError(f"dataset: {dataset} holds {W}x{H} views, the model {model_path} learnt from {w}x{h} views")
    inputs = input_positions(cfg.data)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out: {out} is a file; give a folder for the PNGs")
    check_no_links(out, "--out")
    pngs = {t: out / f"episode{episode:03d}_step{t:04d}.png" for t in steps}
    for t, png in pngs.items():  # every step before anything is drawn: no PNG written for a command that is refused
        if not 0 <= t < len(ep["rgb"]):
            raise ValueError(f"steps: episode {episode} has observations 0..{len(ep['rgb']) - 1}, got {t}")
        check_sibling(png, "--out")  # no file of the user's replaced
    for t, png in pngs.items():
        state = Views.of_steps({k: ep[k][t : t + 1] for k in Views._fields}).to(device)
        views = state.select(inputs)
        with torch.no_grad():
            z = model.encode(views)
            splats = model.splats(views, z)
            rows = [[], [], [], []]
            for v in range(num_views):
                r = model.render(splats, state.K[:, v], state.cam2world[:, v], W, H)
                rows[0].append(state.rgb[0, v])
                rows[1].append(r.features[0, ..., :3].clamp(0, 1))
                rows[2].append(codes_to_rgb(r.features[0, ..., 3:]))
                rows[3].append(depth_to_gray(r.depth[0], r.alpha[0]))
        written.append(save_grid(rows, png))
    return written
