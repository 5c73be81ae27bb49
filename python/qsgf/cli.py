"""The `qsgf` command."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

# torch's OpenMP workers spin after each op; on few cores they steal the rasterizer's
# threads. Sleeping instead costs nothing here. Must be set before torch is imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def _demo(args: argparse.Namespace) -> int:
    from qsgf import demo, set_num_threads

    if args.threads:
        set_num_threads(args.threads)
    cfg = demo.DemoConfig(out=Path(args.out), size=args.size, views=args.views, steps=args.steps, seed=args.seed)
    print(f"qsgf demo: tabletop scene, {cfg.views} views at {cfg.size}x{cfg.size}, fitting for {cfg.steps} steps ...", flush=True)
    r = demo.run(cfg)
    print(f"  {r['gaussians']} Gaussians, RGB + 3-d semantics (C = 6), {r['threads']} threads")
    print(f"  render {r['views']} views: forward {r['forward_ms']:.1f} ms, backward {r['backward_ms']:.1f} ms (median per step)")
    print(f"  fit: L1 {r['loss_first']:.4f} -> {r['loss_last']:.4f}, RGB PSNR {r['psnr_start']:.1f} -> {r['psnr_fitted']:.1f} dB")
    print(f"  pictures: {r['scene_png']} (RGB | semantics | alpha | depth), {r['fit_png']} (start | fitted | target | semantics)")
    return 0


def _info(args: argparse.Namespace) -> int:
    import qsgf

    print(f"qsgf {qsgf.__version__}; rasterizer threads: {qsgf.get_num_threads()} (RAYON_NUM_THREADS or qsgf.set_num_threads)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="qsgf", description="Query-based semantic Gaussian fields for robot RL.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="render a Gaussian tabletop to PNG, fit it back by gradient descent, print timings")
    p.add_argument("--out", default="runs/demo", help="folder for the PNGs (default: runs/demo)")
    p.add_argument("--size", type=int, default=128, help="image width and height in pixels (default: 128)")
    p.add_argument("--views", type=int, default=4, help="number of ring cameras (default: 4)")
    p.add_argument("--steps", type=int, default=150, help="gradient steps of the fit (default: 150)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="rasterizer threads (default: all cores)")
    p.set_defaults(run=_demo)

    p = sub.add_parser("info", help="print the version and the rasterizer's thread count")
    p.set_defaults(run=_info)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    for name in ("size", "views", "steps"):
        if getattr(args, name, 1) < 1:
            print(f"qsgf {args.command}: --{name} must be >= 1", file=sys.stderr)
            return 2
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
