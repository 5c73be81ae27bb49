"""`qsgf experiment CONFIG`: collect -> semantics -> pretrain -> RL -> eval over a grid of tasks x
methods x seeds (and the paper's two ablations; qsgf.experiments.grid), written to
`results/<name>/` as the paper's tables (qsgf.experiments.tables) with learning-curve PNGs, and
each finished seed to the results ledger (qsgf.experiments.ledger).

Stages (qsgf.experiments.stages) run in dependency order and every product is kept, so
rerunning the command resumes. A cell (task, method, algorithm, semantic mode, input views)
that fails is recorded with its error in the table and the others go on. The independent jobs
of each stage run in `workers` processes here (one torch thread each when there are fewer
cores than workers would want), or as Ray tasks with `--ray` (a local Ray, or a cluster's
address).
"""

from __future__ import annotations

import json
import os
import shutil
import traceback
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable

from qsgf.atomic import atomic_path, check_no_links
from qsgf.envs.registry import simulator
from qsgf.experiments import costs, ledger
from qsgf.experiments.grid import Cell, ExperimentConfig, Paths, algorithms_for, cells, task_name, validate
from qsgf.experiments.stages import (
    check_kept_data,
    probed,
    stage_data,
    stage_pretrain,
    stage_probe,
    stage_rl,
    stage_rl_data,
    stage_semantics,
)
from qsgf.experiments.tables import SELECTED_KEYS, write_tables
from qsgf.rl.encoders import LOWDIM  # the privileged-state method: no pretraining


def collection_workers(cfg: ExperimentConfig, use_ray: bool = False) -> tuple[int, int]:
    """(processes per dataset, datasets side by side) of the collection stages: scripted
    datasets one after another, each collected by all the workers (qsgf.data.collect's
    workers); ManiSkill's demonstration replays, which collect in one process, side by side,
    as Ray's tasks are."""
    scripted = all(simulator(c.task).demonstrator == "scripted" for c in cells(cfg))
    return (cfg.workers, 1) if scripted and not use_ray else (1, cfg.workers)


def seed_workers(cfg: ExperimentConfig, cells_left: int, use_ray: bool = False) -> int:
    """Seeds each RL cell trains side by side (qsgf.rl.runner's workers): the workers' share
    where fewer cells are left to train than there are workers (a part of a grid, or its last
    cells), one otherwise and under Ray."""
    return 1 if use_ray else max(1, cfg.workers // max(1, cells_left))


def _guarded(fn: Callable, *args) -> dict:
    import time

    started = time.perf_counter()
    try:
        return {"ok": True, "value": fn(*args), "wall_s": time.perf_counter() - started}
    except Exception as err:  # noqa: BLE001 - a failed job is reported, the others go on
        return {"ok": False, "error": f"{type(err).__name__}: {err}", "trace": traceback.format_exc(limit=5)}


def _worker_init(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)


def _map(jobs: list[tuple[Callable, tuple]], use_ray: bool, workers: int = 1) -> list[dict]:
    if not use_ray and (workers <= 1 or len(jobs) <= 1):
        return [_guarded(fn, *args) for fn, args in jobs]
    if not use_ray:
        import os

        from qsgf.processes import process_pool, results

        n = min(workers, len(jobs))
        threads = max(1, (os.cpu_count() or 1) // n)
        # spawned: simulators and renderers do not survive a fork of a process that used them
        with process_pool(n, _worker_init, (threads,)) as pool:
            return results([pool.submit(_guarded, fn, *args) for fn, args in jobs])
    import ray

    remote = ray.remote(_guarded)
    return ray.get([remote.remote(fn, *args) for fn, args in jobs])


def check_experiment_config(path: Path) -> None:
    """Refuses, in one line naming `out`, a results folder whose config.json is not a qsgf
    experiment's (a pretraining or train-rl run's, the user's): the experiment would replace it
    and write its products among that run's files."""
    from qsgf.atomic import read_json

    if not path.exists():
        return
    found = read_json(path, "out")
    if not {"name", "tasks", "methods"} <= found.keys():
        kind = (
            "a pretraining run's config"
            if {"data", "model", "train"} <= found.keys()
            else "a train-rl run's config"
            if {"dataset", "encoder"} <= found.keys()
            else "a JSON file of another kind"
        )
        raise FileExistsError(f"out: {path} is {kind}, not a qsgf experiment's; give another out or name")


def run_experiment(
    cfg: ExperimentConfig,
    use_ray: bool = False,
    ray_address: str | None = None,
    log: Callable[[str], None] = print,
    source: dict | None = None,
) -> dict:
    """Every stage of the grid (module docstring); `source` ({"config": file, "overrides": [...]})
    is what the ledger's lines name as the experiment they came from."""
    if use_ray:
        import ray

        ray.init(address=ray_address, ignore_reinit_error=True, log_to_driver=False)
    import time

    validate(cfg)
    t0 = time.perf_counter()
    paths = Paths(cfg)
    check_no_links(paths.root, "out")
    found = [n for n in ("results.md", "cells.json", "probes.json", "curves") if (paths.root / n).exists()]
    if found and not (paths.root / "config.json").exists():
        raise FileExistsError(f"out: {paths.root} holds {found} but no qsgf experiment (no config.json); give another out or name")
    check_experiment_config(paths.root / "config.json")
    grid = cells(cfg)
    tasks = list(dict.fromkeys(c.task for c in grid if c.method != LOWDIM))
    rl_data = list(dict.fromkeys((c.task, c.inputs) for c in grid))
    check_kept_data(cfg, [(t, None) for t in tasks] + rl_data)
    paths.root.mkdir(parents=True, exist_ok=True)
    with atomic_path(paths.root / "config.json") as tmp:
        Path(tmp).write_text(json.dumps(asdict(cfg), indent=2))
    failed: dict[str, str] = {}  # what failed, by stage product, to blame the cells that needed it

    def run_stage(
        title: str,
        jobs: dict[Any, tuple[Callable, tuple]],
        needs: Callable[[Any], list[Any]] = lambda k: [],
        workers: int = cfg.workers,
        makes: tuple[str, Callable[[Any], Path]] | None = None,
    ) -> dict[Any, Any]:
        """Runs the jobs whose inputs did not fail, `workers` side by side; returns the values
        of those that succeeded and records every failure (its own error, or the error of what
        it needed). `makes` (a cost stage, the product of a job's key) records the wall time of
        each product a job made (qsgf.experiments.costs)."""
        todo = {k: j for k, j in jobs.items() if not any(n in failed for n in needs(k))}
        absent = {k for k in todo if makes and not makes[1](k).exists()}
        for k in jobs:
            if k not in todo:
                failed[k] = next(failed[n] for n in needs(k) if n in failed)
        log(f"qsgf experiment {cfg.name}: {title} ({len(todo)} job(s); progress lines every 30 s)")
        started = time.perf_counter()
        values = {}
        for k, r in zip(todo, _map(list(todo.values()), use_ray, workers)):
            if r["ok"]:
                values[k] = r["value"]
                if k in absent and makes[1](k).exists():
                    costs.record(paths.root, makes[1](k), makes[0], r["wall_s"], min(workers, len(todo)))
            else:
                failed[k] = r["error"]
                log(f"  failed: {k}: {r['error']}")
        log(f"  {title}: {time.perf_counter() - started:.0f} s, {time.perf_counter() - t0:.0f} s since the start")
        return values

    modes = list(dict.fromkeys((c.task, c.mode) for c in grid if c.method != LOWDIM))
    pre = list(dict.fromkeys((c.task, c.method, c.mode, c.inputs) for c in grid if c.method != LOWDIM))
    by_dataset, side_by_side = collection_workers(cfg, use_ray)

    def encoder_cell(key: tuple) -> Cell:
        """The cell of a pretrain or probe job's key (stage, task, method, mode, inputs)."""
        return Cell(key[1], key[2], "", key[3], key[4], cfg.semantics.tag)

    run_stage(
        "collect pretraining views",
        {("data", t): (stage_data, (cfg, t, by_dataset)) for t in tasks},
        workers=side_by_side,
        makes=("views", lambda k: paths.pretrain_data(k[1])),
    )
    run_stage(
        "semantics",
        {("sem", t, m): (stage_semantics, (cfg, t, m)) for t, m in modes},
        lambda k: [("data", k[1])],
        makes=("semantics", lambda k: paths.semantics(k[1], k[2])),
    )
    # The RL data before the pretraining: its episodes are the probe's, logged during pretraining.
    run_stage(
        "collect RL data",
        {("rldata", t, i): (stage_rl_data, (cfg, t, i, by_dataset)) for t, i in rl_data},
        workers=side_by_side,
        makes=("rl_data", lambda k: paths.rl_data(k[1], k[2])),
    )
    run_stage(
        "pretrain",
        {("pre", *p): (stage_pretrain, (cfg, encoder_cell(("pre", *p)))) for p in pre},
        lambda k: [("sem", k[1], k[3])],
        makes=("pretrain", lambda k: paths.pretrain_run(encoder_cell(k)) / "model.pt"),
    )
    probes = run_stage(
        "linear probe",
        {("probe", *p): (stage_probe, (cfg, encoder_cell(("probe", *p)))) for p in pre if probed(cfg, p[0], p[1])},
        lambda k: [("pre", *k[1:]), ("rldata", k[1], k[4])],
        makes=("probe", lambda k: paths.probe_result(encoder_cell(k))),
    )
    left = [c for c in grid if not (paths.rl_run(c) / "results.json").exists()]
    seeds_side_by_side = seed_workers(cfg, len(left), use_ray)
    outcomes = run_stage(
        "RL and evaluation",
        {("rl", c): (stage_rl, (cfg, c, seeds_side_by_side, source)) for c in grid},
        lambda k: [
            *([("pre", k[1].task, k[1].method, k[1].mode, k[1].inputs)] if k[1].method != LOWDIM else []),
            ("rldata", k[1].task, k[1].inputs),
        ],
    )
    results: dict[str, dict] = {}
    curves = paths.root / "curves"
    curves.mkdir(exist_ok=True)
    for c in grid:
        r = outcomes.get(("rl", c))
        if r is not None:
            results[c.key] = {
                "cell": asdict(c),
                "ok": True,
                "task": c.task,
                "method": c.method,
                "algorithm": c.algorithm,
                **{x: r[x] for x in ("mean", "std", "success_rates", "episodes", "horizon", "curve_png")},
                **{x: r[x] for x in ("best_mean", "best_std", "best_success_rates", *SELECTED_KEYS) if x in r},
            }
            with atomic_path(curves / f"{c.key}.png", suffix=".png") as tmp:
                shutil.copyfile(r["curve_png"], tmp)
        else:
            results[c.key] = {"cell": asdict(c), "ok": False, "error": failed[("rl", c)]}
    # A run of part of the grid (--set tasks=[...]) merges into what earlier runs wrote.
    merged = {**_read_json(paths.root / "cells.json", {}), **results}
    with atomic_path(paths.root / "cells.json") as tmp:
        Path(tmp).write_text(json.dumps(merged, indent=2))
    probe_rows = {(p["task"], p["method"], p["mode"], p["inputs"]): p for p in _read_json(paths.root / "probes.json", [])}
    probe_rows.update({(k[1], k[2], k[3], k[4]): v for k, v in probes.items()})
    with atomic_path(paths.root / "probes.json") as tmp:
        Path(tmp).write_text(
            json.dumps([{**v, "task": t, "method": m, "mode": mode, "inputs": i} for (t, m, mode, i), v in probe_rows.items()], indent=2)
        )
    tables = write_tables(_widened(cfg, merged), merged, paths.root, wall_s=time.perf_counter() - t0, probes=probe_rows)
    return {"root": str(paths.root), "tables": tables, "cells": results}


def _read_json(path: Path, empty):
    return json.loads(path.read_text()) if path.exists() else empty


def _widened(cfg: ExperimentConfig, results: dict[str, dict]) -> ExperimentConfig:
    """`cfg` with the tasks, methods and algorithms of every cell in `results` (earlier runs of
    other parts of the grid among them), so that the tables lay out all of them."""
    from dataclasses import replace

    tasks = tuple(dict.fromkeys([*cfg.tasks, *(r["cell"]["task"] for r in results.values())]))
    methods = tuple(dict.fromkeys([*cfg.methods, *(r["cell"]["method"] for r in results.values())]))
    algorithms = {
        task_name(t): list(
            dict.fromkeys([*algorithms_for(cfg, t), *(r["cell"]["algorithm"] for r in results.values() if r["cell"]["task"] == t)])
        )
        for t in tasks
    }
    return replace(cfg, tasks=tasks, methods=methods, algorithms=algorithms)


def reproduce(number: int, path: str | os.PathLike = ledger.LEDGER, out: str | os.PathLike = "results/reproduce", log=print) -> dict:
    """Runs ledger line `number` (1-based) again from nothing: its experiment config with its
    overrides, narrowed to its task, method, algorithm, cell and seed, into `out` (a folder of
    its own: every product is made anew there), and returns the recorded and the new line's
    success rate and reset seeds, and whether they agree."""
    from qsgf import config as config_io

    lines = ledger.read(path)
    if not 1 <= number <= len(lines):
        raise ValueError(f"LINE: {path} has lines 1..{len(lines)}, got {number}")
    line = lines[number - 1]
    variant = line["variant"]
    if "config" not in variant or "cell" not in variant:
        raise ValueError(f"LINE: line {number} of {path} names no experiment config and cell to run again")
    mode, inputs = variant.get("mode"), variant.get("inputs")
    if mode is None:  # a line written before the cell's fields were: read them from its key
        named = variant["cell"].split("__")[-2]  # "<mode>[-<semantics>]", before "in<inputs>"
        mode, inputs = named.split("-")[0].replace("_", "+"), int(variant["cell"].rsplit("__in", 1)[1])
    root = Path(out).resolve()
    if root.exists() and any(root.iterdir()):
        raise ValueError(f"--out: {root} is not empty; a reproduction runs from nothing: give a new folder")
    narrowed = {
        "out": str(root),
        "ledger": "",
        "tasks": [line["task"]],
        "methods": [line["method"]],
        "algorithms": {task_name(line["task"]): [line["algorithm"]]},
        "seeds": [line["seed"]],
        "semantic_modes": [mode],
        "input_views": [inputs],
    }
    overrides = {**config_io.parse_overrides(variant.get("overrides", [])), **narrowed}
    cfg = config_io.load(ExperimentConfig, variant["config"], overrides)
    result = run_experiment(cfg, log=log)
    cell = next(iter(result["cells"].values()))
    if not cell["ok"]:
        raise RuntimeError(f"the reproduction of line {number} failed: {cell['error']}")
    final = json.loads((Path(cell["curve_png"]).parent / f"seed_{line['seed']}" / "final.json").read_text())["final"]
    return {
        "line": number,
        "recorded": line["success_rate"],
        "reproduced": final["success_rate"],
        "same_reset_seeds": final["reset_seeds"] == line["reset_seeds"],
        "agrees": final["success_rate"] == line["success_rate"] and final["reset_seeds"] == line["reset_seeds"],
        "root": result["root"],
    }
