"""The `qsgf` command line: the parser, the bounds of every number a user gives, and `main`, which
turns every refusal into one line and exit status 2 (each subcommand's work: qsgf.commands)."""

from __future__ import annotations

import argparse
import os
import sys

from qsgf import commands
from qsgf.commands import CommandError

# torch's OpenMP workers spin after each op; on few cores they steal the rasterizer's
# threads. Sleeping instead costs nothing here. Must be set before torch is imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("qsgf")
    except PackageNotFoundError:  # run from a checkout's python/ without installing
        return "(not installed)"


def _add_device(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--device",
        default="auto",
        help="where the models run: auto (CUDA if torch sees a GPU, else CPU), cpu, cuda or cuda:N (default: auto)",
    )


def _add_wandb(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--wandb",
        metavar="PROJECT",
        help='mirror the TensorBoard logs to this Weights & Biases project (pip install "qsgf[wandb]"; sets QSGF_WANDB)',
    )


def _use_wandb(project: str) -> None:
    """QSGF_WANDB for this process and the workers it starts (qsgf.runs.tensorboard reads it),
    after checking that wandb imports."""
    import os

    from qsgf.runs import WANDB, import_wandb

    if not project.strip():
        raise ValueError("--wandb: give a project name")
    import_wandb()
    os.environ[WANDB] = project


# Every number a user gives a command, bounded before anything runs or is written: the least
# and the most each flag takes (per command where they differ). Beyond the most, a command would
# allocate or run for longer than any use here needs.
FLAG_BOUNDS: dict[str, tuple[float, float]] = {
    "size": (8, 2048),
    "views": (1, 64),
    "steps": (1, 100_000),
    "episodes": (1, 1_000_000),
    "episode": (0, 1_000_000),
    "threads": (0, 1024),
    "workers": (1, 256),
    "seed": (0, 1_000_000),
    "replays": (0, 1000),
    "epochs": (1, 100_000),
    "sam_points_per_side": (1, 256),
    "reproduce": (1, 10**9),
    "noise": (0.0, 10.0),
    "recoveries": (0.0, 1.0),
    "holdout": (0.0, 1.0),
    "lr": (1e-12, 10.0),
    "mesh_detail": (0.01, 1.0),
    "video_episodes": (1, 100),
}
COMMAND_BOUNDS: dict[tuple[str, str], tuple[float, float]] = {
    ("collect", "views"): (0, 64),  # 0: no cameras, the low-dimensional state only
    ("demo", "size"): (1, 2048),
    ("eval", "episodes"): (1, 100_000),  # evaluation reset seeds: qsgf.reset_seeds
    ("eval", "seed"): (0, 4_999),
}


def out_of_bounds(args: argparse.Namespace) -> str:
    """The one-line complaint about the first number of `args` outside FLAG_BOUNDS, or ""."""
    import math

    for name, (least, most) in FLAG_BOUNDS.items():
        value = getattr(args, name, None)
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            continue
        least, most = COMMAND_BOUNDS.get((args.command, name), (least, most))
        if not (math.isfinite(value) and least <= value <= most):
            said = [f"{b:,}" if isinstance(b, int) else f"{b:g}" for b in (least, most)]
            return f"--{name.replace('_', '-')} must be between {said[0]} and {said[1]}, got {value!r}"
    return ""


class _Parser(argparse.ArgumentParser):
    """argparse, but a mistake on the command line is one line (with where to read the usage), exit 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="qsgf", description="Query-based semantic Gaussian fields for robot RL.")
    parser.add_argument("--version", action="version", version=f"qsgf {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="render a Gaussian tabletop to PNG, fit it back by gradient descent, print timings")
    p.add_argument("--out", default="runs/demo", help="folder for the PNGs (default: runs/demo)")
    p.add_argument("--size", type=int, default=128, help="image width and height in pixels (default: 128)")
    p.add_argument("--views", type=int, default=4, help="number of ring cameras (default: 4)")
    p.add_argument("--steps", type=int, default=150, help="gradient steps of the fit (default: 150)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="rasterizer threads (default: all cores)")
    p.set_defaults(run=commands.cmd_demo)

    p = sub.add_parser("collect", help="roll a policy in a simulator and write a multi-view RGBD dataset (resumable)")
    p.add_argument("--env", default="robosuite:Lift", help="simulator:Task, e.g. robosuite:Lift (default) or maniskill:StackCube")
    p.add_argument("--out", required=True, help="output HDF5 file")
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--steps", type=int, default=50, help="steps per episode (default: 50; scripted: the most an attempt may take)")
    p.add_argument("--cameras", default="", help="robosuite: comma-separated camera names (default: agentview,frontview)")
    p.add_argument(
        "--views",
        type=int,
        default=2,
        help="ring cameras around the workspace (default: 2; 12 for pretraining; "
        "robosuite: 0 for no cameras, the low-dimensional state only); robosuite uses its named cameras unless --views is not 2",
    )
    p.add_argument("--size", type=int, default=128, help="image width and height (default: 128)")
    p.add_argument(
        "--policy",
        default="random",
        choices=["random", "scripted", "demo"],
        help="random actions; scripted (robosuite Lift, Can, Square, Transport demonstrators); demo (ManiSkill motion planning, replayed)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--ring-subset",
        default="",
        help="render only these ring positions, e.g. 0,1 (an encoder's input cameras); robosuite: position N of --views N is "
        "the gripper's camera, e.g. 0,1,12",
    )
    p.add_argument(
        "--wrist",
        action="store_true",
        help="robosuite: render the gripper's own camera (robot0_eye_in_hand) after the ring's, as ring position N of --views N",
    )
    p.add_argument(
        "--mesh-detail",
        type=float,
        default=None,
        help="robosuite: the share of faces the robot's visual meshes keep in the images, e.g. 0.1 (3-4x faster renders; "
        "the physics keeps every mesh; default: 1, every face)",
    )
    p.add_argument(
        "--noise",
        type=float,
        default=0.0,
        help="std of Gaussian noise on a scripted demonstrator's arm commands (translation, and rotation where it corrects its "
        "heading, as Lift's does) or on the --replays of ManiSkill demonstrations' translation (default: 0)",
    )
    p.add_argument(
        "--control-mode",
        default=None,
        help="demo: the ManiSkill controller the motion planner's demonstrations are converted to (default: pd_ee_delta_pos)",
    )
    p.add_argument("--replays", type=int, default=0, help="demo: noisy replays (DART) after each demonstration, with --noise (default: 0)")
    p.add_argument(
        "--recoveries",
        type=float,
        default=0.0,
        help="scripted Lift and Can: fraction of episodes whose first grasp misses beside the object and is recovered from (default: 0)",
    )
    p.add_argument(
        "--failures",
        action="store_true",
        help="scripted: keep each episode's first attempt as it ran for --steps, successful or not (pretraining views from short "
        "episodes); without it only successful attempts are kept, as in robomimic's datasets",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="processes rolling episodes side by side, each with its own simulator (random and scripted policies; the file "
        "holds the same episodes as with 1; default: 1)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=commands.cmd_collect)

    p = sub.add_parser("dataset", help="inspect datasets")
    dsub = p.add_subparsers(dest="dataset_command", required=True)
    q = dsub.add_parser("info", help="print what a dataset holds; --png: and write a PNG contact sheet (frames x views)")
    q.add_argument("file")
    q.add_argument(
        "--png", nargs="?", const="", default=None, metavar="PATH", help="write the contact sheet, to PATH (default: FILE with .png)"
    )
    q.set_defaults(run=commands.cmd_dataset_info)
    q = dsub.add_parser("export-robomimic", help="write a robosuite dataset in robomimic's HDF5 layout")
    q.add_argument("file")
    q.add_argument("out")
    q.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    q.set_defaults(run=commands.cmd_dataset_export)
    q = dsub.add_parser("import-robomimic", help="re-render a robomimic dataset from its states with our cameras, depth, segmentation")
    q.add_argument("file")
    q.add_argument("out")
    q.add_argument("--cameras", default="", help="robosuite camera names (default: agentview,frontview)")
    q.add_argument("--views", type=int, default=None, help="ring cameras instead of named ones (e.g. 12)")
    q.add_argument("--size", type=int, default=128)
    q.add_argument("--overwrite", action="store_true")
    q.add_argument("--quiet", action="store_true")
    q.set_defaults(run=commands.cmd_dataset_import)
    q = dsub.add_parser(
        "rerender",
        help="render a robosuite dataset's stored simulator states again with other cameras "
        "(e.g. a `collect --views 0` low-dim dataset for the encoders' ring)",
    )
    q.add_argument("file")
    q.add_argument("out")
    q.add_argument("--views", type=int, default=12, help="ring cameras (default: 12)")
    q.add_argument("--ring-subset", default="", help="only these ring positions, e.g. 0,1 (an encoder's input cameras)")
    q.add_argument("--size", type=int, default=64)
    q.add_argument("--overwrite", action="store_true")
    q.add_argument("--quiet", action="store_true")
    q.set_defaults(run=commands.cmd_dataset_rerender)

    from qsgf.semantics.checkpoints import CLIP_MODELS, SAM_MODELS

    p = sub.add_parser("semantics", help="HSE: per-pixel semantic maps of a dataset, compressed to 3-d by the autoencoder")
    p.add_argument("dataset")
    p.add_argument(
        "--masks",
        default="sim",
        choices=["sim", "sam"],
        help="mask source: sim = the simulator's segmentation (default); sam = Segment Anything's automatic masks (needs --sam-checkpoint)",
    )
    p.add_argument(
        "--embedder",
        default="text",
        choices=["clip", "text", "image"],
        help="clip = CLIP ViT on masked crops, the paper's (needs --clip-checkpoint); text = all-MiniLM-L6-v2 on "
        "object/part names (default, sim masks only); image = EfficientNet-Lite0 on masked crops",
    )
    p.add_argument(
        "--mode", default="clip+mask+part", choices=["clip", "clip+mask", "clip+mask+part"], help="hierarchy levels (the paper's ablation)"
    )
    p.add_argument("--clip-checkpoint", metavar="PATH", help="open_clip state dict of --clip-model (e.g. open_clip_pytorch_model.bin)")
    p.add_argument(
        "--clip-model",
        default=None,
        choices=CLIP_MODELS,
        help="architecture of --clip-checkpoint; -quickgelu for OpenAI's weights (default: ViT-B-32)",
    )
    p.add_argument("--sam-checkpoint", metavar="PATH", help="SAM checkpoint of --sam-model (e.g. sam_vit_b_01ec64.pth)")
    p.add_argument("--sam-model", default=None, choices=list(SAM_MODELS), help="architecture of --sam-checkpoint (default: vit_b)")
    p.add_argument("--sam-points-per-side", type=int, default=None, help="SAM's automatic point grid, N x N prompts per view (default: 32)")
    p.add_argument("--epochs", type=int, default=200, help="autoencoder epochs (default: 200, the paper's)")
    p.add_argument("--lr", type=float, default=5e-4, help="autoencoder learning rate (default: 5e-4, the paper's)")
    p.add_argument("--out", default=None, help="output HDF5 (default: beside the dataset)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--quiet", action="store_true")
    _add_device(p)
    p.set_defaults(run=commands.cmd_semantics)

    p = sub.add_parser(
        "pretrain", help="pretrain a scene encoder (QGFS or a baseline: method = ...) from a TOML config; resumes an interrupted run"
    )
    p.add_argument("config", help="TOML file, e.g. configs/pretrain-quickstart.toml")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value, e.g. train.epochs=2")
    p.add_argument("--restart", action="store_true", help="ignore an existing checkpoint in train.out and start over")
    p.add_argument("--quiet", action="store_true")
    _add_wandb(p)
    p.set_defaults(run=commands.cmd_pretrain)

    p = sub.add_parser("render", help="render novel views of dataset states with a pretrained model, as PNG")
    p.add_argument("checkpoint", help="a run's model.pt (or checkpoints/last.pt)")
    p.add_argument("dataset")
    p.add_argument("--out", default="runs/render", help="folder for the PNGs (default: runs/render)")
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--steps", default="0", help="comma-separated observation indices (default: 0)")
    _add_device(p)
    p.set_defaults(run=commands.cmd_render)

    p = sub.add_parser(
        "probe",
        help="linear probe: how well z of a pretrained encoder predicts the object's pose on held-out episodes, "
        "beside a random encoder and proprioception",
    )
    p.add_argument("checkpoint", help="model.pt of a `qsgf pretrain` run")
    p.add_argument("dataset", help="a dataset with the encoder's input cameras and the object state (qsgf collect from robosuite)")
    p.add_argument("--holdout", type=float, default=0.2, help="fraction of the episodes held out, the last ones (default 0.2)")
    p.add_argument(
        "--pretrain-data",
        default=None,
        help="the pretraining dataset (its HSE maps beside it) whose held-out episodes the z swap renders: the scene's own z, "
        "another scene's, z = 0 (default: the run's own data.dataset)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the random encoder")
    p.add_argument("--out", default="", help="JSON to write (default: probe-<dataset>.json beside the checkpoint)")
    _add_device(p)
    p.set_defaults(run=commands.cmd_probe)

    p = sub.add_parser("train-rl", help="RL (dapg, bcq, iql, iris) on a pretrained encoder's latent state, over seeds; resumable")
    p.add_argument("config", help="TOML file, e.g. configs/rl-quickstart.toml")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value, e.g. bcq.steps=500")
    p.add_argument("--quiet", action="store_true")
    _add_wandb(p)
    p.set_defaults(run=commands.cmd_train_rl)

    p = sub.add_parser("eval", help="roll out the policy of one seed of a train-rl run in the simulator")
    p.add_argument("run_dir", metavar="RUN", help="a seed folder of a train-rl run, e.g. runs/quickstart/rl/seed_0")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--best", action="store_true", help="the policy of the run's best evaluation (best.pt) instead of its last")
    p.add_argument("--video", metavar="GIF", help="a GIF of the first episodes as the policy saw them (its input views)")
    p.add_argument("--video-episodes", type=int, default=None, help="episodes in the --video GIF (default: 1)")
    p.add_argument("--workers", type=int, default=1, help="processes the episodes are split across (the same results; default: 1)")
    _add_device(p)
    p.set_defaults(run=commands.cmd_eval)

    p = sub.add_parser("experiment", help="collect -> semantics -> pretrain -> RL -> eval over tasks x methods x seeds; tables and curves")
    p.add_argument(
        "config", nargs="?", default="configs/experiment-quickstart.toml", help="TOML file (default: configs/experiment-quickstart.toml)"
    )
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value, e.g. seeds=[0,1]")
    p.add_argument(
        "--ray",
        nargs="?",
        const="",
        default=None,
        metavar="ADDRESS",
        help="run the jobs of each stage as Ray tasks (a local Ray, or a cluster's address)",
    )
    _add_wandb(p)
    p.set_defaults(run=commands.cmd_experiment)

    p = sub.add_parser("results", help="rebuild the results tables of Markdown files from the results ledger")
    p.add_argument("files", nargs="*", default=["README.md", "docs/RESULTS.md"], help="Markdown files (default: README.md docs/RESULTS.md)")
    p.add_argument("--ledger", default="docs/results/ledger.jsonl", help="the ledger (default: docs/results/ledger.jsonl)")
    p.add_argument("--check", action="store_true", help="write nothing; exit 1 where a table is not what the ledger gives")
    p.add_argument(
        "--reproduce", type=int, default=None, metavar="LINE", help="run ledger line LINE (1-based) again from nothing and compare"
    )
    p.add_argument("--out", help="an empty folder for --reproduce's products (default: results/reproduce)")
    p.set_defaults(run=commands.cmd_results)

    p = sub.add_parser("config", help="the configs that ship with qsgf: list them, or print one to copy and edit")
    csub = p.add_subparsers(dest="config_command", required=True)
    q = csub.add_parser("list", help="name every shipped config with its first comment line")
    q.set_defaults(run=commands.cmd_config_list)
    q = csub.add_parser("show", help="print a shipped config (qsgf config show rl-lowdim > my-rl.toml)")
    q.add_argument("name", help="a name of `qsgf config list`, e.g. experiment-quickstart")
    q.set_defaults(run=commands.cmd_config_show)

    p = sub.add_parser("doctor", help="check the rasterizer, torch and both simulators' renderers; print fixes")
    p.set_defaults(run=commands.cmd_doctor)

    p = sub.add_parser("save-pretrained", help="a pretrained model.pt as a folder to share: safetensors weights, config.json, a model card")
    p.add_argument("model", help="model.pt of a `qsgf pretrain` run")
    p.add_argument("out", help="a new folder (load it with qsgf.load_encoder(OUT))")
    p.set_defaults(run=commands.cmd_save_pretrained)

    p = sub.add_parser("info", help="print the version and the rasterizer's thread count")
    p.set_defaults(run=commands.cmd_info)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    bad = out_of_bounds(args)
    if bad:
        print(f"qsgf {args.command}: {bad}", file=sys.stderr)
        return 2
    from qsgf.config import ConfigError
    from qsgf.data.dataset import DatasetError

    name = " ".join(n for n in (args.command, getattr(args, "dataset_command", None) or getattr(args, "config_command", None)) if n)
    try:
        if getattr(args, "wandb", None) is not None:
            _use_wandb(args.wandb)
        return args.run(args)
    except (
        CommandError,
        ConfigError,
        DatasetError,
        ValueError,
        OSError,
        RuntimeError,
    ) as err:  # OSError: missing, existing, unwritable paths
        print(f"qsgf {name}: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            f"qsgf {name}: interrupted; finished files and checkpoints are kept, and the same command resumes "
            "(collect, semantics, pretrain, train-rl and experiment continue where they stopped)",
            file=sys.stderr,
        )
        return 130


if __name__ == "__main__":
    sys.exit(main())
