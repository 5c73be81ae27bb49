"""The stages of `qsgf experiment`, one job each: collect the pretraining views, the HSE maps,
the RL data, pretrain an encoder, probe it, train and evaluate a cell's seeds. Every product
is kept and reused only when it is what this grid would make (by content and settings,
qsgf.provenance), so rerunning a grid resumes it."""

from __future__ import annotations

import json
from pathlib import Path

from qsgf.config import merge_overrides
from qsgf.envs.registry import simulator
from qsgf.experiments.grid import Cell, ExperimentConfig, Paths, collect_for, slug, task_name
from qsgf.rl.encoders import LOWDIM  # the privileged-state method: no pretraining


def _collect_config(cfg: ExperimentConfig, task: str, out: Path, **options):
    """The CollectConfig of `qsgf collect` of `task` into `out` at the grid's image size with the
    task's demonstrator; `options` are the fields that differ between the pretraining and the RL data."""
    from qsgf.data.collect import CollectConfig

    c = cfg.collect
    sim = simulator(task)
    detail = c.mesh_detail if options.get("views", 1) and sim.mesh_detail else 1.0  # nothing rendered: no detail
    return CollectConfig(env=task, out=out, width=c.size, height=c.size, policy=sim.demonstrator, mesh_detail=detail, **options)


def _collect_once(config) -> None:
    """`qsgf collect` of `config`, unless its dataset is there already (collected as asked: `_check_collected`)."""
    from qsgf.data.collect import collect

    if config.out.exists():
        _check_collected(config)
    else:
        collect(config, progress=slug(config.env))


def check_kept_data(cfg: ExperimentConfig, datasets: list[tuple[str, int | None]]) -> None:
    """Refuses, in one line naming the file, a kept dataset of the grid (`datasets`: (task,
    None) for the pretraining views, (task, inputs) for the RL data) that was collected otherwise
    than `cfg` asks: the experiment's up-front check, before anything is written."""
    for task, inputs in datasets:
        config = pretrain_collect_config(cfg, task) if inputs is None else rl_collect_config(cfg, task, inputs)
        if config.out.exists():
            _check_collected(config)


def _check_collected(config) -> None:
    """Refuses a dataset the grid would reuse that was collected otherwise than `config` asks
    (its file name says the task, cameras and size, not the episodes, their length, the seed or
    the noise), in one line naming what differs."""
    from qsgf.data.dataset import MultiViewDataset

    with MultiViewDataset(config.out) as ds:
        meta, episodes = ds.attrs, len(ds)
    wanted = {
        "episodes": config.episodes * (1 + config.demo_replays),
        "steps": config.steps,
        "seed": config.seed,
        "action_noise": config.action_noise,
        "recoveries": config.recoveries,
        "demo_replays": config.demo_replays,
        "successes_only": config.successes_only,
        "mesh_detail": config.mesh_detail,
    }
    stored = {
        **{k: meta.get(k, 0) for k in wanted},
        "episodes": episodes,
        "successes_only": meta.get("successes_only", True),
        "mesh_detail": meta.get("mesh_detail", 1.0),
    }
    differ = [k for k in wanted if stored[k] != wanted[k]]
    if differ:
        raise ValueError(
            f"{config.out} was collected with {', '.join(f'{k} {stored[k]}' for k in differ)}; this grid asks for "
            f"{', '.join(f'{k} {wanted[k]}' for k in differ)}: give the experiment another name, or delete the file"
        )


def pretrain_collect_config(cfg: ExperimentConfig, task: str, workers: int = 1):
    """The collection of a task's pretraining views (the full ring), by `workers` processes."""
    c = collect_for(cfg, task)
    return _collect_config(
        cfg,
        task,
        Paths(cfg).pretrain_data(task),
        workers=workers,
        episodes=c.pretrain_episodes,
        steps=c.pretrain_steps,
        views=c.views,
        wrist=c.wrist,
        seed=0,
        successes_only=c.pretrain_successes_only or simulator(task).demonstrator != "scripted",  # only scripted attempts can fail
    )


def stage_data(cfg: ExperimentConfig, task: str, workers: int = 1) -> None:
    """Pretraining views (the full ring) of one task, collected by `workers` processes; its RL
    data comes with stage_rl_data."""
    _collect_once(pretrain_collect_config(cfg, task, workers))


def stage_semantics(cfg: ExperimentConfig, task: str, mode: str) -> None:
    from qsgf.semantics.autoencoder import TrainConfig
    from qsgf.semantics.maps import compute_maps

    paths = Paths(cfg)
    compute_maps(
        paths.pretrain_data(task),
        embedder=cfg.semantics.embedder,
        mode=mode,
        out=paths.semantics(task, mode),
        masks=cfg.semantics.masks,
        models=cfg.semantics.options(),
        train=TrainConfig(epochs=cfg.semantics.epochs),
        progress=f"{slug(task)} {mode}",
    )


def stage_pretrain(cfg: ExperimentConfig, cell: Cell) -> Path:
    from qsgf import config as config_io
    from qsgf.pretraining import PretrainConfig
    from qsgf.pretraining.checkpoint import check_model_made_by
    from qsgf.pretraining.train import pretrain

    paths = Paths(cfg)
    run = paths.pretrain_run(cell)
    overrides = {
        **merge_overrides(cfg.pretrain, cfg.pretrain_per_task.get(task_name(cell.task), {})),
        "method": cell.method,
        "data.dataset": str(paths.pretrain_data(cell.task)),
        "data.semantics": str(paths.semantics(cell.task, cell.mode)),
        "data.inputs": cell.inputs,
        **({"data.wrist": True} if cfg.collect.wrist else {}),
        "train.out": str(run),
    }
    probe_data = paths.rl_data(cell.task, cell.inputs)
    # The probe's curve over training, where the probe stage can run (it needs >= 3 episodes);
    # where it cannot, the pretraining runs without it and the probe stage reports why.
    if probed(cfg, cell.task, cell.method) and probe_data.exists() and collect_for(cfg, cell.task).rl_episodes >= 3:
        overrides["train.probe_dataset"] = str(probe_data)
    config = config_io.load(PretrainConfig, cfg.pretrain_config, overrides)
    if (run / "model.pt").exists():  # kept from an earlier run: only if this grid would make it
        check_model_made_by(run / "model.pt", config, "give the experiment another name, or delete the run folder")
        return run / "model.pt"
    pretrain(config, progress=run.name)
    return run / "model.pt"


def rl_collect_config(cfg: ExperimentConfig, task: str, inputs: int, workers: int = 1):
    """The collection of a task's offline / demonstration data seen by the encoder's input
    cameras (ring positions of the first group, 0..inputs-1, and the gripper's camera, position
    `views`, with collect.wrist), by `workers` processes."""
    paths, c = Paths(cfg), collect_for(cfg, task)
    inputs_seen = tuple(range(inputs)) + ((c.views,) if c.wrist else ())
    cameras = {"views": c.views, "ring_subset": inputs_seen} if paths.rl_cameras else {"views": 0}
    demonstrator = simulator(task).demonstrator
    options = {"demo_replays": c.demo_replays} if demonstrator == "demo" else {}
    noise = c.noise if demonstrator == "scripted" or c.demo_replays else 0.0
    if paths.recovering(task):
        options["recoveries"] = c.recoveries
    return _collect_config(
        cfg,
        task,
        paths.rl_data(task, inputs),
        episodes=c.rl_episodes,
        steps=c.rl_steps,
        seed=1,
        action_noise=noise,
        workers=workers,
        **cameras,
        **options,
    )


def stage_rl_data(cfg: ExperimentConfig, task: str, inputs: int, workers: int = 1) -> None:
    """Offline / demonstration data of one task seen by `inputs` cameras (`rl_collect_config`)."""
    _collect_once(rl_collect_config(cfg, task, inputs, workers))


def probed(cfg: ExperimentConfig, task: str, method: str) -> bool:
    """Whether a pretrained encoder is probed: every one with a z of its own (not GSRL's), on
    robosuite tasks (whose data stores the object pose with its layout) seen by cameras."""
    return method not in ("gsrl", LOWDIM) and simulator(task).robomimic and Paths(cfg).rl_cameras


def stage_probe(cfg: ExperimentConfig, cell: Cell) -> dict:
    """The linear probe (qsgf.probe) of a pretrained encoder on its task's RL data, whose
    episodes it has never seen; kept beside the run as probe-<data>.json."""
    from qsgf.probe import probe, write_result

    paths = Paths(cfg)
    out = paths.probe_result(cell)
    if out.exists():
        return json.loads(out.read_text())
    result = probe(paths.pretrain_run(cell) / "model.pt", paths.rl_data(cell.task, cell.inputs))
    write_result(result, out)
    return result


def stage_rl(cfg: ExperimentConfig, cell: Cell, seed_workers: int = 1, source: dict | None = None) -> dict:
    """The cell's seeds, `seed_workers` of them side by side (qsgf.rl.runner's workers); each
    finished seed's line goes to the ledger when `cfg.ledger` names one, with the experiment,
    the cell and `source` (the experiment's config file and overrides) as its variant, and the
    recorded cost of each product the cell stands on (qsgf.experiments.costs)."""
    import functools

    from qsgf import config as config_io
    from qsgf.experiments import costs
    from qsgf.experiments.ledger import record_seed
    from qsgf.rl.config import RLConfig
    from qsgf.rl.runner import train_rl

    paths = Paths(cfg)
    # The privileged state reads no checkpoint: the base RL config's is cleared.
    model = "" if cell.method == LOWDIM else str(paths.pretrain_run(cell) / "model.pt")
    encoder = {"encoder.method": LOWDIM, "encoder.checkpoint": model} if cell.method == LOWDIM else {"encoder.checkpoint": model}
    overrides = {
        **merge_overrides(cfg.rl, cfg.rl_per_task.get(task_name(cell.task), {})),
        "algorithm": cell.algorithm,
        "out": str(paths.rl_run(cell)),
        "dataset": str(paths.rl_data(cell.task, cell.inputs)),
        "seeds": list(cfg.seeds),
        "workers": seed_workers,
        **encoder,
        "env.id": cell.task,
        "env.size": cfg.collect.size,
        **({"env.control_mode": control} if (control := simulator(cell.task).control_mode) else {}),
    }
    variant = {"experiment": cfg.name, "cell": cell.key, "mode": cell.mode, "inputs": cell.inputs, **(source or {})}
    stage_costs = costs.of(paths.root, paths.chain(cell))
    on_finished = functools.partial(record_seed, cfg.ledger, variant, stage_costs) if cfg.ledger else None
    return train_rl(config_io.load(RLConfig, cfg.rl_config, overrides), progress=cell.key, on_finished=on_finished)
