"""Seconds per 128 x 128 view of every HSE mask source x embedder that runs offline, against the
simulator masks + text embedder path measured in the same run. Writes benches/RESULTS-semantics.md.

    python benches/bench_semantics.py [--views 8] [--sam-views 2] [--size 128]

CLIP (ViT-B-32) and SAM (vit_b) are the real architectures with random weights, saved to a
temporary checkpoint and loaded through the same code as a user's file: the timings are those
of the real networks. What random weights change is the number of masks SAM keeps (none pass
its quality filters), so the embedder columns also give the time per mask, from which a trained
SAM's view (tens of masks) can be estimated.
The views are drawn scenes: boxes (objects) with a stripe each (their parts) on a grey floor.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

from qsgf.semantics.checkpoints import ModelOptions  # noqa: E402
from qsgf.semantics.embedders import NameEmbedder  # noqa: E402
from qsgf.semantics.maps import id_features  # noqa: E402
from qsgf.semantics.pooling import MODES, pooled_regions  # noqa: E402
from qsgf.semantics.simulator_masks import SimulatorMasks  # noqa: E402

MODE = "clip+mask+part"


def drawn_views(n: int, size: int, seed: int = 0):
    """n (rgb, segmentation) views and their id -> (object, part) table: 4 boxes, each with a
    stripe as its second part, on a floor (id 1)."""
    rng = np.random.default_rng(seed)
    table = {0: ("background", "background"), 1: ("floor", "floor")}
    for b in range(4):
        table[2 + 2 * b] = (f"box{b}", f"box{b}_body")
        table[3 + 2 * b] = (f"box{b}", f"box{b}_stripe")
    views = []
    for _ in range(n):
        seg = np.ones((size, size), np.int32)
        seg[: size // 4] = 0
        rgb = np.empty((size, size, 3), np.uint8)
        rgb[:] = (120, 120, 120)
        rgb[: size // 4] = (20, 20, 40)
        for b in range(4):
            h, w = rng.integers(size // 8, size // 3, 2)
            top, left = rng.integers(size // 4, size - h), rng.integers(0, size - w)
            seg[top : top + h, left : left + w] = 2 + 2 * b
            seg[top + h // 3 : top + h // 3 + max(2, h // 6), left : left + w] = 3 + 2 * b
            colour = rng.integers(0, 255, 3)
            rgb[top : top + h, left : left + w] = colour
            rgb[top + h // 3 : top + h // 3 + max(2, h // 6), left : left + w] = 255 - colour
        views.append((rgb + rng.integers(0, 8, rgb.shape).astype(np.uint8), seg))
    return views, table


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def per_view(source_hierarchies, embedder, views):
    """(embed + pool seconds per view, masks per view)."""
    masks = 0
    t0 = time.perf_counter()
    for (rgb, _), hierarchy in zip(views, source_hierarchies):
        emb = embedder.embed(rgb, hierarchy)
        pooled_regions(torch.from_numpy(hierarchy.masks), torch.from_numpy(emb), torch.from_numpy(hierarchy.levels), MODE)
        masks += len(hierarchy)
    return (time.perf_counter() - t0) / len(views), masks / len(views)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=8, help="views for the simulator-mask rows")
    ap.add_argument("--sam-views", type=int, default=2, help="views for the SAM rows (vit_b: tens of seconds each on 2 cores)")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--sam-points-per-side", type=int, default=32)
    ap.add_argument("--out", default=str(ROOT / "benches" / "RESULTS-semantics.md"))
    args = ap.parse_args()
    torch.manual_seed(0)
    views, table = drawn_views(args.views, args.size)
    sim = SimulatorMasks(table)
    loads = {}
    rows = []  # (masks, embedder, masks per view, mask seconds per view, embed seconds per view)

    # Reference: simulator masks + text, as `compute_maps` runs it (per id once, then a lookup per view).
    text, loads["text (all-MiniLM-L6-v2)"] = timed(NameEmbedder)
    text.embed_names(["warm up"])
    t0 = time.perf_counter()
    features = id_features(table, text.embed_names, MODE)
    for _, seg in views:
        features[seg]
    reference = (time.perf_counter() - t0) / len(views)
    rows.append(("sim", "text", np.mean([len(sim.hierarchy(None, seg).select(MODES[MODE])) for _, seg in views]), 0.0, reference))

    from qsgf.semantics.efficientnet import EfficientNetEmbedder

    image, loads["image (EfficientNet-Lite0)"] = timed(EfficientNetEmbedder)

    import open_clip

    from qsgf.semantics.clip import ClipEmbedder
    from qsgf.semantics.sam import SamMasks, load_sam

    with tempfile.TemporaryDirectory() as tmp:
        clip_file = Path(tmp) / "clip_vit_b_32_random.pt"
        torch.save(open_clip.create_model("ViT-B-32").state_dict(), clip_file)
        clip, loads["clip (ViT-B-32, from a checkpoint file)"] = timed(
            lambda: ClipEmbedder.from_options(ModelOptions(clip_checkpoint=str(clip_file)))
        )
        from segment_anything import sam_model_registry

        sam_file = Path(tmp) / "sam_vit_b_random.pth"
        torch.save(sam_model_registry["vit_b"]().state_dict(), sam_file)
        sam_model, loads["sam (vit_b, from a checkpoint file)"] = timed(lambda: load_sam(sam_file, "vit_b"))
    sam = SamMasks(sam_model, points_per_side=args.sam_points_per_side)  # SAM's own quality filters, as a user runs it

    for name, embedder in (("image", image), ("clip", clip)):
        embedder.embed(views[0][0], sim.hierarchy(views[0][0], views[0][1]))  # warm up
        hierarchies, seconds = timed(lambda: [sim.hierarchy(rgb, seg).select(MODES[MODE]) for rgb, seg in views])
        embed_s, masks = per_view(hierarchies, embedder, views)
        rows.append(("sim", name, masks, seconds / len(views), embed_s))

    sam_views = views[: args.sam_views]
    hierarchies, seconds = timed(lambda: [sam.hierarchy(rgb, None).select(MODES[MODE]) for rgb, _ in sam_views])
    for name, embedder in (("image", image), ("clip", clip)):
        embed_s, masks = per_view(hierarchies, embedder, sam_views)
        rows.append(("sam", name, masks, seconds / len(sam_views), embed_s))

    lines = [
        "# HSE mask sources x embedders",
        "",
        f"Written by `python benches/bench_semantics.py --views {args.views} --sam-views {args.sam_views} --size {args.size} "
        f"--sam-points-per-side {args.sam_points_per_side}` on {datetime.date.today()}, {platform.machine()}, "
        f"{os.cpu_count()} cores, torch {torch.__version__} (CPU, {torch.get_num_threads()} threads); mode {MODE}, "
        f"views of {args.size}², {args.views} views per simulator row, {args.sam_views} per SAM row.",
        "",
        "| masks | embedder | masks / view | masks s / view | embed + pool s / view | s / mask | total s / view | ratio to sim + text |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for masks_name, embedder_name, masks, mask_s, embed_s in rows:
        total = mask_s + embed_s
        per_mask = f"{embed_s / masks:.4f}" if masks and embedder_name != "text" else "-"
        lines.append(
            f"| {masks_name} | {embedder_name} | {masks:.1f} | {mask_s:.4f} | {embed_s:.4f} | {per_mask} | {total:.4f} | "
            f"{total / reference:.0f} |"
        )
    lines += [
        "",
        "sim + text is the reference as `compute_maps` runs it: the names are embedded and pooled once per segment id, "
        "and a view is a lookup (its row is that cost spread over the views, plus the lookup).",
        "CLIP and SAM carry random weights (the real architectures). SAM's rows are its image encoder (1024² input) "
        "and mask decoder on points_per_side² prompts; its quality filters reject every mask of a random model, so "
        "for a trained SAM (tens of masks per view) add its mask count times the embedder's `s / mask` of the sim "
        "rows (same crops, same cost), and SAM's post-processing of the masks it keeps (not measured here).",
        "",
        "Model loading, once per run:",
        "",
        "| model | load s |",
        "|---|---:|",
        *(f"| {k} | {v:.2f} |" for k, v in loads.items()),
        "",
    ]
    text_out = "\n".join(lines)
    print(text_out)
    Path(args.out).write_text(text_out)


if __name__ == "__main__":
    main()
