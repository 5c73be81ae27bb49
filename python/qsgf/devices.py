"""Where a stage runs its torch work: the `device` key of the configs (`train.device` of
`qsgf pretrain`, `device` of `qsgf train-rl`) and the `--device` flag of the commands that
take flags (semantics, render, probe, eval).

A spec is one of
  "auto"     a CUDA GPU when torch sees one, else the CPU (the default everywhere);
  "cpu"      the CPU;
  "cuda"     torch's current CUDA GPU; refused when torch sees none;
  "cuda:N"   GPU number N; refused when torch sees no GPU N.
`resolve_device` turns a spec into a `torch.device`, or refuses it with a one-line ValueError
that names the key (or flag) it came from. Nothing else is accepted: "gpu", "cuda:x" and
"mps" are refused rather than guessed at.
"""

from __future__ import annotations

import re
from pathlib import Path

import torch

SPECS = ("auto", "cpu", "cuda", "cuda:N")
_CUDA = re.compile(r"cuda(?::(\d+))?")


def resolve_device(spec: str | torch.device = "auto", key: str = "device") -> torch.device:
    """The torch.device of `spec` ("auto", "cpu", "cuda" or "cuda:N"; a torch.device is
    checked the same way). "auto" is CUDA if `torch.cuda.is_available()`, else the CPU.
    Raises ValueError, one line starting with `key`, for a malformed spec, for CUDA when torch
    sees no GPU, and for a GPU number it does not have."""
    text = str(spec).strip() if isinstance(spec, (str, torch.device)) else None
    if text is None:
        raise ValueError(f"{key} must be a string, one of {', '.join(SPECS)}; got {type(spec).__name__}")
    if text == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if text == "cpu":
        return torch.device("cpu")
    match = _CUDA.fullmatch(text)
    if match is None:
        raise ValueError(f"{key} must be one of {', '.join(SPECS)} (N a GPU number), got {text!r}")
    if not torch.cuda.is_available():
        raise ValueError(f'{key}: {text!r} asks for a CUDA GPU, but torch sees none here; use "auto" or "cpu"')
    if match.group(1) is None:
        return torch.device("cuda")
    index, count = int(match.group(1)), torch.cuda.device_count()
    if index >= count:
        raise ValueError(f"{key}: {text!r} asks for GPU {index}, but torch sees {count} (cuda:0 to cuda:{count - 1})")
    return torch.device("cuda", index)


def module_device(module: torch.nn.Module, default: torch.device | None = None) -> torch.device:
    """The device of a module's first parameter or buffer (`default`, else the CPU, when it
    has none)."""
    for tensor in module.parameters():
        return tensor.device
    for tensor in module.buffers():
        return tensor.device
    return default if default is not None else torch.device("cpu")


def cpu_bf16_units(cpuinfo: str | None = None) -> list[str]:
    """The bfloat16 instruction sets this CPU names in /proc/cpuinfo (or in the text
    `cpuinfo`): "amx_bf16", "avx512_bf16". Without either, torch's CPU autocast to bfloat16
    runs converted float32 kernels and is slower than float32, not faster (a QGFS step about 5x
    slower on an AMD EPYC without them, benches/RESULTS-pretrain.md). Empty where
    /proc/cpuinfo cannot be read."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return []
    flags = next((line.split(":", 1)[-1].split() for line in cpuinfo.splitlines() if line.startswith("flags")), [])
    return [f for f in ("amx_bf16", "avx512_bf16") if f in flags]
