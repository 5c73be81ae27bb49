"""Faults a careful or hostile user meets, one case per class: a second writer, stale inputs,
non-finite data and training, logs after a resume, interrupts, file modes. Each case asserts
the one-line message (or exit code) and that nothing was written or changed."""

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from qsgf.atomic import atomic_path, exclusive
from qsgf.cli import main
from qsgf.data.dataset import DatasetWriter, MultiViewDataset
from qsgf.pretraining import DataSection, PretrainConfig, TrainSection
from qsgf.pretraining.train import pretrain
from synthetic_data import write_tabletop_dataset


@pytest.fixture(scope="module")
def tabletop(tmp_path_factory):
    return write_tabletop_dataset(tmp_path_factory.mktemp("data") / "tabletop.h5")


def tiny(dataset: Path, out: Path, **train) -> PretrainConfig:
    cfg = PretrainConfig(
        data=DataSection(dataset=str(dataset), holdout_episodes=1, semantics=""),
        train=TrainSection(
            out=str(out), batch_size=2, lr=1e-3, log_every=1, image_every=100, eval_every=100, checkpoint_every=1, threads=1, **train
        ),
    )
    cfg.model.encoder.latent, cfg.model.encoder.channels = 8, 8
    cfg.model.decoder.frequencies, cfg.model.decoder.hidden, cfg.model.decoder.head_hidden = 2, 8, 8
    return cfg


@pytest.mark.parametrize("folder", [False, True])
def test_a_second_writer_of_the_same_output_is_refused(tmp_path, folder):
    out = tmp_path / ("run" if folder else "data.h5")
    with exclusive(out, "out", folder=folder):
        with pytest.raises(FileExistsError, match=rf"out: {out} is being written by another process \(pid {os.getpid()}\)"):
            with exclusive(out, "out", folder=folder):
                pass
    with exclusive(out, "out", folder=folder):  # released: the next writer gets it
        pass


def test_cli_refuses_a_collection_into_an_output_being_written(tmp_path, capsys):
    out = tmp_path / "lift.h5"
    with exclusive(out, "out"):
        assert main(["collect", "--env", "robosuite:Lift", "--out", str(out), "--views", "0", "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("qsgf collect: out:") and "another process" in err and "\n" not in err
    assert not out.exists() and not out.with_name(out.name + ".partial").exists()


def test_pretraining_into_a_folder_being_trained_is_refused(tabletop, tmp_path):
    dataset, _ = tabletop
    with exclusive(tmp_path / "run", "train.out", folder=True):
        with pytest.raises(FileExistsError, match="train.out: .* is being written by another process"):
            pretrain(tiny(dataset, tmp_path / "run", max_steps=1), progress=False)
    assert not (tmp_path / "run" / "model.pt").exists()


def test_non_finite_data_is_refused_at_the_dataset_boundary(tabletop, tmp_path):
    dataset, _ = tabletop
    with MultiViewDataset(dataset) as ds:
        episode = ds.episode(0)
    meta = {"env_id": "synthetic", "cameras": ["ring0", "ring1"]}
    episode["cam2world"][1, 2, 0, 3] = np.nan
    writer = DatasetWriter(tmp_path / "bad.h5", meta)
    with pytest.raises(ValueError, match=r"cam2world holds NaN or infinite values \(first at index \[1, 2, 0, 3\]\)"):
        writer.write_episode(0, episode)
    assert writer.completed() == []


def test_a_non_finite_loss_stops_pretraining_and_keeps_the_last_good_checkpoint(tabletop, tmp_path, monkeypatch):
    from qsgf.pretraining import samples
    from qsgf.pretraining.checkpoint import load_model

    dataset, _ = tabletop
    real = samples.PretrainSamples.__getitem__
    calls = {"n": 0}

    def poisoned(self, i):  # the third step's batch carries a NaN pixel (batch size 2)
        calls["n"] += 1
        item = real(self, i)
        if calls["n"] > 4:
            item["target_rgb"][0, 0, 0] = float("nan")
        return item

    monkeypatch.setattr(samples.PretrainSamples, "__getitem__", poisoned)
    with pytest.raises(RuntimeError, match=r"train: the loss is nan at step 3 \(.*\); the run stops, keeping the last good checkpoint"):
        pretrain(tiny(dataset, tmp_path / "run", max_steps=5), progress=False)
    model, _ = load_model(tmp_path / "run" / "checkpoints" / "last.pt")
    assert all(torch.isfinite(p).all() for p in model.parameters())
    assert not (tmp_path / "run" / "model.pt").exists()


def test_resumed_logs_hold_each_step_once_and_restart_starts_them_afresh(tabletop, tmp_path):
    dataset, _ = tabletop
    run = tmp_path / "run"
    pretrain(tiny(dataset, run, max_steps=2), progress=False)
    metrics = run / "metrics.csv"
    # Steps logged after the last checkpoint by a run that was then killed:
    metrics.write_text(metrics.read_text() + "3,train/total,9.9\n4,train/total,9.9\n")
    pretrain(tiny(dataset, run, max_steps=4), progress=False)
    rows = [line.split(",") for line in metrics.read_text().splitlines()[1:]]
    totals = [int(step) for step, name, _ in rows if name == "train/total"]
    # (the killed run's rows gone, not merely outnumbered; a value such as steps_per_s 19.97 may contain "9.9")
    assert totals == [1, 2, 3, 4] and all(value != "9.9" for _, name, value in rows if name == "train/total")
    pretrain(tiny(dataset, run, max_steps=1), resume=False, progress=False)
    assert [int(r.split(",")[0]) for r in metrics.read_text().splitlines()[1:] if ",train/total," in r] == [1]


def test_semantic_maps_of_a_dataset_collected_again_at_the_same_path_are_not_reused(tabletop, tmp_path):
    """The maps' settings name their dataset by content: a copy (or a touched file) is the
    same dataset, a file collected again at the same path another."""
    from qsgf.semantics.autoencoder import TrainConfig
    from qsgf.semantics.checkpoints import ModelOptions
    from qsgf.semantics.maps import _settings

    dataset, _ = tabletop
    copy = tmp_path / "tabletop.h5"
    copy.write_bytes(dataset.read_bytes())
    before = _settings(copy, "sim", "text", "clip+mask+part", ModelOptions(), TrainConfig(), 20_000)
    os.utime(copy, ns=(0, 10**18))
    assert _settings(copy, "sim", "text", "clip+mask+part", ModelOptions(), TrainConfig(), 20_000) == before
    write_tabletop_dataset(tmp_path / "again.h5", episodes=2)
    os.replace(tmp_path / "again.h5", copy)  # "collected again": same name, another file
    assert _settings(copy, "sim", "text", "clip+mask+part", ModelOptions(), TrainConfig(), 20_000) != before


def test_written_files_follow_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        with atomic_path(tmp_path / "a.txt") as tmp:
            Path(tmp).write_text("x")
    finally:
        os.umask(old)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o644


def test_ctrl_c_ends_with_one_line_and_no_traceback(tmp_path):
    """SIGINT during a long command: exit 130 and one line saying what is kept."""
    # `qsgf info` made long: build_parser reads the module's handlers when main() runs.
    script = (
        "import sys, time\nimport qsgf.cli as cli\nimport qsgf.commands as commands\n"
        "commands.cmd_info = lambda args: (print('started', flush=True), time.sleep(60))\n"
        "sys.exit(cli.main(['info']))\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
    )
    assert proc.stdout.readline().strip() == "started"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130
    assert err.strip().startswith("qsgf info: interrupted;") and "Traceback" not in err and len(err.strip().splitlines()) == 1


def _user_files(root: Path) -> dict[str, Path]:
    import h5py

    (root / "adir").mkdir()
    (root / "bad.toml").write_text("not toml [[[")
    (root / "text.pt").write_text("a text file, not a checkpoint")
    with h5py.File(root / "bare.h5", "w") as f:
        f.attrs["format"] = "qsgf-multiview-1"
    return {"adir": root / "adir", "bad.toml": root / "bad.toml", "text.pt": root / "text.pt", "bare.h5": root / "bare.h5"}


@pytest.mark.parametrize(
    "argv, message",
    [
        (["pretrain", "adir"], r"qsgf pretrain: config file .*adir is a directory, not a TOML file"),
        (["train-rl", "bad.toml"], r"qsgf train-rl: .*bad.toml is not valid TOML"),
        (["render", "text.pt", "bare.h5"], r"qsgf render: model: .*text.pt is not a checkpoint: not a torch file"),
        (["probe", "adir", "bare.h5"], r"qsgf probe: model: .*adir is a folder without model.safetensors"),
        (["dataset", "info", "bare.h5"], r"qsgf dataset info: .*bare.h5 has the qsgf-multiview-1 format attribute but no episodes"),
        (["dataset", "info", "adir"], r"qsgf dataset info: .*adir is a directory, not a dataset file"),
        (["semantics", "bare.h5"], r"qsgf semantics: .*bare.h5 has the qsgf-multiview-1 format attribute but no episodes"),
        (["collect", "--views", "0", "--out", "adir", "--overwrite"], r"qsgf collect: out: .*adir is a directory"),
        (["dataset", "export-robomimic", "bare.h5", "out.h5"], r"qsgf dataset export-robomimic: .*bare.h5 has the qsgf"),
        (["eval", "adir"], r"qsgf eval: .*adir is not a seed folder"),
    ],
)
def test_user_mistakes_get_one_line_and_exit_2(tmp_path, capsys, argv, message):
    """A directory, a text or truncated file where a checkpoint, config or dataset belongs:
    exit 2, one line naming it, and nothing written beside the inputs."""
    files = _user_files(tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    assert main([str(files.get(a, a)) for a in argv]) == 2
    err = capsys.readouterr().err.strip()
    assert re.match(message, err) and "\n" not in err and "Traceback" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == before and not any(files["adir"].iterdir())


ROOT = Path(__file__).resolve().parents[1]
QUICKSTART = str(ROOT / "configs" / "experiment-quickstart.toml")
PRETRAIN = str(ROOT / "configs" / "pretrain-quickstart.toml")
RL = str(ROOT / "configs" / "rl-quickstart.toml")
OUT_KEYS = {"collect": "--out", "experiment": "out", "pretrain": "train.out", "train-rl": "out"}


@pytest.mark.parametrize(
    "argv, message",
    [
        (["collect", "--views", "0", "--noise", "nan"], r"qsgf collect: --noise must be between 0 and 10, got nan"),
        (["collect", "--views", "0", "--seed", "-1"], r"qsgf collect: --seed must be between 0 and 1,000,000, got -1"),
        (["collect", "--views", "0", "--seed", "30000"], r"qsgf collect: seed: this collection would reset with seeds up to"),
        (["collect", "--views", "5000"], r"qsgf collect: --views must be between 0 and 64, got 5000"),
        (["collect", "--views", "0", "--workers", "100000"], r"qsgf collect: --workers must be between 1 and 256"),
        (["collect", "--episodes", "1000000000"], r"qsgf collect: --episodes must be between 1 and 1,000,000"),
        (["collect", "--size", "100000"], r"qsgf collect: --size must be between 8 and 2,048, got 100000"),
        (
            ["collect", "--views", "12", "--ring-subset", "0,0"],
            r"qsgf collect: ring_subset must index the 12 ring views \(positions 0..11 and 12 \(the gripper's camera\)\), each once",
        ),
        (["collect", "--ring-subset", "5"], r"qsgf collect: ring_subset selects positions of a camera ring: give views"),
        (
            ["collect", "--policy", "demo", "--env", "maniskill:PickCube", "--replays", "2"],
            r"qsgf collect: demo_replays needs policy 'demo' and",
        ),
        (
            ["collect", "--views", "0", "--noise", "0.1"],
            r"qsgf collect: action_noise perturbs a scripted demonstrator's .* policy 'random'",
        ),
        (
            ["collect", "--policy", "demo", "--env", "maniskill:PickCube", "--noise", "0.1"],
            r"qsgf collect: action_noise on demonstrations perturbs their replays: give demo_replays > 0",
        ),
        (["collect", "--views", "0", "--failures"], r"qsgf collect: successes_only \(--failures\): keeping failed attempts"),
        (["experiment", QUICKSTART, "--set", 'tasks=["robosuite:Nope"]'], r"qsgf experiment: tasks: unknown robosuite task 'Nope'"),
        (["experiment", QUICKSTART, "--set", "collect.rl_episodes=0"], r"qsgf experiment: collect.rl_episodes must be >= 1, got 0"),
        (["experiment", QUICKSTART, "--set", "collect.noise=-1"], r"qsgf experiment: collect.noise must be >= 0"),
        (["experiment", QUICKSTART, "--set", "seeds=[]"], r"qsgf experiment: seeds must name at least one value"),
        (["experiment", QUICKSTART, "--set", "workers=1.5"], r"qsgf experiment: workers must be an integer, got 1.5"),
        (["experiment", QUICKSTART, "--set", "input_views=[99]"], r"qsgf experiment: input_views: the encoder's inputs are ring positions"),
        (
            ["experiment", QUICKSTART, "--set", "rl_config=nope.toml"],
            r"qsgf experiment: rl_config nope.toml with rl overrides: config file nope.toml",
        ),
        (
            ["experiment", QUICKSTART, "--set", 'pretrain={"train.nosuch"=1}'],
            r"qsgf experiment: pretrain_config .* train: unknown key\(s\) \['nosuch'\]",
        ),
        (["experiment", QUICKSTART, "--set", 'rl={"bcq.steps"=0}'], r"qsgf experiment: rl_config .* bcq.steps must be >= 1, got 0"),
        (["pretrain", PRETRAIN, "--set", "train.epochs=abc"], r"qsgf pretrain: train.epochs must be an integer, got 'abc'"),
        (["pretrain", PRETRAIN, "--set", "train.epochs=0"], r"qsgf pretrain: train.epochs must be >= 1, got 0"),
        (["pretrain", PRETRAIN, "--set", "train.batch_size=-1"], r"qsgf pretrain: train.batch_size must be >= 1, got -1"),
        (["pretrain", PRETRAIN, "--set", "train.log_every=0"], r"qsgf pretrain: train.log_every must be >= 1, got 0"),
        (["pretrain", PRETRAIN, "--set", "train.lr=nan"], r"qsgf pretrain: train.lr must be a finite number, got nan"),
        (["pretrain", PRETRAIN, "--set", "method=nope"], r"qsgf pretrain: method must be one of"),
        (["pretrain", PRETRAIN, "--set", "loss.distractor_gap=0"], r"qsgf pretrain: loss.distractor_gap must be > 0, got 0.0"),
        (["pretrain", PRETRAIN, "--set", "train.precision=fp16"], r"qsgf pretrain: train.precision must be one of \['fp32', 'bf16'\]"),
        (["pretrain", PRETRAIN, "--set", "cnn_ae.target_size=0"], r"qsgf pretrain: cnn_ae.target_size must be >= 1, got 0"),
        (["train-rl", RL, "--set", "bcq.steps=0"], r"qsgf train-rl: bcq.steps must be >= 1, got 0"),
        (["train-rl", RL, "--set", "bcq.steps=true"], r"qsgf train-rl: bcq.steps must be an integer, got True"),
        (["train-rl", RL, "--set", "eval.every=0"], r"qsgf train-rl: eval.every must be >= 1, got 0"),
        (["train-rl", RL, "--set", "eval.episodes=0"], r"qsgf train-rl: eval.episodes must be >= 1, got 0"),
        (["train-rl", RL, "--set", "seeds=[]"], r"qsgf train-rl: seeds must name at least one value"),
        (["train-rl", RL, "--set", "seeds=[-1]"], r"qsgf train-rl: seeds\[0\] must be >= 0, got -1"),
        (["train-rl", RL, "--set", "threads=abc"], r"qsgf train-rl: threads must be an integer, got 'abc'"),
        (["train-rl", RL, "--set", "env.id=robosuite:Nope"], r"qsgf train-rl: env.id: unknown robosuite task"),
        # A second probe of bad input, none of it named in the reliability issue:
        (["train-rl", RL, "--set", "seeds=[1,1]"], r"qsgf train-rl: seeds must list each value once, got \[1\]"),
        (["experiment", QUICKSTART, "--set", "seeds=[0,2,0]"], r"qsgf experiment: seeds must list each value once"),
        (["experiment", QUICKSTART, "--set", "algorithms=5"], r"qsgf experiment: algorithms must be a table, got 5"),
        (["experiment", QUICKSTART, "--set", "pretrain=[1]"], r"qsgf experiment: pretrain must be a table"),
        (["experiment", QUICKSTART, "--set", "algorithms.Lift=[]"], r"qsgf experiment: algorithms.Lift: name at least one algorithm"),
        (
            ["experiment", QUICKSTART, "--set", "name=/tmp/elsewhere/exp"],
            r"qsgf experiment: name: '/tmp/elsewhere/exp' must be a folder name",
        ),
        (["collect", "--cameras", "agentview,agentview"], r"qsgf collect: cameras: each camera once"),
    ],
)
def test_bad_values_get_one_line_naming_the_key_and_nothing_is_written(tmp_path, capsys, monkeypatch, argv, message):
    monkeypatch.chdir(ROOT)  # the experiment's stage configs are paths relative to the repository
    key = OUT_KEYS[argv[0]]
    out = [key, str(tmp_path / "c.h5")] if key.startswith("--") else ["--set", f"{key}={tmp_path / 'out'}"]
    assert main([*argv, *out]) == 2
    err = capsys.readouterr().err.strip()
    assert re.match(message, err) and "\n" not in err and "Traceback" not in err, err
    assert not any(tmp_path.iterdir())


def test_temporary_files_of_a_killed_writer_are_removed_by_the_next(tmp_path):
    out = tmp_path / "data.h5"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    orphan = tmp_path / f"data.h5.{int(dead.stdout)}.abc123.h5"  # what a writer killed during finalise leaves
    live = tmp_path / f"data.h5.{os.getpid()}.def456.h5"  # a running writer's
    orphan.write_bytes(b"half")
    live.write_bytes(b"half")
    with atomic_path(out, ".h5") as tmp:
        Path(tmp).write_bytes(b"whole")
    assert out.read_bytes() == b"whole" and not orphan.exists() and live.exists()


def test_the_issues_examples_get_one_line_naming_the_file_or_argument(tabletop, tmp_path, capsys):
    """Files of the wrong kind or with nothing in them, an output that is a directory or not
    a maps file, a damaged run config, images at another size than the encoder's data: exit 2,
    one line, nothing written."""
    import h5py

    from qsgf.atomic import RL_CHECKPOINT, atomic_save

    dataset, _ = tabletop
    empty = tmp_path / "empty.h5"
    with h5py.File(empty, "w") as f:
        f.attrs["format"] = "qsgf-multiview-1"
        f.create_group("episodes")
    rl_ckpt = atomic_save({"agent": {}, "obs_dim": 3, "act_dim": 2}, tmp_path / "checkpoint.pt", RL_CHECKPOINT)
    run = tmp_path / "rl" / "seed_0"
    run.mkdir(parents=True)
    atomic_save({"agent": {}, "obs_dim": 3}, run / "checkpoint.pt", RL_CHECKPOINT)
    (run.parent / "config.json").write_text("{not json")
    notes = tmp_path / "notes.txt"
    notes.write_text("not maps")
    (tmp_path / "adir").mkdir()
    rl_config = tmp_path / "rl.toml"
    rl_config.write_text(f'dataset = "{dataset}"\nout = "{tmp_path / "out"}"\n[encoder]\ncheckpoint = "{rl_ckpt}"\n[env]\nsize = 48\n')
    cases = [
        (["dataset", "info", str(empty)], r"qsgf dataset info: .*empty.h5 holds no episodes"),
        (["semantics", str(empty)], r"qsgf semantics: .*empty.h5 holds no episodes"),
        (["render", str(rl_ckpt), str(dataset)], r"qsgf render: model: .*checkpoint.pt is a RL checkpoint, not a pretrained model"),
        (["eval", str(run)], r"qsgf eval: RUN: .*config.json is not valid JSON"),
        (["semantics", str(dataset), "--out", str(tmp_path / "adir")], r"qsgf semantics: out: .*adir is a directory"),
        (["semantics", str(dataset), "--out", str(notes)], r"qsgf semantics: out: .*notes.txt exists and is not a maps file"),
        (["train-rl", str(rl_config)], r"qsgf train-rl: env.size: .*tabletop.h5 holds 32x32 images, but the env would render 48x48"),
    ]
    for argv, message in cases:
        before = sorted(p.name for p in tmp_path.rglob("*"))
        capsys.readouterr()
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert re.match(message, err) and "\n" not in err and "Traceback" not in err, (argv, err)
        assert sorted(p.name for p in tmp_path.rglob("*")) == before, argv
    rl_config.write_text(rl_config.read_text().replace("size = 48", "size = 32"))
    capsys.readouterr()
    assert main(["train-rl", str(rl_config)]) == 2  # the right size: now the checkpoint's kind is what is wrong
    assert re.match(
        r"qsgf train-rl: encoder.checkpoint: .*checkpoint.pt is a RL checkpoint, not a pretrained model", capsys.readouterr().err
    )


def test_no_command_replaces_a_file_it_was_not_told_to_write(tabletop, tmp_path, capsys):
    """A contact sheet, a maps preview or a probe result that a command writes beside the file
    it was given, under a name the user did not give: a file of the user's there (or a link) is
    refused in one line and kept; one qsgf wrote is replaced."""
    import shutil

    dataset, _ = tabletop
    data = tmp_path / "tabletop.h5"
    shutil.copy(dataset, data)
    mine = tmp_path / "tabletop.png"
    mine.write_bytes(b"my own picture")
    capsys.readouterr()
    assert main(["dataset", "info", str(data)]) == 0 and mine.read_bytes() == b"my own picture"  # no picture unless asked
    assert main(["dataset", "info", str(data), "--png"]) == 2
    err = capsys.readouterr().err.strip()
    assert re.match(r"qsgf dataset info: --png: .*tabletop.png exists and was not written by qsgf", err) and "\n" not in err, err
    assert mine.read_bytes() == b"my own picture"
    mine.unlink()
    mine.symlink_to(tmp_path / "elsewhere.png")
    assert main(["dataset", "info", str(data), "--png"]) == 2 and not (tmp_path / "elsewhere.png").exists()
    mine.unlink()
    assert main(["dataset", "info", str(data), "--png"]) == 0 and main(["dataset", "info", str(data), "--png"]) == 0  # its own: replaced
    capsys.readouterr()
    assert main(["dataset", "info", str(data), "--png", str(data)]) == 2  # never over its own input
    assert "--png: " in capsys.readouterr().err and MultiViewDataset(data).close() is None
    preview = tmp_path / "tabletop.semantics-text-clip_mask_part.png"
    preview.write_text("notes")
    capsys.readouterr()
    assert main(["semantics", str(data), "--epochs", "1"]) == 2
    assert "preview: " in capsys.readouterr().err and preview.read_text() == "notes"


def test_a_second_probe_of_bad_input_holds(tabletop, tmp_path, capsys, monkeypatch):
    """Cases a probe of new bad input found failing, each now one line (exit 2) with nothing
    written: a config that is a device, or nested past any config's depth; an edited ledger (a
    line that is no object, a rate that is no share of its episodes, a seed counted twice, a
    block naming no field, a ledger that is not there); --reproduce 0; a semantics checkpoint
    its embedder does not read; a collection's settings file edited into a list; a seed's
    final.json edited into a list; train.out a folder of the user's files or holding a link."""
    import json
    import shutil

    monkeypatch.chdir(tmp_path)
    dataset, _ = tabletop
    (tmp_path / "zero.toml").symlink_to("/dev/zero")
    (tmp_path / "deep.toml").write_text("a = " + "[" * 5000 + "]" * 5000 + "\n")
    ledger = tmp_path / "ledger.jsonl"
    good = json.loads((ROOT / "docs" / "results" / "ledger.jsonl").read_text().splitlines()[0])
    readme = tmp_path / "t.md"
    readme.write_text("<!-- ledger: experiment=lowdim -->\n<!-- /ledger -->\n")
    cases = [
        (["pretrain", "zero.toml"], r"config file zero.toml is not a regular file"),
        (["pretrain", "deep.toml"], r"deep.toml is not a config: .*nested too deeply"),
        (["results", str(readme), "--ledger", "nope.jsonl"], r"--ledger: no ledger at nope.jsonl"),
        (["results", "--reproduce", "0"], r"--reproduce must be between 1 and"),
        (["semantics", str(dataset), "--clip-checkpoint", "x.bin"], r"--clip-checkpoint: read by the clip embedder only"),
        (["semantics", str(dataset), "--sam-checkpoint", "x.pth"], r"--sam-checkpoint: read by SAM masks only"),
    ]
    for lines, why in (
        (["[]"], r"line 1: a ledger line is a JSON object, got list"),
        ([json.dumps({**good, "success_rate": "0.9"})], r"line 1: success_rate must be a number, got '0.9'"),
        ([json.dumps({**good, "success_rate": 1e9})], r"line 1: success_rate 1000000000.0 is not a share of 50 episodes"),
        ([json.dumps({**good, "success_rate": 0.97})], r"line 1: success_rate 0.97 is not a share of 50 episodes"),
        ([json.dumps({**good, "variant": "lowdim"})], r"line 1: variant must be dict"),
        ([json.dumps(good), json.dumps(good)], r"line 2: the same run and seed as line 1"),
    ):
        cases.append((["results", str(readme), "--ledger", str(ledger)], why, lines))
    for argv, message, *ledger_lines in cases:
        if ledger_lines:
            ledger.write_text("\n".join(ledger_lines[0]) + "\n")
        before = {p.name: p.stat().st_mtime_ns for p in tmp_path.iterdir()}
        capsys.readouterr()
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert re.search(message, err) and "\n" not in err and "Traceback" not in err, (argv, err)
        assert {p.name: p.stat().st_mtime_ns for p in tmp_path.iterdir()} == before, argv
    ledger.write_text(json.dumps(good) + "\n")
    readme.write_text("<!-- ledger: experiment=lowdim rows=nosuchfield -->\n<!-- /ledger -->\n")
    assert main(["results", str(readme), "--ledger", str(ledger)]) == 2
    assert "['nosuchfield'] are not ledger fields" in capsys.readouterr().err

    # Files qsgf wrote, edited by hand into other JSON: one line naming the file.
    partial = tmp_path / "c.h5.partial"
    partial.mkdir()
    (partial / "meta.json").write_text("[1, 2]")
    assert main(["collect", "--views", "0", "--out", str(tmp_path / "c.h5")]) == 2
    assert "the interrupted collection's settings: " in capsys.readouterr().err
    shutil.rmtree(partial)
    from qsgf.atomic import read_json

    final = tmp_path / "final.json"
    for text, why in (("[]", "holds a JSON list, not an object"), ("{cut", "is not valid JSON")):
        final.write_text(text)
        with pytest.raises(ValueError, match=f"the finished seed's record: .*final.json {re.escape(why)}"):
            read_json(final, "the finished seed's record")

    # train.out: the user's own files, or a link out of the run, are refused before anything runs.
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "metrics.csv").write_text("my numbers")
    argv = ["pretrain", PRETRAIN, "--set", f"data.dataset={dataset}", "--set", "data.semantics=", "--set", "train.max_steps=1"]
    assert main([*argv, "--set", f"train.out={mine}"]) == 2
    assert "holds ['metrics.csv'] but no qsgf run" in capsys.readouterr().err and (mine / "metrics.csv").read_text() == "my numbers"
    linked = tmp_path / "linked"
    linked.mkdir()
    (linked / "images").symlink_to(mine)
    assert main([*argv, "--set", f"train.out={linked}"]) == 2
    assert "linked/images is a link" in capsys.readouterr().err and sorted(p.name for p in mine.iterdir()) == ["metrics.csv"]


def test_semantics_refuses_a_users_file_at_its_autoencoder_name_or_maps_named_as_their_preview(tabletop, tmp_path, capsys):
    """The autoencoder `qsgf semantics` writes beside the maps (MAPS.autoencoder.pt): a file of
    the user's there, or a link, is refused in one line and kept, as the preview is; an --out
    that is the preview's own name is refused; nothing is written. One qsgf wrote is replaced."""
    import shutil

    dataset, _ = tabletop
    data = tmp_path / "tabletop.h5"
    shutil.copy(dataset, data)
    maps = tmp_path / "maps.h5"
    autoencoder = tmp_path / "maps.autoencoder.pt"
    argv = ["semantics", str(data), "--epochs", "1", "--quiet", "--out"]

    def refused(out: Path, message: str) -> None:
        before = sorted(p.name for p in tmp_path.iterdir())
        capsys.readouterr()
        assert main([*argv, str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert re.search(message, err) and "\n" not in err, err
        assert sorted(p.name for p in tmp_path.iterdir()) == before

    autoencoder.write_text("my notes")
    refused(maps, r"autoencoder: .*maps.autoencoder.pt exists and was not written by qsgf")
    assert autoencoder.read_text() == "my notes"
    autoencoder.unlink()
    autoencoder.symlink_to(tmp_path / "elsewhere.pt")
    refused(maps, r"autoencoder: .*maps.autoencoder.pt is a link")
    assert autoencoder.is_symlink() and not (tmp_path / "elsewhere.pt").exists()
    autoencoder.unlink()
    refused(tmp_path / "maps.png", r"--out: .*maps.png is the name of the maps' preview image")
    assert main([*argv, str(maps)]) == 0 and main([*argv, str(maps), "--overwrite"]) == 0


def test_train_rl_refuses_a_folder_of_the_users_files(tmp_path):
    from qsgf.rl.config import RLConfig
    from qsgf.rl.runner import train_rl

    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "results.json").write_text('{"my": "numbers"}')
    with pytest.raises(FileExistsError, match=r"out: .*mine holds \['results.json'\] but no qsgf run \(no config.json\)"):
        train_rl(RLConfig(dataset=str(tmp_path / "data.h5"), out=str(mine)), progress=False)
    assert sorted(p.name for p in mine.iterdir()) == ["results.json"] and (mine / "results.json").read_text() == '{"my": "numbers"}'
    (mine / "results.json").unlink()
    (mine / "seed_0").mkdir()
    (mine / "seed_0" / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match=r"out: .*mine holds \['seed_0'\] but no qsgf run \(no config.json\)"):
        train_rl(RLConfig(dataset=str(tmp_path / "data.h5"), out=str(mine)), progress=False)
    assert [p.name for p in (mine / "seed_0").iterdir()] == ["notes.txt"] and not (mine / "config.json").exists()
