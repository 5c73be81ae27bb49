"""The folder of a training run, as pretraining, DAPG and the offline loop keep it: the check
that a resumed run is the run its checkpoint was written by, the learning-curve CSV and the
TensorBoard writer, mirrored to Weights & Biases when asked (`QSGF_WANDB`)."""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path

from qsgf.atomic import atomic_path


def check_same_run(stored: dict, current: dict, path: str | os.PathLike, what: str, hint: str = "use another output folder") -> None:
    """A one-line error naming the settings in which `stored` (what wrote `path`) and
    `current` differ, if any."""
    differ = sorted(k for k in stored.keys() | current.keys() if stored.get(k) != current.get(k))
    if differ:
        raise ValueError(f"{path} was written with another {what} ({', '.join(differ)} differ); {hint}")


def write_curve(curve: list[dict], path: str | os.PathLike) -> Path:
    """The curve's rows (dicts with the same keys) as a CSV file, written atomically."""
    text = io.StringIO()
    # Scalars only: an evaluation's list of reset seeds stays in the run's JSON.
    w = csv.DictWriter(text, fieldnames=[k for k, v in curve[0].items() if not isinstance(v, (list, dict))], extrasaction="ignore")
    w.writeheader()
    w.writerows(curve)
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text.getvalue())
    return Path(path)


WANDB = "QSGF_WANDB"  # a W&B project: every run's TensorBoard events are mirrored to it (`pip install "qsgf[wandb]"`)


def tensorboard(out: str | os.PathLike, purge_step: int | None = None):
    """A TensorBoard writer for the run folder `out` (its tb/ subfolder); `purge_step` k hides
    the events an earlier, interrupted writer logged at steps >= k (a resumed run logs them again).

    With the environment variable QSGF_WANDB naming a project (`--wandb PROJECT` of the
    training commands sets it, for their worker processes too), everything the writer logs goes
    to Weights & Biases as well (W&B's own TensorBoard mirroring): one W&B run per run folder,
    named by it, resumed under the same id when the folder's run resumes, with the folder's
    config.json as its config; closing the writer finishes it. W&B's own settings apply
    (WANDB_MODE=offline keeps it on disk, under the run folder)."""
    from torch.utils.tensorboard import SummaryWriter

    project = os.environ.get(WANDB, "")
    if not project:
        return SummaryWriter(str(Path(out) / "tb"), purge_step=purge_step)
    wandb = import_wandb()
    out = Path(out)
    wandb.tensorboard.patch(root_logdir=str(out / "tb"))
    run = wandb.init(
        project=project, name=_run_name(out), id=_run_id(out), resume="allow", dir=str(out), config=_run_config(out), reinit=True
    )

    class MirroredWriter(SummaryWriter):
        def close(self) -> None:
            super().close()
            run.finish()
            wandb.tensorboard.unpatch()

    return MirroredWriter(str(out / "tb"), purge_step=purge_step)


def import_wandb():
    try:
        import wandb
    except ImportError:
        raise RuntimeError(f'{WANDB}: Weights & Biases is not installed; pip install "qsgf[wandb]" (or unset {WANDB})') from None
    return wandb


def _run_name(out: Path) -> str:
    """A seed folder is named with its run's folder (rl/seed_0 -> rl/seed_0), anything else by its own name."""
    return f"{out.parent.name}/{out.name}" if out.name.startswith("seed_") else out.name


def _run_id(out: Path) -> str:
    """The same id for the same folder, so that a resumed run continues its W&B run."""
    import hashlib

    return hashlib.sha256(str(out.resolve()).encode()).hexdigest()[:16]


def _run_config(out: Path) -> dict:
    """The run's config.json (a seed's is its run's), or nothing."""
    import json

    for folder in (out, out.parent):
        if (folder / "config.json").is_file():
            try:
                return json.loads((folder / "config.json").read_text())
            except (OSError, ValueError):
                return {}
    return {}
