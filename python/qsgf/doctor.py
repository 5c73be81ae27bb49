"""`qsgf doctor`: checks what qsgf needs on this machine and prints, for each missing piece,
the command that installs it."""

from __future__ import annotations

import os
import platform
from typing import Callable

Check = tuple[str, Callable[[], str], str]  # (name, probe returning a detail, how to fix)


def _rasterizer() -> str:
    import qsgf

    return f"qsgf {qsgf.__version__}, {qsgf.get_num_threads()} threads"


def _torch() -> str:
    import torch

    return f"torch {torch.__version__}, {torch.get_num_threads()} intra-op threads, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}"


def _mujoco() -> str:
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco

    from qsgf.envs.robosuite_adapter import MUJOCO_RANGE

    version = tuple(int(x) for x in mujoco.__version__.split(".")[:2])
    if not (MUJOCO_RANGE[0] <= version < MUJOCO_RANGE[1]):
        raise RuntimeError(f"mujoco {mujoco.__version__} breaks robosuite 1.5.2 (needs >=3.3,<3.10)")
    model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><light pos='0 0 2'/><geom type='sphere' size='.1'/></worldbody></mujoco>")
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with mujoco.Renderer(model, 16, 16) as renderer:
        renderer.update_scene(data)
        image = renderer.render()
    import robosuite

    return f"mujoco {mujoco.__version__} renders with MUJOCO_GL={os.environ['MUJOCO_GL']} ({image.shape[1]}x{image.shape[0]}); robosuite {robosuite.__version__}"


def _sapien() -> str:
    import mani_skill
    import sapien

    from qsgf.envs.maniskill_adapter import LAVAPIPE_ICD  # sets VK_ICD_FILENAMES when lavapipe is there

    sapien.render.RenderSystem(sapien.Device("cpu"))
    icd = os.environ.get("VK_ICD_FILENAMES") or os.environ.get("VK_DRIVER_FILES") or "the system default"
    return f"mani_skill {mani_skill.__version__}, sapien {sapien.__version__} renders through {icd}" + (
        "" if LAVAPIPE_ICD.exists() else " (no lavapipe found)"
    )


def _h5py() -> str:
    import h5py

    return f"h5py {h5py.__version__}"


CHECKS: list[Check] = [
    ("rasterizer", _rasterizer, "pip install . (builds the Rust extension; needs cargo)"),
    ("torch", _torch, "pip install torch"),
    ("datasets", _h5py, "pip install h5py"),
    ("robosuite / MuJoCo", _mujoco, "pip install '.[robosuite]' and apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1"),
    ("ManiSkill3 / SAPIEN", _sapien, "pip install '.[maniskill]' and sudo bash scripts/install-vulkan.sh (Mesa 25 lavapipe)"),
]


def run() -> int:
    print(f"qsgf doctor on {platform.platform()}, Python {platform.python_version()}")
    failures = 0
    for name, probe, fix in CHECKS:
        try:
            print(f"  ok    {name}: {probe()}")
        except Exception as err:  # every failure is reported, none stops the others
            failures += 1
            print(f"  FAIL  {name}: {type(err).__name__}: {err}\n        fix: {fix}")
    print("all checks passed" if not failures else f"{failures} check(s) failed")
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(run())
