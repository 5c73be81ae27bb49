"""The folder of a training run, as pretraining, DAPG and the offline loop keep it: the check
that a resumed run is the run its checkpoint was written by, the learning-curve CSV and the
TensorBoard writer."""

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


def tensorboard(out: str | os.PathLike, purge_step: int | None = None):
    """A TensorBoard writer for the run folder `out` (its tb/ subfolder); `purge_step` k hides
    the events an earlier, interrupted writer logged at steps >= k (a resumed run logs them again)."""
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(Path(out) / "tb"), purge_step=purge_step)
