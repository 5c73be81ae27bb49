"""The grid of `qsgf experiment`: its config file's sections (`ExperimentConfig`), its cells
(task x method x algorithm x semantic mode x input views, the paper's two ablations among
them), the paths of every product under `results/<name>/`, and `validate`, which checks the
whole grid before anything runs.

The method `lowdim` is the privileged low-dimensional state (qsgf.rl.encoders.LowDimEncoder):
it needs no pretraining and learns from the same RL data as the image methods; when it is the
only method, the RL data is collected without cameras.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Any

from qsgf.config import NonEmpty, Range, Unique, merge_overrides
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
    views: Annotated[int, Range(ge=1, le=64)] = 12  # pretraining ring (bounds: `qsgf collect --views`)
    size: Annotated[int, Range(ge=8, le=1024)] = 64
    pretrain_episodes: Annotated[int, Range(ge=1, le=100_000)] = 6
    pretrain_steps: Annotated[int, Range(ge=1, le=100_000)] = 48
    rl_episodes: Annotated[int, Range(ge=1, le=100_000)] = 30
    rl_steps: Annotated[int, Range(ge=1, le=100_000)] = 60
    noise: Annotated[float, Range(ge=0, le=10)] = 0.1  # std on the demonstrators' translation commands (qsgf.data.collect)
    demo_replays: Annotated[int, Range(ge=0, le=1000)] = 6  # ManiSkill: noisy replays after each motion-planning demonstration
    recoveries: Annotated[float, Range(ge=0, le=1)] = 0.0  # robosuite Lift, Can: RL episodes whose first grasp misses and recovers
    # robosuite: False keeps every pretraining episode as it ran for pretrain_steps, success or not
    # (qsgf.data.collect), so that short episodes can show many placements; the RL data is always successes.
    pretrain_successes_only: bool = True
    # robosuite: the share of faces the robot's visual meshes keep in every image of the grid
    # (qsgf.envs.mesh_detail: 0.1 renders 3-4x faster at ~1.5/255 rgb error); 1: every face.
    mesh_detail: Annotated[float, Range(gt=0, le=1)] = 1.0
    # robosuite: the gripper's own camera (robot0_eye_in_hand) collected after the ring, and an
    # input of every encoder after the ring's cameras (pretraining's data.wrist): a departure,
    # the paper's cameras are global; robomimic's image agents have one.
    wrist: bool = False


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
    SAM and CLIP need (nothing is downloaded), and the autoencoder's epochs. Its numbers carry
    the bounds of `qsgf semantics`' flags (qsgf.cli.FLAG_BOUNDS) and its architectures are
    those the flags take, checked when the config is read."""

    masks: str = "sim"
    embedder: str = "text"
    epochs: Annotated[int, Range(ge=1, le=100_000)] = 200
    clip_checkpoint: str = ""
    clip_model: str = "ViT-B-32"
    sam_checkpoint: str = ""
    sam_model: str = "vit_b"
    sam_points_per_side: Annotated[int, Range(ge=1, le=256)] = 32

    def __post_init__(self) -> None:
        from qsgf.config import ConfigError
        from qsgf.semantics.checkpoints import CLIP_MODELS, SAM_MODELS

        for key, value, known in (("clip_model", self.clip_model, list(CLIP_MODELS)), ("sam_model", self.sam_model, list(SAM_MODELS))):
            if value not in known:
                raise ConfigError(
                    f"semantics.{key} must be one of {known} (as qsgf semantics --{key.replace('_', '-')} takes), got {value!r}"
                )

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
    seeds: Annotated[tuple[int, ...], NonEmpty(), Unique(), Range(ge=0)] = (0,)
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
    workers: Annotated[int, Range(ge=1, le=1024)] = 1  # processes running a stage's independent jobs (RL cells) side by side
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
        return self.root / "data" / f"{slug(task)}-ring{c.views}{'w' if c.wrist else ''}-{c.size}.h5"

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
        wrist = "w" if self.cfg.collect.wrist else ""
        return self.root / "data" / f"{slug(task)}-rl-in{inputs}{wrist}-{self.cfg.collect.size}{recoveries}.h5"

    def recovering(self, task: str) -> bool:
        """Whether `task`'s RL data holds recoveries: those of a scripted demonstrator that makes
        them (Lift's and Can's, qsgf.data.scripted.recovers)."""
        from qsgf.data.scripted import recovers

        return collect_for(self.cfg, task).recoveries > 0 and recovers(task)

    def pretrain_run(self, cell: Cell) -> Path:
        return self.root / "pretrain" / f"{slug(cell.task)}__{cell.method}__{cell.variant}"

    def rl_run(self, cell: Cell) -> Path:
        return self.root / "rl" / cell.key

    def probe_result(self, cell: Cell) -> Path:
        return self.pretrain_run(cell) / f"probe-{self.rl_data(cell.task, cell.inputs).stem}.json"

    def chain(self, cell: Cell) -> dict[str, Path]:
        """The products a cell's seeds stand on, by stage (qsgf.experiments.costs.STAGES)."""
        chain = {"rl_data": self.rl_data(cell.task, cell.inputs)}
        if cell.method != LOWDIM:
            chain.update(
                views=self.pretrain_data(cell.task),
                semantics=self.semantics(cell.task, cell.mode),
                pretrain=self.pretrain_run(cell) / "model.pt",
                probe=self.probe_result(cell),
            )
        return chain


def validate(cfg: ExperimentConfig) -> None:
    """The whole grid checked before anything runs: every task, method, algorithm, semantic
    mode and semantics setting known; one-line ValueError naming the key otherwise."""
    from qsgf.pretraining.methods import METHODS
    from qsgf.rl.algorithms import ALGORITHMS
    from qsgf.semantics.embedders import EMBEDDERS
    from qsgf.semantics.masks import MASK_SOURCES
    from qsgf.semantics.pooling import MODES

    if not cfg.name or Path(cfg.name).name != cfg.name or cfg.name in (".", ".."):
        raise ValueError(f"name: {cfg.name!r} must be a folder name (results go to out/name), not a path")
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
            if table == "algorithms" and not value:
                raise ValueError(f"algorithms.{name}: name at least one algorithm (leave the task out of `tasks` to skip it)")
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
    no_wrist = [t for t in cfg.tasks if cfg.collect.wrist and not simulator(t).wrist_camera]
    if no_wrist:
        raise ValueError(f"collect.wrist: the gripper's camera is robosuite's; {no_wrist} have none here")
    if cfg.collect.wrist and cfg.collect.views == 2:
        raise ValueError(
            "collect.wrist: the gripper's camera follows a camera ring of collect.views other than 2 (robosuite's 2 are its named cameras)"
        )
    if any(i > cfg.collect.views for i in cfg.input_views):
        raise ValueError(
            f"input_views: the encoder's inputs are ring positions of the {cfg.collect.views} collect.views, got {list(cfg.input_views)}"
        )
    # The stage configs as the grid will load them: a bad file, key or value fails now.
    from qsgf import config as config_io
    from qsgf.pretraining.config import PretrainConfig
    from qsgf.rl.config import RLConfig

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
