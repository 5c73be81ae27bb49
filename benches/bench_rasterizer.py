"""Side-by-side timings of qsgf.rasterize, in one run, against references measured in the
same run; writes benches/RESULTS.md.

    python benches/bench_rasterizer.py [--quick] [--out benches/RESULTS.md] [--baseline OTHER/python]

Rows:
- qsgf over N x image size x C (float32, one image, forward and forward+backward);
- the dense PyTorch reference of qsgf.render_dense on small scenes, with the ratio;
- 1 vs all threads;
- gsplat's pure-PyTorch projection and tile intersection (gsplat/cuda/_torch_impl.py) when
  gsplat is installed: its pixel rasterization there calls a CUDA kernel, so only these two
  stages can run on a CPU;
- the criterion results of `cargo bench` when target/criterion holds them.
Times are the best of several repeats (the machine is shared); ratios compare numbers
taken minutes apart in the same process.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

import qsgf  # noqa: E402
from qsgf import rasterize  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def scene(n: int, c: int, size: int, seed: int = 0, dtype=torch.float32, grad: bool = True):
    """Gaussians in [-1, 1]^2 x [2, 4] before a camera at the origin (fx = size), scales
    log-uniform in [0.005, 0.02]: a few pixels each at 128^2, like QGFS's depth points.
    The same distribution as the Rust benches (splat_core::synthetic::random_scene)."""
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.rand(*s, generator=g, dtype=dtype)
    gaussians = [
        torch.stack([r(n) * 2 - 1, r(n) * 2 - 1, r(n) * 2 + 2], -1)[None],
        r(1, n, 4) * 2 - 1,
        torch.exp(math.log(0.005) + r(1, n, 3) * math.log(4.0)),
        r(1, n) * 0.95 + 0.05,
        r(1, n, c),
    ]
    if grad:
        for t in gaussians:
            t.requires_grad_()
    cams = [
        torch.eye(4, dtype=torch.float64)[None],
        torch.tensor([[[size, 0, size / 2], [0, size, size / 2], [0, 0, 1.0]]], dtype=torch.float64),
    ]
    return gaussians, cams


def best_of(fn, repeats: int) -> float:
    fn()  # warm up
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


def time_qsgf(n, c, size, repeats, render=rasterize):
    gaussians, cams = scene(n, c, size)
    fwd = best_of(lambda: render(*gaussians, *cams, size, size), repeats)

    def step():
        out = render(*gaussians, *cams, size, size)
        (out[0].sum() + out[1].sum() + out[2].sum()).backward()

    return fwd, best_of(step, repeats)


def reference_rows(repeats):
    from qsgf.render_dense import render_dense

    rows = []
    for n, size in ((100, 32), (400, 64)):
        ref = lambda *a: render_dense(*a[:7], width=a[7], height=a[8])
        ours = time_qsgf(n, 6, size, repeats)
        dense = time_qsgf(n, 6, size, max(1, repeats // 2), render=ref)
        rows.append((n, size, ours, dense))
    return rows


def gsplat_rows(repeats):
    try:
        from gsplat.cuda import _torch_impl as gs
    except Exception as err:  # not installed, or fails to import without CUDA
        return f"gsplat not available here ({type(err).__name__}: {err})"
    rows = []
    for n in (5_000, 20_000):
        size = 128
        (means, quats, scales, opac, feats), (vm, K) = scene(n, 6, size)

        def stages():
            covars, _ = gs._quat_scale_to_covar_preci(quats[0], scales[0], compute_preci=False, triu=False)
            radii, means2d, depths, conics, _ = gs._fully_fused_projection(means[0], covars, vm.float(), K.float(), size, size)
            gs._isect_tiles(means2d, radii, depths, 16, size // 16, size // 16)
            return means2d, conics

        def stages_backward():
            m2, co = stages()
            (m2.sum() + co.sum()).backward()

        t_f = best_of(stages, repeats)
        t_fb = best_of(stages_backward, repeats)
        ours = time_qsgf(n, 6, size, repeats)
        rows.append((n, size, t_f, t_fb, ours))
    return rows


def criterion_rows():
    base = ROOT / "target" / "criterion" / "rasterize_f32"
    rows = []
    for est in sorted(base.glob("*/*/new/estimates.json")):
        kind, case = est.parts[-4], est.parts[-3]
        mean = json.loads(est.read_text())["mean"]["point_estimate"] / 1e6
        rows.append((case, kind, mean))
    return rows


TIMING_CHILD = """
import sys, json
sys.path.insert(0, {benches!r})
from bench_rasterizer import time_qsgf
print(json.dumps([time_qsgf(n, c, size, {repeats}) for n, size, c in {cases!r}]))
"""


def beside(baseline: str, cases, rounds: int, repeats: int) -> list[tuple[tuple, tuple, tuple]]:
    """Best forward and forward+backward of each case in this checkout and in `baseline` (a
    checkout's python/ folder with its extension built), each side in its own processes,
    alternating A B A B over `rounds` so that the machine's drift falls on both alike."""
    import subprocess

    code = TIMING_CHILD.format(benches=str(ROOT / "benches"), repeats=repeats, cases=list(cases))
    best = {side: [[math.inf, math.inf] for _ in cases] for side in ("this", "baseline")}
    for _ in range(rounds):
        for side, path in (("this", str(ROOT / "python")), ("baseline", baseline)):
            env = {**os.environ, "PYTHONPATH": path}
            out = subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True, text=True).stdout
            for i, (f, fb) in enumerate(json.loads(out.strip().splitlines()[-1])):
                best[side][i] = [min(best[side][i][0], f), min(best[side][i][1], fb)]
    return [(case, tuple(best["this"][i]), tuple(best["baseline"][i])) for i, case in enumerate(cases)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer cases and repeats")
    ap.add_argument("--out", default=str(ROOT / "benches" / "RESULTS.md"))
    ap.add_argument(
        "--baseline",
        default="",
        help="another checkout's python/ folder, its extension built (e.g. a `git worktree` of the commit before): "
        "the issue's two cases timed beside it, in alternating processes",
    )
    ap.add_argument("--baseline-name", default="", help="what the baseline is, for the table (e.g. its commit)")
    args = ap.parse_args()
    repeats = 3 if args.quick else 7
    threads = qsgf.get_num_threads()
    lines = [
        "# Rasterizer benchmark results",
        "",
        f"Written by `python benches/bench_rasterizer.py{' --quick' if args.quick else ''}` on "
        f"{time.strftime('%Y-%m-%d')}: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"{threads} rasterizer threads, torch {torch.__version__}, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}. "
        "Best of several runs, milliseconds; float32, one image.",
        "",
    ]

    def emit(s=""):
        print(s, flush=True)
        lines.append(s)

    emit("## qsgf.rasterize through the torch API")
    emit()
    emit("| N | image | C | forward ms | forward+backward ms |")
    emit("|---:|---:|---:|---:|---:|")
    ns = (5_000, 20_000) if args.quick else (5_000, 20_000, 100_000)
    cs = (3, 6) if args.quick else (3, 6, 16)
    for n in ns:
        for size in (128, 256):
            for c in cs:
                f, fb = time_qsgf(n, c, size, repeats)
                emit(f"| {n} | {size}² | {c} | {f:.2f} | {fb:.2f} |")
    emit()
    emit(
        "Targets of the speed issue, on the Rust API (examples/profile; PROFILE.md below): 20k / 128² / C = 6 forward+backward at most 8 ms, 100k / 256² / C = 16 at most 60 ms."
    )
    emit()

    if args.baseline:
        name = args.baseline_name or args.baseline
        emit(f"## Beside {name}")
        emit()
        emit(f"The same scenes through the torch API in this checkout and in {name}, each side in its own processes, ")
        emit(
            f"alternating over 5 rounds of {4 * repeats} calls (the first calls of a process fill the allocator's cache); best of each side, milliseconds."
        )
        emit()
        emit("| N | image | C | forward | baseline | ratio | forward+backward | baseline | ratio |")
        emit("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        for (n, size, c), (f, fb), (bf, bfb) in beside(args.baseline, [(20_000, 128, 6), (100_000, 256, 16)], 5, 4 * repeats):
            emit(f"| {n} | {size}² | {c} | {f:.2f} | {bf:.2f} | {bf / f:.2f}x | {fb:.2f} | {bfb:.2f} | {bfb / fb:.2f}x |")
        emit()

    emit("## Against the dense PyTorch reference (qsgf.render_dense), C = 6")
    emit()
    emit("| N | image | qsgf fwd | dense fwd | ratio | qsgf fwd+bwd | dense fwd+bwd | ratio |")
    emit("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n, size, (of, ofb), (df, dfb) in reference_rows(repeats):
        emit(f"| {n} | {size}² | {of:.2f} | {df:.1f} | {df / of:.0f}x | {ofb:.2f} | {dfb:.1f} | {dfb / ofb:.0f}x |")
    emit()

    emit("## Threads (20k Gaussians, 128², C = 6)")
    emit()
    emit("| threads | forward ms | forward+backward ms |")
    emit("|---:|---:|---:|")
    for t in sorted({1, threads}):
        qsgf.set_num_threads(t)
        f, fb = time_qsgf(20_000, 6, 128, repeats)
        emit(f"| {t} | {f:.2f} | {fb:.2f} |")
    qsgf.set_num_threads(threads)
    emit()

    emit("## gsplat's pure-PyTorch stages on CPU (projection + tile intersection only), C = 6, 128²")
    emit()
    g = gsplat_rows(repeats)
    if isinstance(g, str):
        emit(g)
    else:
        emit(
            "| N | gsplat torch: project+isect fwd | same, fwd+bwd | qsgf full render fwd | qsgf full fwd+bwd | ratio fwd | ratio fwd+bwd |"
        )
        emit("|---:|---:|---:|---:|---:|---:|---:|")
        for n, size, gf, gfb, (of, ofb) in g:
            emit(f"| {n} | {gf:.1f} | {gfb:.1f} | {of:.2f} | {ofb:.2f} | {gf / of:.1f}x | {gfb / ofb:.1f}x |")
        emit()
        emit("gsplat's torch rasterization of pixels calls its CUDA `rasterize_to_indices_in_range`, so the")
        emit("pixel stage, the expensive one, is not included on its side: the ratios are lower bounds.")
    emit()

    crit = criterion_rows()
    if crit:
        emit("## cargo bench (criterion, mean ms, Rust API without Python)")
        emit()
        emit("| case | forward | forward+backward |")
        emit("|---|---:|---:|")
        by_case: dict[str, dict[str, float]] = {}
        for case, kind, mean in crit:
            by_case.setdefault(case, {})[kind] = mean
        for case, d in by_case.items():
            emit(f"| {case} | {d.get('forward', float('nan')):.2f} | {d.get('forward_backward', float('nan')):.2f} |")
        emit()

    profile = ROOT / "benches" / "PROFILE.md"
    if profile.exists():
        lines.extend(["", profile.read_text().rstrip(), ""])
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
