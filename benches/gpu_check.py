"""The short check to run when a CUDA machine is lent (about 10 minutes): the device-marked
tests, 50 QGFS pretraining steps at the paper's config on the GPU beside the same steps on the
host's CPU, one scene rendered by gsplat (if it imports and compiles) and by the Rust
rasterizer through the CPU fallback, compared pixel by pixel and gradient by gradient, and
DAPG on StackCube in ManiSkill3's GPU simulation (`dapg.simulation = "batched"`) at 64 and 256
envs on the privileged state and at 64 envs through the QGFS encoder of the pretraining steps
(two 64x64 cameras rendered in one batch), beside 2 envs simulated one by one on the host;
then benches/paper_cells.py on the GPU, the hours of each cell of the paper grid. Writes
RESULTS-gpu.md and RESULTS-paper-cells-gpu.md into --out (default benches/).

    python benches/gpu_check.py [--out DIR] [--steps 50] [--cpu-steps 10] [--dapg-iterations 3]

On a machine without CUDA it says so and exits 1 before doing anything else.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "benches"))

from paper_cells import dapg_steps_per_s, pretraining_step_seconds  # noqa: E402


def device_tests() -> tuple[int, str]:
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "tests/test_devices.py", "-p", "no:cacheprovider"], cwd=ROOT, capture_output=True, text=True
    )
    return proc.returncode, (proc.stdout.strip().splitlines() or ["(no output)"])[-1]


def dapg_on_stackcube(num_envs: int, iterations: int, device: str, checkpoint: Path | None = None) -> float:
    """Environment steps per second of DAPG on StackCube (50 steps per env and iteration, 4
    minibatches) through the privileged state, or through `checkpoint`'s frozen encoder at 64x64."""
    from qsgf.envs.maniskill_adapter import ManiSkillAdapter
    from qsgf.representation import load_encoder
    from qsgf.rl.encoders import LowDimEncoder

    if checkpoint is None:
        probe = ManiSkillAdapter("StackCube", views=0)
        encoder = LowDimEncoder(probe.reset(seed=0).extras["object"].shape[0])
        probe.close()
    else:
        encoder = load_encoder(checkpoint, "cpu")
    return dapg_steps_per_s(encoder.to(device), num_envs, 50, 4, iterations, 64, device)


def compare_renders(size: int = 256, n: int = 20_000) -> dict[str, float]:
    """gsplat on CUDA against the Rust rasterizer on the same scene: max pixel difference of
    the features and alpha, and the cosine of the gradients of the means and opacities."""
    from qsgf import render

    g = torch.Generator().manual_seed(0)
    means = torch.randn(n, 3, generator=g) * 0.3 + torch.tensor([0.0, 0.0, 2.5])
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1)
    scales = torch.rand(n, 3, generator=g) * 0.02 + 0.005
    opac = torch.rand(n, generator=g) * 0.8 + 0.1
    feats = torch.rand(n, 6, generator=g)
    view = torch.eye(4)[None]  # (B, 4, 4): one camera per scene
    K = torch.tensor([[[size, 0.0, size / 2], [0.0, size, size / 2], [0.0, 0.0, 1.0]]])
    outs = {}
    for name, dev in (("cpu", "cpu"), ("cuda", "cuda")):
        leaves = [t[None].clone().to(dev).requires_grad_() for t in (means, quats, scales, opac, feats)]  # one scene, batch 1
        o = render.rasterize(*leaves, view.to(dev), K.to(dev), size, size)
        (o.features.square().sum() + o.alpha.sum()).backward()
        outs[name] = (o.features.detach().cpu(), o.alpha.detach().cpu(), leaves[0].grad.cpu(), leaves[3].grad.cpu())
    c, k = outs["cpu"], outs["cuda"]
    cos = lambda a, b: float(torch.nn.functional.cosine_similarity(a.flatten(), b.flatten(), dim=0))  # noqa: E731
    return {
        "path": "gsplat" if render._gsplat() is not None else "copy through the CPU",
        "max |features|": float((c[0] - k[0]).abs().max()),
        "max |alpha|": float((c[1] - k[1]).abs().max()),
        "cos grad means": cos(c[2], k[2]),
        "cos grad opacities": cos(c[3], k[3]),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(ROOT / "benches"))
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--cpu-steps", type=int, default=10)
    p.add_argument("--dapg-iterations", type=int, default=3)
    args = p.parse_args()
    if not torch.cuda.is_available():
        print("gpu_check: torch sees no CUDA GPU here; run it on a machine with one")
        return 1
    from synthetic_data import write_tabletop_dataset

    lines = [
        "# On a CUDA GPU",
        "",
        f"`python benches/gpu_check.py`, {time.strftime('%Y-%m-%d')}: {torch.cuda.get_device_name(0)}, torch {torch.__version__} "
        f"(CUDA {torch.version.cuda}), host {platform.processor() or platform.machine()} with {os.cpu_count()} cores.",
        "",
    ]
    rc, tail = device_tests()
    lines += [f"- tests/test_devices.py: {tail} (exit {rc})"]
    with tempfile.TemporaryDirectory() as tmp:
        dataset, _ = write_tabletop_dataset(Path(tmp) / "tabletop.h5", episodes=3, steps=2, views=12, size=128)
        gpu = pretraining_step_seconds(dataset, "cuda", args.steps, Path(tmp) / "gpu", batch=2)
        cpu = pretraining_step_seconds(dataset, "cpu", args.cpu_steps, Path(tmp) / "cpu", batch=2)
        lines += [
            f"- QGFS pretraining step, configs/pretrain-paper.toml at 128x128, batch 2: GPU {gpu * 1e3:.0f} ms ({args.steps} steps), "
            f"host CPU {cpu * 1e3:.0f} ms ({args.cpu_steps} steps): {cpu / gpu:.1f}x",
        ]
        r = compare_renders()
        lines += [
            "- 20k Gaussians at 256x256, C = 6, CUDA path: "
            + ", ".join(f"{k} {v if isinstance(v, str) else f'{v:.3g}'}" for k, v in r.items())
        ]
        print("\n".join(lines), flush=True)  # what is measured so far, should ManiSkill fail
        try:
            host = dapg_on_stackcube(2, args.dapg_iterations, "cpu")
            rows = [("privileged state", n, dapg_on_stackcube(n, args.dapg_iterations, "cuda")) for n in (64, 256)]
            model = Path(tmp) / "gpu" / "long" / "model.pt"
            rows.append(("QGFS encoder, 2 x 64x64 cameras", 64, dapg_on_stackcube(64, args.dapg_iterations, "cuda", model)))
            lines += [
                f"- DAPG on StackCube, {args.dapg_iterations} PPO iterations of 50 steps per env: host CPU, 2 envs one by one, privileged state: {host:.0f} env steps/s"
            ]
            lines += [f"  - GPU simulation, {n} envs, {what}: {v:.0f} env steps/s ({v / host:.1f}x)" for what, n, v in rows]
        except Exception as err:  # ManiSkill missing or its GPU backend failing: say so, keep the rest
            lines += [f"- DAPG on ManiSkill3's GPU simulation failed: {type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"]
    out = Path(args.out) / "RESULTS-gpu.md"
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines), flush=True)
    # Hours per cell of the paper grid on this GPU (benches/RESULTS-paper-cells-gpu.md).
    cells = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benches" / "paper_cells.py"),
            "--device",
            "cuda",
            "--out",
            str(Path(args.out) / "RESULTS-paper-cells-gpu.md"),
        ]
    )
    return cells.returncode


if __name__ == "__main__":
    sys.exit(main())
