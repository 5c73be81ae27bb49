"""The linear probe (qsgf.linear_probe) of a trained encoder's feature points as they are and
lifted into the world by their softmax-expected depth (qsgf.model.encoder.world_points), without
training anything again: whether `model.encoder.keypoint_space = "world"` could make the object
more linearly readable for that encoder (docs/RESULTS.md, "Feature points in the world").

    python scripts/probe_lifted_points.py MODEL.pt RL_DATA.h5

MODEL.pt: a CNN-AE run's model.pt, or a QGFS run's with `model.encoder.keypoints`; RL_DATA.h5: a
dataset of the encoder's input cameras (the grid's RL data). Prints the probe of the image
points, of the points with their expected depths, of the world points, and of image and world
points together.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from qsgf.linear_probe import ProbeData
from qsgf.model.encoder import spatial_softmax, world_points
from qsgf.model.views import Views
from qsgf.pretraining.checkpoint import load_model
from qsgf.pretraining.config import input_positions


def point_maps(model) -> tuple[torch.nn.Module, torch.Tensor, int, float | None]:
    """(the convolutions before the spatial softmax, their log temperature, input channels per
    view, the depth scale where depth is an input) of a CNN-AE or keypoint QGFS model."""
    if hasattr(model.encoder, "convs"):  # CNN-AE: RGB only
        return model.encoder.convs, model.encoder.log_temperature, 3, None
    encoder = model.qgfs.encoder
    if not encoder.config.keypoints:
        raise SystemExit("MODEL: its encoder has no feature points (model.encoder.keypoints = 0)")
    scale = encoder.config.depth_scale if encoder.config.depth else None
    return encoder.keypoint_maps, encoder.log_temperature, encoder.inputs, scale


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model")
    parser.add_argument("data")
    args = parser.parse_args()
    model, cfg = load_model(args.model, "cpu")
    maps_of, log_temperature, inputs, depth_scale = point_maps(model)
    data = ProbeData(args.data, input_positions(cfg.data), cfg.data.ring_views)
    features: dict[str, list[np.ndarray]] = {"image": [], "image + depth": [], "world": [], "image + world": []}
    with torch.no_grad():
        for steps in data.steps:
            v = Views.of_steps(steps)
            B, V, H, W, _ = v.rgb.shape
            seen = torch.where(torch.isfinite(v.depth) & (v.depth > 0), v.depth, torch.zeros_like(v.depth))
            x = v.rgb if depth_scale is None else torch.cat([v.rgb, (seen / depth_scale)[..., None]], -1)
            maps = maps_of(x.reshape(B * V, H, W, inputs).permute(0, 3, 1, 2))
            points, weights = spatial_softmax(maps, log_temperature.exp(), with_weights=True)
            world = world_points(
                weights, points, seen.reshape(B * V, H, W), v.K.reshape(B * V, 3, 3), v.cam2world.reshape(B * V, 4, 4), (H, W)
            )
            coarse = torch.nn.functional.adaptive_avg_pool2d(seen.reshape(B * V, 1, H, W), maps.shape[-2:])[:, 0]
            expected_depth = (weights * coarse[:, None]).sum((2, 3))
            image, world, expected_depth = (t.reshape(B, -1).double().numpy() for t in (points, world, expected_depth))
            features["image"].append(image)
            features["image + depth"].append(np.concatenate([image, expected_depth], 1))
            features["world"].append(world)
            features["image + world"].append(np.concatenate([image, world], 1))
    for name, parts in features.items():
        r = data.score_features(np.concatenate(parts))
        print(f"{name:14s} position {r['position_mm']:.1f} mm, at rest {r.get('at_rest_mm', float('nan')):.1f} mm")


if __name__ == "__main__":
    main()
