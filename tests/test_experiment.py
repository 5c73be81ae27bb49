"""The experiment runner on a toy grid with tiny budgets (robosuite Lift at 16x16, 4 ring
views): a complete table, a failing cell reported without stopping the others, and a rerun
that finds every finished product and redoes nothing."""

import json
import time
from dataclasses import replace
from pathlib import Path

import pytest

pytest.importorskip("robosuite")

from qsgf.experiments.grid import CollectSection, ExperimentConfig, SemanticsSection  # noqa: E402
from qsgf.experiments.runner import run_experiment  # noqa: E402


def toy_config(tmp_path) -> ExperimentConfig:
    return ExperimentConfig(
        name="toy",
        out=str(tmp_path / "results"),
        tasks=("robosuite:Lift", "maniskill:PickSingleYCB"),  # YCB's assets are not here: its cells fail
        methods=("qgfs", "cnn-ae", "gsrl", "lowdim"),
        seeds=(0, 1),
        algorithms={"Lift": ["bcq"]},
        collect=CollectSection(views=4, size=16, pretrain_episodes=1, pretrain_steps=80, rl_episodes=2, rl_steps=80, noise=0.3),
        semantics=SemanticsSection(epochs=2),
        pretrain={
            "train.max_steps": 2,
            "train.batch_size": 1,
            "data.holdout_episodes": 0,
            "model.encoder.latent": 8,
            "model.encoder.channels": 8,
            "model.decoder.hidden": 8,
            "model.decoder.head_hidden": 8,
        },
        rl={
            "bcq.steps": 3,
            "bcq.hidden": [8, 8],
            "bcq.vae_hidden": [8, 8],
            "eval.episodes": 1,
            "eval.every": 3,
            "eval.best_episodes": 1,
            "env.horizon": 3,
        },
    )


def test_toy_grid_table_failure_and_resume(tmp_path):
    from qsgf.experiments import ledger

    cfg = replace(toy_config(tmp_path), ledger=str(tmp_path / "ledger.jsonl"))
    logs = []
    r = run_experiment(cfg, log=logs.append)
    root = tmp_path / "results" / "toy"
    # What each product cost is recorded once, and each seed's line carries its cell's chain.
    costs = json.loads((root / "costs.json").read_text())
    made = {
        (entry["stage"], name.split("/")[1].split("__")[1] if entry["stage"] in ("pretrain", "probe") else "")
        for name, entry in costs.items()
    }
    assert made == {
        ("views", ""),
        ("semantics", ""),
        ("rl_data", ""),
        *(("pretrain", m) for m in ("qgfs", "cnn-ae", "gsrl")),  # no probe: it needs 3 episodes of RL data, the toy has 2
    }, costs
    assert all(entry["wall_s"] > 0 and entry["side_by_side"] == 1 for entry in costs.values())
    pretrain_qgfs = "pretrain/robosuite-Lift__qgfs__clip_mask_part-sim-text__in2/"
    lines = {(entry["method"], entry["seed"]): entry["wall_s"] for entry in ledger.read(cfg.ledger)}
    assert sorted(lines[("qgfs", 1)]) == sorted(["views", "semantics", "rl_data", "pretrain", "rl_seed"])
    assert lines[("qgfs", 1)]["pretrain"] == costs[pretrain_qgfs + "model.pt"]["wall_s"]
    assert (
        sorted(lines[("lowdim", 0)]) == ["rl_data", "rl_seed"]
        and lines[("lowdim", 0)]["rl_data"] == costs["data/robosuite-Lift-rl-in2-16.h5"]["wall_s"]
    )
    cells = r["cells"]
    ours = cells["robosuite-Lift__qgfs__bcq__clip_mask_part-sim-text__in2"]
    assert ours["ok"] and len(ours["success_rates"]) == 2, ours
    assert cells["robosuite-Lift__cnn-ae__bcq__clip_mask_part-sim-text__in2"]["ok"]
    assert cells["robosuite-Lift__gsrl__bcq__clip_mask_part-sim-text__in2"]["ok"]
    lowdim = cells["robosuite-Lift__lowdim__bcq__clip_mask_part__in2"]  # the privileged state, on the same RL data, no pretraining
    assert lowdim["ok"] and lowdim["episodes"] == 1 and lowdim["horizon"] == 3 and lowdim["method"] == "lowdim", lowdim
    assert not (root / "pretrain" / "robosuite-Lift__lowdim__clip_mask_part__in2").exists()
    failed = cells["maniskill-PickSingleYCB__qgfs__dapg__clip_mask_part-sim-text__in2"]  # reported, the rest goes on
    assert not failed["ok"] and "needs the ManiSkill assets" in failed["error"], failed
    table = (root / "results.md").read_text()
    assert "Table II" in table and "| Lift | BCQ | " in table and "failed" in table and "gsrl" in table
    # Each seed's best-evaluated policy, evaluated again on a fresh episode, has its own table.
    assert ours["selected_episodes"] == 1 and len(ours["selected_success_rates"]) == 2 and ours["selected_steps"] == [3, 3]
    assert "the checkpoint robomimic keeps" in table and (root / "robomimic-selected.csv").exists()
    assert (root / "robomimic.csv").exists() and list((root / "curves").glob("*.png"))
    # Resume: every product is found, nothing is trained again.
    model = root / "pretrain" / "robosuite-Lift__qgfs__clip_mask_part-sim-text__in2" / "model.pt"
    seed_file = root / "rl" / "robosuite-Lift__qgfs__bcq__clip_mask_part-sim-text__in2" / "seed_1" / "final.json"
    stamps = (model.stat().st_mtime_ns, seed_file.stat().st_mtime_ns)
    t0 = time.perf_counter()
    again = run_experiment(cfg, log=logs.append)
    assert (model.stat().st_mtime_ns, seed_file.stat().st_mtime_ns) == stamps
    assert json.loads((root / "costs.json").read_text()) == costs  # found products keep the figures of the run that made them
    assert again["cells"]["robosuite-Lift__qgfs__bcq__clip_mask_part-sim-text__in2"]["mean"] == ours["mean"]
    assert json.loads((root / "cells.json").read_text()).keys() == cells.keys()
    assert time.perf_counter() - t0 < 60
    # `qsgf eval` on one seed of the grid's RL run.
    from qsgf.cli import main

    assert main(["eval", str(seed_file.parent), "--episodes", "1"]) == 0
    assert main(["eval", str(seed_file.parent), "--episodes", "1", "--best"]) == 0  # the best evaluation's policy (best.pt)
    # The same command, the same episodes: BCQ's action samples are seeded with the evaluation.
    from qsgf.rl.policy import evaluate_checkpoint

    twice = [evaluate_checkpoint(seed_file.parent, episodes=2, seed=3, device="cpu") for _ in range(2)]
    assert twice[0] == twice[1]
    # --video: a GIF of the first episode as the policy saw it, its two input views side by side.
    from PIL import Image

    gif = tmp_path / "episode.gif"
    assert main(["eval", str(seed_file.parent), "--episodes", "2", "--seed", "3", "--video", str(gif)]) == 0
    with Image.open(gif) as video:
        frames = video.n_frames
        assert video.size == (2 * 16, 16)
    assert 2 <= frames <= twice[0]["horizon"] + 1  # the reset's view and one per step, the episode ending at success or the horizon
    assert main(["eval", str(seed_file.parent), "--episodes", "1", "--video", str(gif)]) == 2  # never over a file
    lowdim_seed = root / "rl" / "robosuite-Lift__lowdim__bcq__clip_mask_part__in2" / "seed_0"
    assert main(["eval", str(lowdim_seed), "--episodes", "1", "--video", str(tmp_path / "x.gif")]) == 2
    assert not (tmp_path / "x.gif").exists()
    # A run of part of the grid merges into its tables instead of replacing them.
    part = run_experiment(replace(cfg, tasks=("robosuite:Lift",), methods=("lowdim",)), log=logs.append)
    assert list(part["cells"]) == ["robosuite-Lift__lowdim__bcq__clip_mask_part__in2"]
    assert json.loads((root / "cells.json").read_text()).keys() == cells.keys()
    merged = (root / "results.md").read_text()
    assert "gsrl" in merged and "PickSingleYCB" in merged and merged.count("| Lift | BCQ | ") == table.count("| Lift | BCQ | ")


@pytest.mark.parametrize(
    "change, message",
    [
        ({"methods": ("qgfs", "nosuch")}, "methods: 'nosuch' is not one of"),
        ({"tasks": ("robosuite:Lift", "mujoco:Lift")}, "tasks: unknown env id 'mujoco:Lift'"),
        ({"algorithms": {"Lift": ["bcq", "sac"]}}, "algorithms.Lift: 'sac' is not one of"),
        ({"algorithms": {"Lfit": ["bcq"]}}, "algorithms.Lfit: no task of that name"),
        ({"semantic_modes": ("clip+mask+part", "mask")}, "semantic_modes: 'mask' is not one of"),
        ({"semantics": SemanticsSection(masks="sam", embedder="text")}, "semantics.embedder: SAM masks have no names"),
        ({"collect_per_task": {"Cna": {"rl_episodes": 5}}}, "collect_per_task.Cna: no task of that name"),
        ({"collect_per_task": {"Lift": {"size": 32}}}, r"collect_per_task.Lift: \['size'\] cannot differ between tasks"),
        ({"collect_per_task": {"Lift": {"rl_episodes": 0}}}, "collect_per_task.Lift.rl_episodes must be >= 1"),
        ({"collect_per_task": {"Lift": 5}}, "collect_per_task.Lift: expected a table, got 5"),
        ({"rl_per_task": {"Lift": {"bcq.stpes": 5}}}, "rl_config .* with rl overrides: bcq: unknown key"),
        (
            {"tasks": ("robosuite:Lift", "maniskill:PickCube"), "collect": CollectSection(views=4, wrist=True)},
            r"collect.wrist: the gripper's camera is robosuite's; \['maniskill:PickCube'\] have none",
        ),
        (
            {"collect": CollectSection(views=2, wrist=True)},
            r"collect.wrist: the gripper's camera follows a camera ring of collect.views other than 2",
        ),
    ],
)
def test_the_whole_grid_is_checked_before_anything_runs(tmp_path, change, message):
    from dataclasses import replace

    from qsgf.cli import main

    cfg = replace(toy_config(tmp_path), **{"tasks": ("robosuite:Lift",), **change})
    with pytest.raises(ValueError, match=message):
        run_experiment(cfg, log=lambda line: None)
    assert not (tmp_path / "results").exists()
    config = tmp_path / "grid.toml"
    config.write_text('name = "bad"\nout = "%s"\nmethods = ["qgfs", "nosuch"]\n' % (tmp_path / "results"))
    assert main(["experiment", str(config)]) == 2 and not (tmp_path / "results").exists()


def test_stage_jobs_run_in_worker_processes():
    """`workers` > 1: the jobs run in spawned processes, their results in order, a failed job
    reported beside the others."""
    from qsgf.experiments.runner import _map

    out = _map([(pow, (2, 3)), (divmod, (1, 0)), (pow, (3, 2))], use_ray=False, workers=2)
    assert [o["ok"] for o in out] == [True, False, True]
    assert out[0]["value"] == 8 and out[2]["value"] == 9 and "ZeroDivisionError" in out[1]["error"]


def test_stage_jobs_run_as_ray_tasks():
    ray = pytest.importorskip("ray")
    from qsgf.experiments.runner import _map

    def _square_or_fail(x):  # local, so that Ray ships it by value to its workers
        if x < 0:
            raise ValueError("negative")
        return x * x

    ray.init(num_cpus=1, include_dashboard=False, ignore_reinit_error=True, log_to_driver=False)
    try:
        out = _map([(_square_or_fail, (3,)), (_square_or_fail, (-1,)), (_square_or_fail, (4,))], use_ray=True)
    finally:
        ray.shutdown()
    assert [o["ok"] for o in out] == [True, False, True]
    assert out[0]["value"] == 9 and out[2]["value"] == 16 and "negative" in out[1]["error"]


@pytest.mark.parametrize("path", sorted((Path(__file__).parents[1] / "configs").glob("experiment*.toml")), ids=lambda p: p.name)
def test_each_shipped_grid_runs_one_of_its_tasks_alone(path, monkeypatch):
    """`--set 'tasks=[...]' --set 'seeds=[N]'` picks a subset of a shipped grid: its
    algorithm lists for the tasks left out are no error."""
    from qsgf import config as config_io
    from qsgf.experiments.grid import validate

    monkeypatch.chdir(path.parents[1])  # the grids name their stage configs from the repository root
    whole = config_io.load(ExperimentConfig, path)
    for task in whole.tasks:
        validate(config_io.load(ExperimentConfig, path, config_io.parse_overrides([f'tasks=["{task}"]', "seeds=[1]"])))


def test_rl_data_with_recoveries_is_a_file_of_its_own(tmp_path, monkeypatch):
    """Lift's and Can's RL data with recoveries are named for them and collected with them;
    Square's, whose demonstrator makes none, is the plain file."""
    import qsgf.data.collect as collect_module
    from qsgf.experiments.grid import Paths
    from qsgf.experiments.stages import stage_rl_data

    cfg = toy_config(tmp_path)
    cfg.collect = CollectSection(views=4, size=16, rl_episodes=2, rl_steps=80, recoveries=0.25)
    paths = Paths(cfg)
    assert paths.rl_data("robosuite:Lift", 2).name == "robosuite-Lift-rl-in2-16-rec0.25.h5"
    assert paths.rl_data("robosuite:Can", 2).name == "robosuite-Can-rl-in2-16-rec0.25.h5"
    assert paths.rl_data("robosuite:Square", 2).name == "robosuite-Square-rl-in2-16.h5"
    seen = []
    monkeypatch.setattr(collect_module, "collect", lambda c, progress: seen.append(c))
    for task in ("robosuite:Lift", "robosuite:Can", "robosuite:Square"):
        stage_rl_data(cfg, task, 2)
    assert [c.recoveries for c in seen] == [0.25, 0.25, 0.0] and seen[1].out == paths.rl_data("robosuite:Can", 2)


def test_the_gripper_camera_is_collected_seen_and_pretrained_on_as_the_last_ring_position(tmp_path, monkeypatch):
    """collect.wrist: the pretraining ring gets the gripper's camera after its 4 views, the RL
    data the inputs' positions and position 4, each file named for it, and the pretraining
    takes it as an input of every view group (data.wrist)."""
    import qsgf.data.collect as collect_module
    import qsgf.pretraining.train as pretrain_module
    from qsgf.experiments.grid import Cell, Paths
    from qsgf.experiments.stages import stage_data, stage_pretrain, stage_rl_data

    cfg = toy_config(tmp_path)
    cfg.collect = CollectSection(views=4, size=16, wrist=True)
    paths = Paths(cfg)
    assert paths.pretrain_data("robosuite:Can").name == "robosuite-Can-ring4w-16.h5"
    assert paths.rl_data("robosuite:Can", 2).name == "robosuite-Can-rl-in2w-16.h5"
    seen, pretrained = [], []
    monkeypatch.setattr(collect_module, "collect", lambda c, progress: seen.append(c))
    monkeypatch.setattr(pretrain_module, "pretrain", lambda config, progress: pretrained.append(config))
    stage_data(cfg, "robosuite:Can")
    stage_rl_data(cfg, "robosuite:Can", 2)
    stage_pretrain(cfg, Cell("robosuite:Can", "qgfs", "", "clip+mask+part", 2))
    assert [(c.views, c.wrist, c.ring_subset) for c in seen] == [(4, True, None), (4, False, (0, 1, 4))]
    assert pretrained[0].data.wrist and pretrained[0].data.inputs == 2


def test_a_task_collects_and_trains_with_its_own_settings(tmp_path, monkeypatch):
    """`collect_per_task`, `pretrain_per_task` and `rl_per_task`: Can's data is collected with
    its own episodes, length and noise while Lift keeps [collect]'s; Can's pretraining and RL
    cells get its own overrides on top of [pretrain]'s and [rl]'s, Lift's only those."""
    from dataclasses import replace

    import qsgf.data.collect as collect_module
    import qsgf.rl.runner as rl_runner
    from qsgf.experiments.grid import Cell
    from qsgf.experiments.stages import stage_data, stage_pretrain, stage_rl, stage_rl_data

    toy = toy_config(tmp_path)
    evaluation = {k.split(".", 1)[1]: toy.rl.pop(k) for k in [k for k in toy.rl if k.startswith("eval.")]}
    cfg = replace(
        toy,
        rl={**toy.rl, "eval": evaluation},  # as a table: Can's own eval table merges into it leaf by leaf
        collect_per_task={"Can": {"rl_episodes": 7, "rl_steps": 300, "pretrain_episodes": 3, "noise": 0.05}},
        pretrain_per_task={"Can": {"train.epochs": 3}},
        rl_per_task={"Can": {"env.horizon": 400, "eval": {"episodes": 2}}},
    )
    seen = []
    monkeypatch.setattr(collect_module, "collect", lambda c, progress: seen.append(c))
    for task in ("robosuite:Lift", "robosuite:Can"):
        stage_data(cfg, task, 2)
        stage_rl_data(cfg, task, 2, 2)
    assert [(c.episodes, c.steps, c.action_noise) for c in seen] == [(1, 80, 0.0), (2, 80, 0.3), (3, 80, 0.0), (7, 300, 0.05)]
    assert {c.width for c in seen} == {16} and {c.workers for c in seen} == {2}
    trained = []
    monkeypatch.setattr(rl_runner, "train_rl", lambda config, progress, on_finished: trained.append(config) or {})
    for task in ("robosuite:Lift", "robosuite:Can"):
        stage_rl(cfg, Cell(task, "lowdim", "bcq", "clip+mask+part", 2), 2)
    assert [(c.env.horizon, c.eval.episodes, c.eval.every, c.bcq.steps) for c in trained] == [(3, 1, 3, 3), (400, 2, 3, 3)]
    assert [c.workers for c in trained] == [2, 2]
    import qsgf.pretraining.train as pretrain_module

    pretrained = []
    monkeypatch.setattr(pretrain_module, "pretrain", lambda config, progress: pretrained.append(config))
    for task in ("robosuite:Lift", "robosuite:Can"):
        stage_pretrain(cfg, Cell(task, "qgfs", "", "clip+mask+part", 2))
    assert [(c.train.epochs, c.train.max_steps) for c in pretrained] == [(1, 2), (3, 2)]


def test_the_workers_go_where_a_stage_has_fewer_jobs_than_workers(tmp_path):
    """Scripted datasets are collected one after another with every worker's process each;
    a grid with ManiSkill's demonstration replays (one process each) or on Ray collects its
    datasets side by side instead. An RL cell trains its seeds side by side with the workers'
    share of the cells left, and one at a time when the cells fill the workers."""
    from dataclasses import replace

    from qsgf.experiments.runner import collection_workers, seed_workers

    toy = toy_config(tmp_path)
    scripted = replace(toy, tasks=("robosuite:Lift", "robosuite:Can"), workers=4)
    assert collection_workers(scripted) == (4, 1)
    assert collection_workers(scripted, use_ray=True) == (1, 4)
    assert collection_workers(replace(scripted, tasks=("robosuite:Lift", "maniskill:PickCube"), algorithms={})) == (1, 4)
    assert [seed_workers(scripted, left) for left in (0, 1, 2, 3, 4, 9)] == [4, 4, 2, 1, 1, 1]
    assert seed_workers(scripted, 1, use_ray=True) == 1


def test_a_dataset_collected_otherwise_is_not_reused(tmp_path):
    """The grid's file names say the task, cameras and size; a dataset at that name collected
    with other episodes, noise or length is refused in one line instead of reused (changing
    `collect.noise` under the same experiment name once trained on the old data without a word)."""
    from dataclasses import replace

    from qsgf.data.collect import CollectConfig, collect
    from qsgf.experiments.stages import _check_collected

    asked = CollectConfig(
        env="robosuite:Lift", out=tmp_path / "lift.h5", episodes=1, steps=200, views=0, policy="scripted", seed=1, action_noise=0.1
    )
    collect(asked, progress=False)
    _check_collected(asked)  # as asked: reused
    for change, message in (
        ({"action_noise": 0.2}, "collected with action_noise 0.1; this grid asks for action_noise 0.2"),
        ({"episodes": 2}, "collected with episodes 1; this grid asks for episodes 2"),
        ({"steps": 120, "seed": 2}, "collected with steps 200, seed 1; this grid asks for steps 120, seed 2"),
        ({"recoveries": 0.25}, "collected with recoveries 0; this grid asks for recoveries 0.25"),
        ({"successes_only": False}, "collected with successes_only True; this grid asks for successes_only False"),
    ):
        with pytest.raises(ValueError, match=message):
            _check_collected(replace(asked, **change))
