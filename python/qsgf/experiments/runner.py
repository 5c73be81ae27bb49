"""`qsgf experiment CONFIG`: collect -> semantics -> pretrain -> RL -> eval over a grid of tasks x
methods x seeds (and the paper's two ablations), written to `results/<name>/` as the paper's
tables (Markdown and CSV, mean +- std success rates) with learning-curve PNGs.

Stages run in dependency order and every product is kept: a dataset, a semantics file, a
pretrained model, a seed's RL run that exists is reused, so rerunning the command resumes.
A cell (task, method, algorithm, semantic mode, input views) that fails is recorded with its
error in the table and the others go on. The independent jobs of each stage run in `workers`
processes here (one torch thread each when there are fewer cores than workers would want), or
as Ray tasks with `--ray` (a local Ray, or a cluster's address).

The method `lowdim` is the privileged low-dimensional state (qsgf.rl.encoders.LowDimEncoder):
it needs no pretraining and learns from the same RL data as the image methods; when it is the
only method, the RL data is collected without cameras.
"""

from __future__ import annotations

import csv
import json
import shutil
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Any, Callable

from qsgf.atomic import atomic_path
from qsgf.config import NonEmpty, Range, merge_overrides
from qsgf.config import from_dict as config_from_dict
from qsgf.envs.registry import SIMULATORS, check_task, simulator
from qsgf.rl.encoders import LOWDIM  # the privileged-state method: no pretraining

PAPER_TASKS_ALGORITHMS = {
    "Lift": ["bcq", "iql"],
    "PickPlaceCan": ["bcq", "iql"],
    "Can": ["bcq", "iql"],
    "NutAssemblySquare": ["bcq", "iql"],
    "Square": ["bcq", "iql"],
    "TwoArmTransport": ["iris"],
    "Transport": ["iris"],
}


@dataclass
class CollectSection:
    views: Annotated[int, Range(ge=1)] = 12  # pretraining ring
    size: Annotated[int, Range(ge=8, le=1024)] = 64
    pretrain_episodes: Annotated[int, Range(ge=1)] = 6
    pretrain_steps: Annotated[int, Range(ge=1)] = 48
    rl_episodes: Annotated[int, Range(ge=1)] = 30
    rl_steps: Annotated[int, Range(ge=1)] = 60
    noise: Annotated[float, Range(ge=0)] = 0.1  # std on the demonstrators' translation commands (qsgf.data.collect)
    demo_replays: Annotated[int, Range(ge=0)] = 6  # ManiSkill: noisy replays after each motion-planning demonstration
    recoveries: Annotated[float, Range(ge=0, le=1)] = 0.0  # robosuite Lift: RL episodes whose first grasp misses and recovers
    # robosuite: False keeps every pretraining episode as it ran for pretrain_steps, success or not
    # (qsgf.data.collect), so that short episodes can show many placements; the RL data is always successes.
    pretrain_successes_only: bool = True
    # robosuite: the share of faces the robot's visual meshes keep in every image of the grid
    # (qsgf.envs.mesh_detail: 0.1 renders 3-4x faster at ~1.5/255 rgb error); 1: every face.
    mesh_detail: Annotated[float, Range(gt=0, le=1)] = 1.0


# The [collect] fields a task may set for itself (`[collect_per_task.Can]`): how much data is
# made and how; the cameras (views, size) are the grid's, shared by every task's encoders.
PER_TASK_COLLECT = (
    "pretrain_episodes",
    "pretrain_steps",
    "pretrain_successes_only",
    "rl_episodes",
    "rl_steps",
    "noise",
    "demo_replays",
    "recoveries",
)


@dataclass
class SemanticsSection:
    """HSE for the grid's pretraining data (`qsgf semantics`): the mask source (sim: the
    simulator's segmentation; sam: Segment Anything, the paper's) and the embedder (text: the
    simulator's names; image: EfficientNet-Lite0; clip: the paper's), with the checkpoint files
    SAM and CLIP need (nothing is downloaded), and the autoencoder's epochs."""

    masks: str = "sim"
    embedder: str = "text"
    epochs: Annotated[int, Range(ge=1)] = 200
    clip_checkpoint: str = ""
    clip_model: str = "ViT-B-32"
    sam_checkpoint: str = ""
    sam_model: str = "vit_b"
    sam_points_per_side: Annotated[int, Range(ge=1)] = 32

    @property
    def tag(self) -> str:
        """What the cell names of learned methods say about their semantics, e.g. "sim-text"."""
        return f"{self.masks}-{self.embedder}"

    def options(self):
        from qsgf.semantics.checkpoints import ModelOptions

        return ModelOptions(
            clip_checkpoint=self.clip_checkpoint or None,
            clip_model=self.clip_model,
            sam_checkpoint=self.sam_checkpoint or None,
            sam_model=self.sam_model,
            sam_points_per_side=self.sam_points_per_side,
        )


@dataclass
class ExperimentConfig:
    name: str = "quickstart"
    out: str = "results"
    tasks: Annotated[tuple[str, ...], NonEmpty()] = ("robosuite:Lift",)
    methods: Annotated[tuple[str, ...], NonEmpty()] = ("qgfs",)
    seeds: Annotated[tuple[int, ...], NonEmpty(), Range(ge=0)] = (0,)
    # Per task name, the RL algorithms; default: DAPG for ManiSkill, the paper's for robomimic.
    algorithms: dict[str, list[str]] = field(default_factory=dict)
    # Ablations: the first entry of each is the main setting.
    semantic_modes: Annotated[tuple[str, ...], NonEmpty()] = ("clip+mask+part",)
    input_views: Annotated[tuple[int, ...], NonEmpty(), Range(ge=1)] = (2,)
    collect: CollectSection = field(default_factory=CollectSection)
    semantics: SemanticsSection = field(default_factory=SemanticsSection)
    pretrain_config: str = "configs/pretrain-quickstart.toml"
    pretrain: dict[str, Any] = field(default_factory=dict)  # dotted overrides, e.g. {"train.epochs" = 2}
    rl_config: str = "configs/rl-quickstart.toml"
    rl: dict[str, Any] = field(default_factory=dict)
    # Per task name (as in `algorithms`): PER_TASK_COLLECT fields in place of [collect]'s for
    # that task's data, e.g. {"Can": {"rl_episodes": 100}}; and dotted pretraining and RL
    # overrides applied after [pretrain]'s and [rl]'s for that task's cells, e.g.
    # {"Lift": {"train.epochs": 2}}, {"Lift": {"eval.every": 5000}}.
    collect_per_task: dict[str, dict[str, Any]] = field(default_factory=dict)
    pretrain_per_task: dict[str, dict[str, Any]] = field(default_factory=dict)
    rl_per_task: dict[str, dict[str, Any]] = field(default_factory=dict)
    workers: Annotated[int, Range(ge=1)] = 1  # processes running a stage's independent jobs (RL cells) side by side
    # The results ledger every finished seed's line is appended to (qsgf.experiments.ledger),
    # e.g. "docs/results/ledger.jsonl" of a checkout; "": none.
    ledger: str = ""


@dataclass(frozen=True)
class Cell:
    task: str
    method: str
    algorithm: str
    mode: str
    inputs: int
    semantics: str = ""  # SemanticsSection.tag for learned methods; "" for lowdim, which has none

    @property
    def variant(self) -> str:
        """The semantic mode, the semantics' source and the input views, as names say them."""
        return f"{self.mode.replace('+', '_')}{'-' + self.semantics if self.semantics else ''}__in{self.inputs}"

    @property
    def key(self) -> str:
        return f"{slug(self.task)}__{self.method}__{self.algorithm}__{self.variant}"


def slug(task: str) -> str:
    return task.replace(":", "-")


def task_name(task: str) -> str:
    """The name a config's per-task tables use: "Can" for "robosuite:Can"."""
    return task.split(":", 1)[-1]


def collect_for(cfg: ExperimentConfig, task: str) -> CollectSection:
    """[collect] with `task`'s own `collect_per_task` fields, checked as [collect]'s are."""
    own = cfg.collect_per_task.get(task_name(task), {})
    return config_from_dict(CollectSection, {**asdict(cfg.collect), **own}, f"collect_per_task.{task_name(task)}")


def algorithms_for(cfg: ExperimentConfig, task: str) -> list[str]:
    name = task_name(task)
    if name in cfg.algorithms:
        return list(cfg.algorithms[name])
    return ["dapg"] if simulator(task).online_rl else PAPER_TASKS_ALGORITHMS.get(name, ["bcq", "iql"])


def cells(cfg: ExperimentConfig) -> list[Cell]:
    """The main grid (first mode, first input count) plus each ablation's variations, for the
    first method (ours)."""
    out = []
    main_mode, main_inputs = cfg.semantic_modes[0], cfg.input_views[0]
    tag = lambda method: "" if method == LOWDIM else cfg.semantics.tag
    for task in cfg.tasks:
        for algo in algorithms_for(cfg, task):
            for method in cfg.methods:
                out.append(Cell(task, method, algo, main_mode, main_inputs, tag(method)))
            for mode in cfg.semantic_modes[1:]:
                out.append(Cell(task, cfg.methods[0], algo, mode, main_inputs, tag(cfg.methods[0])))
            for inputs in cfg.input_views[1:]:
                out.append(Cell(task, cfg.methods[0], algo, main_mode, inputs, tag(cfg.methods[0])))
    return out


class Paths:
    def __init__(self, cfg: ExperimentConfig):
        self.root = Path(cfg.out) / cfg.name
        self.cfg = cfg

    def pretrain_data(self, task: str) -> Path:
        c = self.cfg.collect
        return self.root / "data" / f"{slug(task)}-ring{c.views}-{c.size}.h5"

    def semantics(self, task: str, mode: str) -> Path:
        from qsgf.semantics.maps import default_output

        return default_output(self.pretrain_data(task), self.cfg.semantics.masks, self.cfg.semantics.embedder, mode)

    @property
    def rl_cameras(self) -> bool:
        """Whether the RL data needs cameras: only when a method other than lowdim uses it."""
        return any(m != LOWDIM for m in self.cfg.methods)

    def rl_data(self, task: str, inputs: int) -> Path:
        recoveries = f"-rec{collect_for(self.cfg, task).recoveries:g}" if self.recovering(task) else ""
        if not self.rl_cameras:
            return self.root / "data" / f"{slug(task)}-rl-lowdim{recoveries}.h5"
        return self.root / "data" / f"{slug(task)}-rl-in{inputs}-{self.cfg.collect.size}{recoveries}.h5"

    def recovering(self, task: str) -> bool:
        """Whether `task`'s RL data holds recoveries: Lift's scripted demonstrator is the one that makes them."""
        return collect_for(self.cfg, task).recoveries > 0 and task == "robosuite:Lift"

    def pretrain_run(self, cell: Cell) -> Path:
        return self.root / "pretrain" / f"{slug(cell.task)}__{cell.method}__{cell.variant}"

    def rl_run(self, cell: Cell) -> Path:
        return self.root / "rl" / cell.key


# --- stages -----------------------------------------------------------------------------


def _collect_once(cfg: ExperimentConfig, task: str, out: Path, **options) -> None:
    """`qsgf collect` of `task` into `out` at the grid's image size with the task's
    demonstrator, unless `out` is there already (collected as asked: `_check_collected`);
    `options` are the CollectConfig fields that differ between the pretraining and the RL data."""
    from qsgf.data.collect import CollectConfig, collect

    c = cfg.collect
    sim = simulator(task)
    detail = c.mesh_detail if options.get("views", 1) and sim.mesh_detail else 1.0  # nothing rendered: no detail
    config = CollectConfig(env=task, out=out, width=c.size, height=c.size, policy=sim.demonstrator, mesh_detail=detail, **options)
    if out.exists():
        _check_collected(config)
    else:
        collect(config, progress=slug(task))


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


def stage_data(cfg: ExperimentConfig, task: str, workers: int = 1) -> None:
    """Pretraining views (the full ring) of one task, collected by `workers` processes; its RL
    data comes with stage_rl_data."""
    c = collect_for(cfg, task)
    _collect_once(
        cfg,
        task,
        Paths(cfg).pretrain_data(task),
        workers=workers,
        episodes=c.pretrain_episodes,
        steps=c.pretrain_steps,
        views=c.views,
        seed=0,
        successes_only=c.pretrain_successes_only or simulator(task).demonstrator != "scripted",  # only scripted attempts can fail
    )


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


def stage_rl_data(cfg: ExperimentConfig, task: str, inputs: int, workers: int = 1) -> None:
    """Offline / demonstration data seen by the encoder's input cameras (ring positions of the
    first group, 0..inputs-1), collected by `workers` processes."""
    paths, c = Paths(cfg), collect_for(cfg, task)
    cameras = {"views": c.views, "ring_subset": tuple(range(inputs))} if paths.rl_cameras else {"views": 0}
    demonstrator = simulator(task).demonstrator
    options = {"demo_replays": c.demo_replays} if demonstrator == "demo" else {}
    noise = c.noise if demonstrator == "scripted" or c.demo_replays else 0.0
    if paths.recovering(task):
        options["recoveries"] = c.recoveries
    _collect_once(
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


def probed(cfg: ExperimentConfig, task: str, method: str) -> bool:
    """Whether a pretrained encoder is probed: every one with a z of its own (not GSRL's), on
    robosuite tasks (whose data stores the object pose with its layout) seen by cameras."""
    return method not in ("gsrl", LOWDIM) and simulator(task).robomimic and Paths(cfg).rl_cameras


def stage_probe(cfg: ExperimentConfig, cell: Cell) -> dict:
    """The linear probe (qsgf.probe) of a pretrained encoder on its task's RL data, whose
    episodes it has never seen; kept beside the run as probe-<data>.json."""
    from qsgf.probe import probe, write_result

    paths = Paths(cfg)
    data = paths.rl_data(cell.task, cell.inputs)
    out = paths.pretrain_run(cell) / f"probe-{data.stem}.json"
    if out.exists():
        return json.loads(out.read_text())
    result = probe(paths.pretrain_run(cell) / "model.pt", data)
    write_result(result, out)
    return result


def stage_rl(cfg: ExperimentConfig, cell: Cell, seed_workers: int = 1, source: dict | None = None) -> dict:
    """The cell's seeds, `seed_workers` of them side by side (qsgf.rl.runner's workers); each
    finished seed's line goes to the ledger when `cfg.ledger` names one, with the experiment,
    the cell and `source` (the experiment's config file and overrides) as its variant."""
    import functools

    from qsgf import config as config_io
    from qsgf.experiments.ledger import record_seed
    from qsgf.rl.runner import RLConfig, train_rl

    paths = Paths(cfg)
    encoder = {"encoder.method": LOWDIM} if cell.method == LOWDIM else {"encoder.checkpoint": str(paths.pretrain_run(cell) / "model.pt")}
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
    on_finished = functools.partial(record_seed, cfg.ledger, variant) if cfg.ledger else None
    return train_rl(config_io.load(RLConfig, cfg.rl_config, overrides), progress=cell.key, on_finished=on_finished)


# --- running ----------------------------------------------------------------------------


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
    try:
        return {"ok": True, "value": fn(*args)}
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


def validate(cfg: ExperimentConfig) -> None:
    """The whole grid checked before anything runs: every task, method, algorithm, semantic
    mode and semantics setting known; one-line ValueError naming the key otherwise."""
    from qsgf.pretraining.methods import METHODS
    from qsgf.rl.algorithms import ALGORITHMS
    from qsgf.semantics.embedders import EMBEDDERS
    from qsgf.semantics.masks import MASK_SOURCES
    from qsgf.semantics.pooling import MODES

    if not cfg.tasks or not cfg.methods or not cfg.seeds:
        raise ValueError("tasks, methods and seeds must each name at least one")
    for task in cfg.tasks:
        check_task(task, "tasks")
    for method in cfg.methods:
        if method != LOWDIM and method not in METHODS:
            raise ValueError(f"methods: {method!r} is not one of {[LOWDIM, *METHODS]}")
    # A key may name a task the grid does not run (so `--set tasks=[...]` picks a subset of a
    # config), but it must name a task some simulator knows: a typo is caught, not ignored.
    known = {name for sim in SIMULATORS.values() for name in sim.task_names()}
    for table in ("algorithms", "collect_per_task", "pretrain_per_task", "rl_per_task"):
        for name, value in getattr(cfg, table).items():
            if not isinstance(value, list if table == "algorithms" else dict):
                raise ValueError(f"{table}.{name}: expected {'a list' if table == 'algorithms' else 'a table'}, got {value!r}")
            if name not in known and name.removesuffix("-v1") not in known:
                raise ValueError(f"{table}.{name}: no task of that name in any simulator")
    for name, own in cfg.collect_per_task.items():
        shared = sorted(set(own) - set(PER_TASK_COLLECT))
        if shared:
            raise ValueError(f"collect_per_task.{name}: {shared} cannot differ between tasks; a task may set {list(PER_TASK_COLLECT)}")
    for task in cfg.tasks:
        collect_for(cfg, task)  # each task's collect settings in range
    for task in cfg.tasks:
        for algo in algorithms_for(cfg, task):
            if algo not in ALGORITHMS:
                raise ValueError(f"algorithms.{task.split(':', 1)[1]}: {algo!r} is not one of {sorted(ALGORITHMS)}")
    for mode in cfg.semantic_modes:
        if mode not in MODES:
            raise ValueError(f"semantic_modes: {mode!r} is not one of {sorted(MODES)}")
    if not cfg.semantic_modes or not cfg.input_views or any(i < 1 for i in cfg.input_views):
        raise ValueError(f"semantic_modes and input_views need at least one entry, input views >= 1; got {list(cfg.input_views)}")
    if cfg.semantics.masks not in MASK_SOURCES:
        raise ValueError(f"semantics.masks: {cfg.semantics.masks!r} is not one of {sorted(MASK_SOURCES)}")
    if cfg.semantics.embedder not in EMBEDDERS:
        raise ValueError(f"semantics.embedder: {cfg.semantics.embedder!r} is not one of {sorted(EMBEDDERS)}")
    if cfg.semantics.masks == "sam" and cfg.semantics.embedder == "text":
        raise ValueError("semantics.embedder: SAM masks have no names for the text embedder; use clip or image")
    if cfg.workers < 1:
        raise ValueError(f"workers must be >= 1, got {cfg.workers}")
    if any(i > cfg.collect.views for i in cfg.input_views):
        raise ValueError(
            f"input_views: the encoder's inputs are ring positions of the {cfg.collect.views} collect.views, got {list(cfg.input_views)}"
        )
    # The stage configs as the grid will load them: a bad file, key or value fails now.
    from qsgf import config as config_io
    from qsgf.pretraining.config import PretrainConfig
    from qsgf.rl.runner import RLConfig

    for what, cls, path, overrides in (
        ("pretrain", PretrainConfig, cfg.pretrain_config, cfg.pretrain),
        *(("pretrain", PretrainConfig, cfg.pretrain_config, merge_overrides(cfg.pretrain, own)) for own in cfg.pretrain_per_task.values()),
        ("rl", RLConfig, cfg.rl_config, cfg.rl),
        *(("rl", RLConfig, cfg.rl_config, merge_overrides(cfg.rl, own)) for own in cfg.rl_per_task.values()),
    ):
        try:
            config_io.load(cls, path, dict(overrides))
        except ValueError as err:
            raise ValueError(f"{what}_config {path} with {what} overrides: {err}") from None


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
    paths.root.mkdir(parents=True, exist_ok=True)
    (paths.root / "config.json").write_text(json.dumps(asdict(cfg), indent=2))
    grid = cells(cfg)
    failed: dict[str, str] = {}  # what failed, by stage product, to blame the cells that needed it

    def run_stage(
        title: str, jobs: dict[Any, tuple[Callable, tuple]], needs: Callable[[Any], list[Any]] = lambda k: [], workers: int = cfg.workers
    ) -> dict[Any, Any]:
        """Runs the jobs whose inputs did not fail, `workers` side by side; returns the values
        of those that succeeded and records every failure (its own error, or the error of what
        it needed)."""
        todo = {k: j for k, j in jobs.items() if not any(n in failed for n in needs(k))}
        for k in jobs:
            if k not in todo:
                failed[k] = next(failed[n] for n in needs(k) if n in failed)
        log(f"qsgf experiment {cfg.name}: {title} ({len(todo)} job(s); progress lines every 30 s)")
        started = time.perf_counter()
        values = {}
        for k, r in zip(todo, _map(list(todo.values()), use_ray, workers)):
            if r["ok"]:
                values[k] = r["value"]
            else:
                failed[k] = r["error"]
                log(f"  failed: {k}: {r['error']}")
        log(f"  {title}: {time.perf_counter() - started:.0f} s, {time.perf_counter() - t0:.0f} s since the start")
        return values

    tasks = list(dict.fromkeys(c.task for c in grid if c.method != LOWDIM))
    modes = list(dict.fromkeys((c.task, c.mode) for c in grid if c.method != LOWDIM))
    pre = list(dict.fromkeys((c.task, c.method, c.mode, c.inputs) for c in grid if c.method != LOWDIM))
    rl_data = list(dict.fromkeys((c.task, c.inputs) for c in grid))
    by_dataset, side_by_side = collection_workers(cfg, use_ray)
    run_stage("collect pretraining views", {("data", t): (stage_data, (cfg, t, by_dataset)) for t in tasks}, workers=side_by_side)
    run_stage("semantics", {("sem", t, m): (stage_semantics, (cfg, t, m)) for t, m in modes}, lambda k: [("data", k[1])])
    # The RL data before the pretraining: its episodes are the probe's, logged during pretraining.
    run_stage("collect RL data", {("rldata", t, i): (stage_rl_data, (cfg, t, i, by_dataset)) for t, i in rl_data}, workers=side_by_side)
    run_stage(
        "pretrain",
        {("pre", *p): (stage_pretrain, (cfg, Cell(p[0], p[1], "", p[2], p[3], cfg.semantics.tag))) for p in pre},
        lambda k: [("sem", k[1], k[3])],
    )
    probes = run_stage(
        "linear probe",
        {("probe", *p): (stage_probe, (cfg, Cell(p[0], p[1], "", p[2], p[3], cfg.semantics.tag))) for p in pre if probed(cfg, p[0], p[1])},
        lambda k: [("pre", *k[1:]), ("rldata", k[1], k[4])],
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
            shutil.copyfile(r["curve_png"], curves / f"{c.key}.png")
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


# --- tables -----------------------------------------------------------------------------


# What an offline cell reports of its best-evaluated checkpoint, evaluated again (qsgf.rl.runner).
SELECTED_KEYS = ("selected_mean", "selected_std", "selected_success_rates", "selected_steps", "selected_episodes")


def _fmt(r: dict | None, prefix: str = "") -> str:
    if r is None:
        return "-"
    if not r["ok"]:
        return "failed"
    if f"{prefix}mean" not in r:
        return "-"
    return f"{r[prefix + 'mean']:.2f} ± {r[prefix + 'std']:.2f}"


def _probe_cell(row: dict, key: str) -> str:
    r = row[key]
    rest = f", at rest {r['at_rest_mm']:.1f}" if "at_rest_mm" in r else ""
    return f"{r['position_mm']:.1f}" + (f" / {r['orientation_deg']:.1f}°" if "orientation_deg" in r else "") + rest


def write_tables(
    cfg: ExperimentConfig, results: dict[str, dict], root: Path, wall_s: float | None = None, probes: dict[tuple, dict] | None = None
) -> list[Path]:
    """results.md (all tables, failures listed with their errors) and one CSV per table;
    `probes` ((task, method, mode, inputs) -> qsgf.probe result) make a table of their own."""
    main_mode, main_inputs = cfg.semantic_modes[0], cfg.input_views[0]
    by = {
        (r["cell"]["task"], r["cell"]["method"], r["cell"]["algorithm"], r["cell"]["mode"], r["cell"]["inputs"]): r
        for r in results.values()
    }
    tables = []  # (title, header, rows, CSV name)
    ms = [t for t in cfg.tasks if simulator(t).online_rl]
    rm = [t for t in cfg.tasks if not simulator(t).online_rl]
    if ms:
        rows = [[t.split(":")[1], *[_fmt(by.get((t, m, "dapg", main_mode, main_inputs))) for m in cfg.methods]] for t in ms]
        tables.append(
            ("Table I: ManiSkill tasks, DAPG (success rate, mean ± std over seeds)", ["task", *cfg.methods], rows, "maniskill-dapg")
        )
    if rm:
        rows = [
            [t.split(":")[1], a.upper(), *[_fmt(by.get((t, m, a, main_mode, main_inputs))) for m in cfg.methods]]
            for t in rm
            for a in algorithms_for(cfg, t)
        ]
        tables.append(
            ("Table II: robomimic tasks (success rate, mean ± std over seeds)", ["task", "algorithm", *cfg.methods], rows, "robomimic")
        )
        selected = [r for r in results.values() if r["ok"] and "selected_mean" in r]
        if selected:
            rows = [
                [t.split(":")[1], a.upper(), *[_fmt(by.get((t, m, a, main_mode, main_inputs)), "selected_") for m in cfg.methods]]
                for t in rm
                for a in algorithms_for(cfg, t)
            ]
            tables.append(
                (
                    "Table II, the checkpoint robomimic keeps: each seed's best-evaluated policy, evaluated again on "
                    f"{selected[0]['selected_episodes']} fresh episodes (success rate, mean ± std over seeds)",
                    ["task", "algorithm", *cfg.methods],
                    rows,
                    "robomimic-selected",
                )
            )
    if len(cfg.semantic_modes) > 1:
        rows = [
            [t.split(":")[1], a, *[_fmt(by.get((t, cfg.methods[0], a, mode, main_inputs))) for mode in cfg.semantic_modes]]
            for t in cfg.tasks
            for a in algorithms_for(cfg, t)
        ]
        tables.append(("Ablation: semantic levels", ["task", "algorithm", *cfg.semantic_modes], rows, "ablation-semantic-levels"))
    if len(cfg.input_views) > 1:
        rows = [
            [t.split(":")[1], a, *[_fmt(by.get((t, cfg.methods[0], a, main_mode, i))) for i in cfg.input_views]]
            for t in cfg.tasks
            for a in algorithms_for(cfg, t)
        ]
        views = [f"{i} views" for i in cfg.input_views]
        tables.append(("Ablation: number of input views", ["task", "algorithm", *views], rows, "ablation-input-views"))
    probed_methods = [m for m in cfg.methods if any(k[1] == m for k in (probes or {}))]
    if probed_methods:
        rows = []
        for t in cfg.tasks:
            mine = {k[1]: v for k, v in probes.items() if k[0] == t and k[2] == main_mode and k[3] == main_inputs}
            if mine:
                first = next(iter(mine.values()))
                rows.append(
                    [
                        t.split(":")[1],
                        _probe_cell(first, "proprio"),
                        *[
                            f"{_probe_cell(mine[m], 'encoder')} (random {_probe_cell(mine[m], 'random_encoder')})" if m in mine else "-"
                            for m in probed_methods
                        ],
                    ]
                )
        tables.append(
            (
                "Linear probe: the object's pose from the state, on held-out RL episodes (position error mm / orientation "
                "error °, then the position error on the steps before the object moves; lower is better; in brackets "
                "the same architecture untrained)",
                ["task", "proprio", *probed_methods],
                rows,
                "linear-probe",
            )
        )
    done = [r for r in results.values() if r["ok"]]
    evaluation = sorted({(r.get("episodes"), r.get("horizon")) for r in done}, key=str)
    lines = [
        f"# {cfg.name}: results",
        "",
        f"Success rate, mean ± std over seeds {list(cfg.seeds)}; each seed evaluated over "
        + ", ".join(f"{e} episodes at horizon {h}" for e, h in evaluation)
        + " (an episode ends at its first success)."
        + (f" Wall time of this run: {wall_s / 60:.1f} min (products found from earlier runs not redone)." if wall_s is not None else "")
        + f" Semantics of the learned methods: {cfg.semantics.masks} masks, {cfg.semantics.embedder} embedder."
        + " Curves: curves/*.png. Every cell: cells.json.",
        "",
    ]
    written = []
    for title, header, rows, name in tables:
        lines += [f"## {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        lines += ["| " + " | ".join(r) + " |" for r in rows] + [""]
        path = root / f"{name}.csv"
        with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(header)
            w.writerows(rows)
        written.append(path)
    failures = [r for r in results.values() if not r["ok"]]
    if failures:
        lines += ["## Failed cells", ""] + [f"- {'/'.join(str(v) for v in r['cell'].values())}: {r['error']}" for r in failures] + [""]
    md = root / "results.md"
    with atomic_path(md) as tmp:
        Path(tmp).write_text("\n".join(lines))
    return [md, *written]
