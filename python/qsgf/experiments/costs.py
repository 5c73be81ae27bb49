"""What each product of an experiment cost to make, kept in `<root>/costs.json` so that a
seed's ledger line can say what its whole cell cost from an empty folder, stage by stage.

An entry is written when a stage makes a product (the dataset, the maps, the pretrained model,
the probe), never when it finds one an earlier run made: a resumed grid keeps the figures of the
run that did the work. Each entry holds the stage's wall time for that product, how many jobs
ran side by side in that stage (they shared the cores) and the machine's cores; the RL seeds'
own times come with their records (qsgf.rl.runner). Products are named by their path under the
experiment's folder, so that a copied results folder keeps its costs.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from qsgf.atomic import atomic_path, read_json

COST_FILE = "costs.json"
# The stages of a cell in the order they run; a ledger line's wall_s holds those recorded, then rl_seed.
STAGES = ("views", "semantics", "rl_data", "pretrain", "probe")


def _read(root: Path) -> dict[str, dict]:
    path = root / COST_FILE
    if not path.exists():
        return {}
    costs = read_json(path, "the experiment's costs")
    if not isinstance(costs, dict):
        raise ValueError(f"{path} holds a JSON {type(costs).__name__}, not the experiment's costs: delete it")
    return costs


def record(root: Path, product: Path, stage: str, wall_s: float, side_by_side: int) -> None:
    """Records that `stage` made `product` (a path under `root`) in `wall_s` seconds, beside
    `side_by_side` - 1 other jobs. Called by the experiment's own process only."""
    costs = _read(root)
    costs[str(product.relative_to(root))] = {
        "stage": stage,
        "wall_s": round(wall_s, 1),
        "side_by_side": side_by_side,
        "cores": os.cpu_count(),
    }
    with atomic_path(root / COST_FILE) as tmp:
        Path(tmp).write_text(json.dumps(costs, indent=1, sort_keys=True))


def of(root: Path, products: dict[str, Path]) -> dict[str, float]:
    """The recorded wall time of each of `products` ({stage: path under `root`}), by stage, in
    STAGES order; a product made before costs were recorded, or by hand, has none."""
    costs = _read(root)
    found = {stage: costs.get(str(path.relative_to(root)), {}).get("wall_s") for stage, path in products.items()}
    return {stage: found[stage] for stage in STAGES if found.get(stage) is not None}
