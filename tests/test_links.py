"""No output is written through a symbolic link: a link at a lock's name, at an interrupted
collection's `.partial` folder or anywhere inside an experiment's results folder is refused in
one line, and the file or folder it names is left as it was."""

import os
from pathlib import Path

import pytest

from qsgf.atomic import check_no_links, exclusive
from qsgf.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_a_link_at_a_locks_name_is_refused_and_its_target_kept(tmp_path):
    mine = tmp_path / "notes.txt"
    mine.write_text("my own notes\n")
    out = tmp_path / "data.h5"
    os.symlink(mine, tmp_path / "data.h5.lock")
    with pytest.raises(FileExistsError, match=r"data.h5.lock is a link \(to .*notes.txt\), not qsgf's lock file: remove it"):
        with exclusive(out, "out"):
            pass
    run = tmp_path / "run"
    run.mkdir()
    os.symlink(mine, run / ".lock")
    with pytest.raises(FileExistsError, match="is a link"):
        with exclusive(run, "train.out", folder=True):
            pass
    assert mine.read_text() == "my own notes\n"


def test_collect_refuses_a_partial_folder_that_is_a_link(tmp_path, capsys):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    os.symlink(elsewhere, tmp_path / "new.h5.partial")
    argv = ["collect", "--env", "robosuite:Lift", "--views", "0", "--episodes", "1", "--steps", "2", "--out", str(tmp_path / "new.h5")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "new.h5.partial, where an interrupted collection is kept, is a link" in err
    assert list(elsewhere.iterdir()) == [] and not (tmp_path / "new.h5").exists()


def test_an_experiment_refuses_links_inside_its_results_folder(tmp_path, capsys):
    mine = tmp_path / "mine.json"
    mine.write_text("{}")
    root = tmp_path / "results" / "tiny"
    root.mkdir(parents=True)
    os.symlink(mine, root / "config.json")
    config = tmp_path / "exp.toml"
    config.write_text(f'name = "tiny"\nout = "{tmp_path / "results"}"\ntasks = ["robosuite:Lift"]\nmethods = ["lowdim"]\nledger = ""\n')
    assert main(["experiment", str(config)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "config.json is a link" in err and "never through a link" in err
    assert mine.read_text() == "{}" and sorted(p.name for p in root.iterdir()) == ["config.json"]


def test_check_no_links_walks_the_whole_folder(tmp_path):
    (tmp_path / "run" / "seed_0" / "tb").mkdir(parents=True)
    check_no_links(tmp_path / "run", "out")  # a plain tree passes
    check_no_links(tmp_path / "absent", "out")  # so does a folder not made yet
    os.symlink(tmp_path, tmp_path / "run" / "seed_0" / "tb" / "events")
    with pytest.raises(FileExistsError, match=r"^out: .*seed_0/tb/events is a link"):
        check_no_links(tmp_path / "run", "out")
    os.symlink(tmp_path / "run", tmp_path / "linked")
    with pytest.raises(FileExistsError, match=r"^out: .*linked is a link \(to .*run\); give the folder itself$"):
        check_no_links(tmp_path / "linked", "out")


@pytest.mark.parametrize(
    "argv, message",
    [
        (["pretrain", "configs/pretrain-quickstart.toml", "--set", "model.encoder.latent=0"], "model.encoder.latent must be >= 1"),
        (["pretrain", "configs/pretrain-quickstart.toml", "--set", "model.encoder.channels=0"], "model.encoder.channels must be >= 1"),
        (
            ["pretrain", "configs/pretrain-quickstart.toml", "--set", "model.decoder.frequencies=-1"],
            "model.decoder.frequencies must be >= 0",
        ),
        (
            ["pretrain", "configs/pretrain-quickstart.toml", "--set", "model.decoder.init_opacity=5.0"],
            "model.decoder.init_opacity must be < 1",
        ),
        (
            ["pretrain", "configs/pretrain-quickstart.toml", "--set", "model.decoder.init_scale=-1.0"],
            "model.decoder.init_scale must be > 0",
        ),
        (["pretrain", "configs/pretrain-quickstart.toml", "--set", "loss.beta1=-3.0"], "loss.beta1 must be >= 0"),
        (["pretrain", "configs/pretrain-quickstart.toml", "--set", "loss.warmup_iterations=-10"], "loss.warmup_iterations must be >= 0"),
        (["pretrain", "configs/pretrain-quickstart.toml", "--set", "data.ring_views=-3"], "data.ring_views must be >= 0"),
        (["pretrain", "configs/pretrain-quickstart.toml", "--set", "train.lr=1e300"], "train.lr must be <= 1"),
        (["pretrain", "configs/pretrain-quickstart.toml", "--set", "train.threads=100000"], "train.threads must be <= 4096"),
        (["train-rl", "configs/rl-lowdim.toml", "--set", "env.horizon=1000000000"], "env.horizon must be <= 100000"),
        (["train-rl", "configs/rl-lowdim.toml", "--set", "bcq.batch_size=1000000000"], "bcq.batch_size must be <= 65536"),
        (["train-rl", "configs/rl-lowdim.toml", "--set", "threads=100000"], "threads must be <= 4096"),
        (["experiment", "configs/experiment-quickstart.toml", "--set", "collect.rl_episodes=1000000000"], "collect.rl_episodes must be <="),
    ],
)
def test_config_numbers_out_of_range_are_one_line_naming_the_key(argv, message, tmp_path, capsys, monkeypatch):
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    monkeypatch.chdir(tmp_path)
    argv = [a if not a.startswith("configs/") else str(root / a) for a in argv]
    before = sorted(tmp_path.rglob("*"))
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and message in err, err
    assert sorted(tmp_path.rglob("*")) == before


def test_train_rl_refuses_links_inside_its_run_folder(tmp_path, capsys):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    out = tmp_path / "rl"
    (out / "seed_1").mkdir(parents=True)
    (out / "seed_1" / "tb").symlink_to(elsewhere)
    argv = ["train-rl", str(ROOT / "configs" / "rl-lowdim.toml"), "--set", f"out={out}", "--set", f"dataset={tmp_path / 'missing.h5'}"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "seed_1/tb is a link" in err and list(elsewhere.iterdir()) == []
    (out / "seed_1" / "tb").unlink()
    (out / "seed_0").symlink_to(elsewhere)
    assert main(argv) == 2 and "seed_0 is a link" in capsys.readouterr().err


def test_render_refuses_an_out_folder_that_is_a_link(tmp_path, capsys):
    from synthetic_data import tiny_pretraining_runs, write_tabletop_dataset

    dataset, _ = write_tabletop_dataset(tmp_path / "d.h5", episodes=3)
    model = tiny_pretraining_runs(tmp_path, dataset, methods=("qgfs",))["qgfs"]
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (tmp_path / "pictures").symlink_to(elsewhere)
    assert main(["render", str(model), str(dataset), "--out", str(tmp_path / "pictures"), "--device", "cpu"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "pictures is a link" in err and list(elsewhere.iterdir()) == []


def test_an_experiment_refuses_a_results_folder_of_the_users_files(tmp_path, capsys):
    root = tmp_path / "results" / "tiny"
    root.mkdir(parents=True)
    (root / "results.md").write_text("# my notes\n")
    config = tmp_path / "exp.toml"
    config.write_text(f'name = "tiny"\nout = "{tmp_path / "results"}"\ntasks = ["robosuite:Lift"]\nmethods = ["lowdim"]\nledger = ""\n')
    assert main(["experiment", str(config)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "holds ['results.md'] but no qsgf experiment" in err
    assert (root / "results.md").read_text() == "# my notes\n" and sorted(p.name for p in root.iterdir()) == ["results.md"]
