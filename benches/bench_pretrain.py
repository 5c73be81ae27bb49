"""Pretraining speed of QGFS at the quickstart config (configs/pretrain-quickstart.toml: 2
input views + 1 target at 64x64, batch 2) on this machine, and where the time of one step
goes: encoder, decoder (query MLP + heads) and rendering, each forward and backward, measured
inside the same steps by cutting the autograd graph between the stages; then one step of every
method, and the same with glibc's default allocator instead of the freed memory `qsgf pretrain`
keeps (qsgf.memory), in processes of their own. Writes benches/RESULTS-pretrain.md.

    python benches/bench_pretrain.py [--steps 20] [--dataset FILE.h5] [--baseline OTHER/python]

Without --dataset the batch comes from the synthetic tabletop of the tests rendered at 64x64
from 12 ring views (no simulator needed).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from qsgf.devices import cpu_bf16_units  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def autocast(precision: str):
    """The autocast context `qsgf pretrain` runs the networks in at `train.precision`."""
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16")


def stage_times(model, batch, cfg, precision: str) -> dict[str, float]:
    from qsgf.model.losses import total_loss
    from qsgf.model.objective import batch_views

    H, W = batch["target_rgb"].shape[1:3]

    t0 = time.perf_counter()
    with autocast(precision):
        z = model.encode(batch_views(batch))
    t1 = time.perf_counter()
    z_cut = z.detach().requires_grad_()
    with autocast(precision):
        splats = model.splats(batch_views(batch), z_cut)
    t2 = time.perf_counter()
    cut = [s.detach().requires_grad_(s.requires_grad) for s in splats]
    out = model.render(type(splats)(*cut), batch["target_K"], batch["target_cam2world"], W, H)
    losses = total_loss(batch["target_rgb"], out.features[..., :3], batch.get("target_semantics"), out.features[..., 3:], 10**9, cfg.loss)
    t3 = time.perf_counter()
    losses["total"].backward()
    t4 = time.perf_counter()
    pairs = [(s, c.grad) for s, c in zip(splats, cut) if c.grad is not None]
    torch.autograd.backward([p for p, _ in pairs], [g for _, g in pairs])
    t5 = time.perf_counter()
    z.backward(z_cut.grad)
    t6 = time.perf_counter()
    return {
        "encoder forward": t1 - t0,
        "decoder forward": t2 - t1,
        "render + loss forward": t3 - t2,
        "render + loss backward": t4 - t3,
        "decoder backward": t5 - t4,
        "encoder backward": t6 - t5,
    }


@dataclass
class ConvCount:
    """One convolution shape of a step: its call's arguments and its FLOP (multiply-adds x 2),
    the gradients counted only where autograd computes them."""

    input: tuple[int, ...]
    weight: tuple[int, ...]
    stride: tuple[int, int]
    padding: tuple[int, int]
    groups: int
    calls: int = 0
    forward: float = 0.0
    input_gradient: float = 0.0
    weight_gradient: float = 0.0

    @property
    def name(self) -> str:
        o, _, kh, kw = self.weight
        return f"{self.input[1:]} -> {o} ch, {kh}x{kw}" + (f", {self.groups} groups" if self.groups > 1 else "")

    @property
    def total(self) -> float:
        return self.forward + self.input_gradient + self.weight_gradient


def conv_flops(step) -> list[ConvCount]:
    """Every convolution shape in one call of `step`, the largest FLOP first. Counted by
    wrapping torch.nn.functional.conv2d, which nn.Conv2d and the fused heads both call."""
    F = torch.nn.functional
    plain = F.conv2d
    counts: dict[tuple, ConvCount] = {}

    def counting(inp, weight, bias=None, stride=1, padding=0, dilation=1, groups=1):
        out = plain(inp, weight, bias, stride, padding, dilation, groups)
        _, i, kh, kw = weight.shape
        flop = 2.0 * out.numel() * i * kh * kw
        pair = lambda v: tuple(v) if isinstance(v, (tuple, list)) else (v, v)  # noqa: E731 - nn.Conv2d passes pairs
        key = (tuple(inp.shape), tuple(weight.shape), pair(stride), pair(padding), groups)
        c = counts.setdefault(key, ConvCount(*key))
        c.calls += 1
        c.forward += flop
        c.input_gradient += flop if inp.requires_grad else 0.0
        c.weight_gradient += flop if weight.requires_grad else 0.0
        return out

    F.conv2d = counting
    try:
        step()
    finally:
        F.conv2d = plain
    return sorted(counts.values(), key=lambda c: -c.total)


def sgemm_rate() -> float:
    """The best FLOP/s of float32 matrix products (1024^2 and 2048^2, best of 10 each) at this
    process's torch threads: what this machine's convolutions could reach at most."""
    best = 0.0
    for n in (1024, 2048):
        a, b = torch.randn(n, n), torch.randn(n, n)
        for _ in range(10):
            t0 = time.perf_counter()
            torch.mm(a, b)
            best = max(best, 2.0 * n**3 / (time.perf_counter() - t0))
    return best


def largest_conv_parts(conv: ConvCount) -> dict[str, float]:
    """Seconds (best of 12) of `conv`'s forward, input gradient and weight gradient alone, in
    the channels-last layout the decoder runs its convolutions in."""
    x = torch.randn(*conv.input).contiguous(memory_format=torch.channels_last)
    w = torch.randn(*conv.weight)
    s, p = conv.stride, conv.padding
    with torch.no_grad():
        y = torch.nn.functional.conv2d(x, w, stride=s, padding=p, groups=conv.groups)
    g = torch.randn_like(y)
    conv_backward = torch.ops.aten.convolution_backward

    def part(fn) -> float:
        best = float("inf")
        for _ in range(12):
            t0 = time.perf_counter()
            fn()
            best = min(best, time.perf_counter() - t0)
        return best

    args = (list(s), list(p), [1, 1], False, [0, 0], conv.groups)
    with torch.no_grad():
        return {
            "forward": part(lambda: torch.nn.functional.conv2d(x, w, stride=s, padding=p, groups=conv.groups)),
            "input gradient": part(lambda: conv_backward(g, x, w, None, *args, [True, False, False])),
            "weight gradient": part(lambda: conv_backward(g, x, w, None, *args, [False, True, False])),
        }


def bound_section(rows: list[ConvCount], step_s: float, render_s: float) -> list[str]:
    """Why the step is as fast as it is: the convolutions' FLOP (`conv_flops`) at the machine's
    matrix-product rate, beside the measured step and rendering; then the largest convolution
    timed alone."""
    total = [sum(getattr(r, k) for r in rows) for k in ("forward", "input_gradient", "weight_gradient")]
    rate = sgemm_rate()
    conv_s = sum(total) / rate
    floor_s = conv_s + render_s

    def row(name: str, parts: list[float]) -> str:
        return f"| {name} | {parts[0] / 1e9:.3f} | {parts[1] / 1e9:.3f} | {parts[2] / 1e9:.3f} | {sum(parts) / sum(total):.0%} |"

    lines = [
        "",
        "## What bounds the step (float32)",
        "",
        f"Every convolution of one step, counted as it runs (the gradients only where autograd computes them): "
        f"**{sum(total) / 1e9:.2f} GFLOP** ({total[0] / 1e9:.2f} forward, {total[1] / 1e9:.2f} input gradients, "
        f"{total[2] / 1e9:.2f} weight gradients). torch's float32 matrix product reaches **{rate / 1e9:.0f} GFLOP/s** "
        f"at its {torch.get_num_threads()} threads in this run (best of 1024² and 2048²), so the convolutions alone "
        f"cannot take less than **{conv_s * 1000:.0f} ms**; with rendering and the losses (forward and backward "
        f"above, {render_s * 1000:.0f} ms) a step cannot take less than **{floor_s * 1000:.0f} ms** without fewer "
        f"FLOP, against the measured {step_s * 1000:.0f} ms ({step_s / floor_s:.2f}x that floor; twice the speed "
        f"would be {step_s * 500:.0f} ms).",
        "",
        "| convolution (input C, H, W) | forward GFLOP | input-gradient GFLOP | weight-gradient GFLOP | share of the step's convolution FLOP |",
        "|---|---:|---:|---:|---:|",
        *(row(r.name, [r.forward, r.input_gradient, r.weight_gradient]) for r in rows[:6]),
    ]
    if len(rows) > 6:
        rest = rows[6:]
        lines.append(
            row(f"{len(rest)} others", [sum(getattr(r, k) for r in rest) for k in ("forward", "input_gradient", "weight_gradient")])
        )
    largest = rows[0]
    per_call = largest.forward / largest.calls
    lines += [
        "",
        f"The largest, {largest.name} over {largest.input[0]} images ({per_call / 1e9:.2f} GFLOP per part and call), "
        "alone, channels-last, best of 12:",
        "",
        "| part | ms | GFLOP/s |",
        "|---|---:|---:|",
        *(f"| {k} | {v * 1000:.1f} | {per_call / v / 1e9:.0f} |" for k, v in largest_conv_parts(largest).items()),
    ]
    return lines


def beside(args, rounds: int) -> list[str]:
    """QGFS's full step at the quickstart config in this checkout (float32, bfloat16) and in
    `args.baseline` (float32), each a process of its own running this script with
    --step-only, alternating over `rounds`; the median of each side's per-process medians."""
    import subprocess

    sides = {"this fp32": (ROOT / "python", "fp32"), "this bf16": (ROOT / "python", "bf16"), "baseline fp32": (args.baseline, "fp32")}
    ms = {k: [] for k in sides}
    extra = ["--dataset", args.dataset] if args.dataset else []
    for _ in range(rounds):
        for name, (path, precision) in sides.items():
            env = {**os.environ, "PYTHONPATH": str(path)}
            cmd = [sys.executable, __file__, "--step-only", precision, "--steps", str(args.steps), *extra]
            out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
            ms[name].append(json.loads(out.strip().splitlines()[-1])["ms"])
    med = {k: float(np.median(v)) for k, v in ms.items()}
    base = med["baseline fp32"]
    name = args.baseline_name or args.baseline
    return [
        "",
        f"## Beside {name}",
        "",
        f"One QGFS optimiser step as above, each side in processes of its own ({args.steps} steps each), "
        f"alternating over {rounds} rounds; median over the rounds.",
        "",
        "| checkout, precision | ms per step | iterations/s | vs the baseline's float32 |",
        "|---|---:|---:|---:|",
        *(f"| {k} | {v:.0f} | {1000 / v:.2f} | {base / v:.2f}x |" for k, v in med.items()),
    ]


METHODS = ("qgfs", "cnn-ae", "curl", "nerf-rl", "snerl", "gsrl")


def method_step(method: str, cfg, batch: dict, steps: int) -> tuple[float, int]:
    """Median ms and page faults of one optimiser step of `method` (the quickstart config on
    `cfg`'s data) on `batch`, after 3 steps not counted."""
    from qsgf import config as config_io
    from qsgf.pretraining import PretrainConfig, build_model, resolve

    mcfg = config_io.load(PretrainConfig, ROOT / "configs" / "pretrain-quickstart.toml")
    mcfg.method = method
    mcfg.data.dataset, mcfg.data.semantics = cfg.data.dataset, cfg.data.semantics
    mcfg = resolve(mcfg).config  # from the dataset: the scene's box, NeRF-RL's object slots, SNeRL's classes
    torch.manual_seed(0)
    m = build_model(mcfg)
    o = torch.optim.Adam(m.parameters(), lr=1e-4)
    times, faults = [], []
    for i in range(3 + max(1, steps)):
        f0, t0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.perf_counter()
        loss = m(batch, 10**9 + i)["total"]
        o.zero_grad(set_to_none=True)
        loss.backward()
        o.step()
        times.append(time.perf_counter() - t0)
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
    return float(np.median(times[3:])) * 1000, int(np.median(faults[3:]))


def allocator_section(args, rounds: int) -> tuple[list[str], dict[tuple[str, str], dict[str, float]]]:
    """Each method's step with freed memory kept in the process (what `qsgf pretrain` does:
    qsgf.memory) and with glibc's default allocator, each a process of its own running this
    script with --method-only, alternating over `rounds`; the section's lines and, by (method,
    "kept" | "default"), the median over the rounds of the per-process medians."""
    import subprocess

    extra = ["--dataset", args.dataset] if args.dataset else []
    steps = max(2, args.steps // 2)
    runs = {(m, a): [] for m in METHODS for a in ("kept", "default")}
    for _ in range(rounds):
        for method, allocator in runs:
            cmd = [
                sys.executable,
                __file__,
                "--method-only",
                method,
                "--allocator",
                allocator,
                "--steps",
                str(steps),
                *extra,
            ]
            out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
            runs[method, allocator].append(json.loads(out.strip().splitlines()[-1]))
    med = {k: {q: float(np.median([r[q] for r in v])) for q in ("ms", "faults")} for k, v in runs.items()}
    lines = [
        "",
        "## Freed memory kept, or glibc's default allocator",
        "",
        "glibc's malloc unmaps every freed block over its mmap threshold (at most 32 MiB), so a step whose "
        "tensors are larger faults their pages in again, and the kernel zeroes each one. `qsgf pretrain` keeps "
        "freed memory in the process instead (`train.retain_freed_memory`, qsgf.memory). Each method's step as "
        f"above under each setting, in processes of their own ({steps} steps each after 3), "
        f"alternating over {rounds} rounds; median over the rounds.",
        "",
        "| method | ms per step, kept | ms per step, glibc's default | default / kept | page faults per step, kept | default |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for m in METHODS:
        kept, default = med[m, "kept"], med[m, "default"]
        lines.append(
            f"| {m} | {kept['ms']:.0f} | {default['ms']:.0f} | {default['ms'] / kept['ms']:.2f}x | {kept['faults']:.0f} | {default['faults']:.0f} |"
        )
    return lines, med


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--dataset", default="")
    parser.add_argument(
        "--baseline",
        default="",
        help="another checkout's python/ folder (e.g. a `git worktree` of the commit before): its float32 step "
        "timed beside this checkout's two precisions, in alternating processes",
    )
    parser.add_argument("--baseline-name", default="", help="what the baseline is, for the table (e.g. its commit)")
    parser.add_argument("--step-only", choices=("fp32", "bf16"), default="", help=argparse.SUPPRESS)  # a child of --baseline
    parser.add_argument("--method-only", choices=METHODS, default="", help=argparse.SUPPRESS)  # a child of allocator_section
    parser.add_argument("--allocator", choices=("kept", "default"), default="kept", help=argparse.SUPPRESS)
    args = parser.parse_args()

    import qsgf
    from qsgf import config as config_io
    from qsgf.model.losses import total_loss
    from qsgf.model.objective import batch_views
    from qsgf.pretraining import PretrainConfig, build_model, resolve
    from qsgf.pretraining.samples import PretrainSamples
    from qsgf.pretraining.train import collate

    cfg = config_io.load(PretrainConfig, ROOT / "configs" / "pretrain-quickstart.toml")
    # Freed memory kept as `qsgf pretrain` keeps it (a --baseline checkout from before qsgf.memory
    # has no such setting: glibc's default); a child of allocator_section as it was told.
    keep = args.allocator == "kept" if args.method_only else getattr(cfg.train, "retain_freed_memory", False)
    if keep:
        from qsgf.memory import retain_freed_memory

        retain_freed_memory()
    tmp = None
    if args.dataset:
        dataset = Path(args.dataset)
        semantics = None
    else:
        from synthetic_data import write_tabletop_dataset

        tmp = tempfile.TemporaryDirectory()
        dataset, semantics = write_tabletop_dataset(Path(tmp.name) / "tabletop.h5", episodes=2, steps=1, views=12, size=64)
    cfg.data.dataset = str(dataset)
    cfg.data.semantics = str(semantics) if semantics else ""
    cfg = resolve(cfg).config
    torch.manual_seed(0)
    model = build_model(cfg).qgfs
    opt = torch.optim.Adam(model.parameters(), lr=cfg.train.lr)
    samples = PretrainSamples(dataset, [0], cfg.data.inputs, (), semantics, cfg.model.workspace)
    batch = collate([samples[i % len(samples)] for i in range(cfg.train.batch_size)])
    H, W = batch["target_rgb"].shape[1:3]

    def full_step(precision: str):
        with autocast(precision):
            z = model.encode(batch_views(batch))
            splats = model.splats(batch_views(batch), z)
        out = model.render(splats, batch["target_K"], batch["target_cam2world"], W, H)
        losses = total_loss(
            batch["target_rgb"], out.features[..., :3], batch.get("target_semantics"), out.features[..., 3:], 10**9, cfg.loss
        )
        opt.zero_grad(set_to_none=True)
        losses["total"].backward()
        opt.step()

    if args.method_only:  # one method's median step under one allocator setting, for allocator_section
        ms, faults = method_step(args.method_only, cfg, batch, args.steps)
        print(json.dumps({"ms": ms, "faults": faults}))
        return
    if args.step_only:  # one precision's median step, for the --baseline comparison of a parent process
        for _ in range(3):
            full_step(args.step_only)
        times = []
        for _ in range(args.steps):
            t0 = time.perf_counter()
            full_step(args.step_only)
            times.append(time.perf_counter() - t0)
        print(json.dumps({"ms": 1000 * float(np.median(times))}))
        return

    precisions = ("fp32", "bf16")
    for _ in range(3):
        for p in precisions:
            full_step(p)
    step_times = {p: [] for p in precisions}
    stages = {p: [] for p in precisions}
    for _ in range(args.steps):
        for p in precisions:  # interleaved, so that the machine's noise falls on both alike
            t0 = time.perf_counter()
            full_step(p)
            step_times[p].append(time.perf_counter() - t0)
            opt.zero_grad(set_to_none=True)
            stages[p].append(stage_times(model, batch, cfg, p))
    med = {p: float(np.median(step_times[p])) for p in precisions}
    stage_med = {p: {k: float(np.median([s[k] for s in stages[p]])) for k in stages[p][0]} for p in precisions}
    total = {p: sum(stage_med[p].values()) for p in precisions}
    n_gauss = cfg.train.batch_size * cfg.data.inputs * H * W
    lines = [
        "# QGFS pretraining speed (benches/bench_pretrain.py)",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
        f"rasterizer threads {qsgf.get_num_threads()}, torch threads {torch.get_num_threads()}, "
        f"CPU bf16 units (AMX / AVX-512 BF16): {', '.join(cpu_bf16_units()) or 'none'}.",
        f"Config: configs/pretrain-quickstart.toml (latent {cfg.model.encoder.latent}, batch {cfg.train.batch_size}, "
        f"{cfg.data.inputs} input views + 1 target at {W}x{H}: {n_gauss} Gaussians per step, RGB{' + 3-d semantics' if semantics else ' only'}), "
        f"data: {'synthetic tabletop (tests/synthetic_data.py)' if not args.dataset else Path(args.dataset).name}; "
        f"median of {args.steps} steps per precision, the two precisions' steps interleaved in one run. "
        '`train.precision = "bf16"` runs the encoder and decoder under torch.autocast (bfloat16); '
        "rendering, losses, weights and Adam stay in float32.",
        "",
        f"**fp32: {1 / med['fp32']:.2f} iterations/s** ({med['fp32'] * 1000:.0f} ms per optimiser step, Adam included); "
        f"**bf16: {1 / med['bf16']:.2f} iterations/s** ({med['bf16'] * 1000:.0f} ms): "
        f"**{med['fp32'] / med['bf16']:.2f}x**.",
        "",
        "| stage | fp32 ms (median) | share | bf16 ms (median) | share | fp32 / bf16 |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for k in stage_med["fp32"]:
        a, b = stage_med["fp32"][k], stage_med["bf16"][k]
        lines.append(f"| {k} | {a * 1000:.1f} | {a / total['fp32']:.0%} | {b * 1000:.1f} | {b / total['bf16']:.0%} | {a / b:.2f}x |")
    groups = {
        "encoder": ("encoder forward", "encoder backward"),
        "decoder": ("decoder forward", "decoder backward"),
        "rendering (+ losses)": ("render + loss forward", "render + loss backward"),
    }
    lines += ["", "| part | fp32 share of the step's stages | bf16 share |", "|---|---:|---:|"]
    for name, keys in groups.items():
        lines.append(
            f"| {name} | {sum(stage_med['fp32'][k] for k in keys) / total['fp32']:.0%} "
            f"| {sum(stage_med['bf16'][k] for k in keys) / total['bf16']:.0%} |"
        )
    render_s = stage_med["fp32"]["render + loss forward"] + stage_med["fp32"]["render + loss backward"]
    lines += bound_section(conv_flops(lambda: full_step("fp32")), med["fp32"], render_s)
    # Every method's optimiser step on the same batch (the paper's argument: splatting from
    # surface queries is cheaper than NeRF's ray sampling).
    lines += [
        "",
        "## One optimiser step of each method on the same batch",
        "",
        f"Batch as above; NeRF-RL / SNeRL sample {cfg.nerf.rays} rays per sample with {cfg.nerf.coarse} + {cfg.nerf.fine} "
        "points (coarse + fine); CNN-AE (Finn's spatial autoencoder) reconstructs the input views in grayscale at "
        f"{cfg.cnn_ae.target_size}x{cfg.cnn_ae.target_size}; CURL encodes two crops; GSRL renders the target "
        "from QGFS's per-pixel Gaussians without z or semantics (its PointNet trains in RL: benches/RESULTS-rl.md). "
        "Each method's steps run in processes of their own, as `qsgf pretrain` runs them (the next section's "
        '"kept" column).',
        "",
        "| method | ms per step (median) | vs QGFS | supervised pixels per step | ms per 1000 supervised pixels |",
        "|---|---:|---:|---:|---:|",
    ]
    B = cfg.train.batch_size
    pixels = {
        "qgfs": B * H * W,
        "cnn-ae": B * cfg.data.inputs * cfg.cnn_ae.target_size**2,
        "curl": 0,
        "nerf-rl": B * cfg.nerf.rays,
        "snerl": B * cfg.snerl.rays,
        "gsrl": B * H * W,
    }
    allocator_lines, steps_ms = allocator_section(args, rounds=3)  # the table's steps: its "kept" column
    method_ms = {method: steps_ms[method, "kept"]["ms"] for method in METHODS}
    for method, ms in method_ms.items():
        per = f"{1000 * ms / pixels[method]:.1f}" if pixels[method] else "n/a (contrastive)"
        lines.append(f"| {method} | {ms:.0f} | {ms / method_ms['qgfs']:.2f}x | {pixels[method] or '-'} | {per} |")
    lines += allocator_lines
    if args.baseline:
        lines += beside(args, rounds=5)
    text = "\n".join(lines) + "\n"
    print(text)
    (ROOT / "benches" / "RESULTS-pretrain.md").write_text(text)
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
