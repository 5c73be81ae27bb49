"""The short check to run when a CUDA machine is lent (about 10 minutes): the device-marked
tests, 50 QGFS pretraining steps at the paper's config on the GPU beside the same steps on the
host's CPU, one scene rendered by gsplat (if it imports and compiles) and by the Rust
rasterizer through the CPU fallback, compared pixel by pixel and gradient by gradient.
Writes RESULTS-gpu.md into --out (default benches/).

    python benches/gpu_check.py [--out DIR] [--steps 50] [--cpu-steps 10]

On a machine without CUDA it says so and exits 1 before doing anything else. Not covered:
DAPG on ManiSkill3's GPU simulation, which the ManiSkill adapter does not support yet (CPU
physics, one env per process).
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


def device_tests() -> tuple[int, str]:
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "tests/test_devices.py", "-p", "no:cacheprovider"], cwd=ROOT, capture_output=True, text=True
    )
    return proc.returncode, (proc.stdout.strip().splitlines() or ["(no output)"])[-1]


def pretraining_steps(dataset: Path, device: str, steps: int, out: Path) -> float:
    """Seconds per step of QGFS pretraining at configs/pretrain-paper.toml on `device`: the
    difference between a run of 1 + `steps` steps and a run of 1, both after a warm-up run
    that builds the kernels and caches, divided by `steps`. What every run does once (loading
    the data, the final picture, evaluation and checkpoint) cancels out."""
    from qsgf import config as config_io
    from qsgf.pretraining import PretrainConfig
    from qsgf.pretraining.train import pretrain

    def seconds(n: int, name: str) -> float:
        overrides = {
            "data.dataset": str(dataset),
            "data.inputs": 2,
            "data.holdout_episodes": 1,
            "train.out": str(out / name),
            "train.device": device,
            "train.max_steps": n,
            "train.batch_size": 2,
            "train.log_every": 1,
            "train.image_every": 10**6,
            "train.eval_every": 10**6,
            "train.checkpoint_every": 10**6,
        }
        return pretrain(config_io.load(PretrainConfig, ROOT / "configs" / "pretrain-paper.toml", overrides), progress=False)["seconds"]

    seconds(1, "warm-up")
    return (seconds(1 + steps, "long") - seconds(1, "short")) / max(1, steps)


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
        gpu = pretraining_steps(dataset, "cuda", args.steps, Path(tmp) / "gpu")
        cpu = pretraining_steps(dataset, "cpu", args.cpu_steps, Path(tmp) / "cpu")
    lines += [
        f"- QGFS pretraining step, configs/pretrain-paper.toml at 128x128, batch 2: GPU {gpu * 1e3:.0f} ms ({args.steps} steps), "
        f"host CPU {cpu * 1e3:.0f} ms ({args.cpu_steps} steps): {cpu / gpu:.1f}x",
    ]
    r = compare_renders()
    lines += [
        "- 20k Gaussians at 256x256, C = 6, CUDA path: " + ", ".join(f"{k} {v if isinstance(v, str) else f'{v:.3g}'}" for k, v in r.items())
    ]
    lines += ["- Not run: DAPG on ManiSkill3's GPU simulation (the adapter simulates on the CPU, one env per process)."]
    out = Path(args.out) / "RESULTS-gpu.md"
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
