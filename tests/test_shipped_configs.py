"""The configs of the documented commands ship inside the package: every file of the checkout's
configs/ is in the installed qsgf (the tests run against the installed package, so this is the
wheel's content), `qsgf config list / show` print them, and a documented path such as
configs/experiment-quickstart.toml loads from a folder that has no configs/, with the stage
configs it names."""

import subprocess
import sys
from pathlib import Path

import pytest

from qsgf import config as config_io
from qsgf.cli import main
from qsgf.experiments.grid import ExperimentConfig, validate

CHECKOUT = Path(__file__).parent.parent / "configs"


def test_every_config_of_the_checkout_ships_with_the_package():
    shipped = config_io.shipped()
    names = sorted(p.stem for p in CHECKOUT.glob("*.toml"))
    assert names and sorted(shipped) == names
    for name in names:
        assert shipped[name].read_text() == (CHECKOUT / f"{name}.toml").read_text(), name


def test_documented_paths_load_from_an_empty_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    cfg = config_io.load(ExperimentConfig, "configs/experiment-quickstart.toml")
    validate(cfg)  # the pretrain and RL configs it names, configs/... as well
    assert config_io.locate("rl-lowdim") == config_io.locate("configs/rl-lowdim.toml") == config_io.shipped()["rl-lowdim"]
    assert main(["config", "show", "experiment-quickstart"]) == 0
    assert capsys.readouterr().out == (CHECKOUT / "experiment-quickstart.toml").read_text()
    assert main(["config", "list"]) == 0
    listing = capsys.readouterr().out.splitlines()
    assert len(listing) == len(config_io.shipped()) and listing[0].split()[0] == sorted(config_io.shipped())[0]
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_a_user_file_wins_and_unknown_names_are_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "configs").mkdir()
    mine = tmp_path / "configs" / "rl-lowdim.toml"
    mine.write_text("# mine\n")
    assert config_io.locate("configs/rl-lowdim.toml") == Path("configs/rl-lowdim.toml")
    with pytest.raises(config_io.ConfigError, match="does not exist.*ships no config 'nothing-here'"):
        config_io.locate("configs/nothing-here.toml")
    with pytest.raises(config_io.ConfigError, match="does not exist"):
        config_io.locate("elsewhere/rl-lowdim.toml")  # a path into another folder is the user's, never a shipped one
    assert main(["config", "show", "nothing-here"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "qsgf config show: name:" in err


def test_a_config_saved_with_a_byte_order_mark_reads_as_without(tmp_path):
    """Windows editors start UTF-8 files with a BOM, which TOML does not allow: it is read past."""
    from qsgf.rl.config import RLConfig

    plain, marked = tmp_path / "plain.toml", tmp_path / "marked.toml"
    plain.write_text('algorithm = "iql"\n[iql]\nsteps = 7\n')
    marked.write_bytes(b"\xef\xbb\xbf" + plain.read_bytes())
    assert config_io.load(RLConfig, marked) == config_io.load(RLConfig, plain)
    assert config_io.load(RLConfig, marked).iql.steps == 7


def test_version_is_the_installed_distribution():
    from importlib.metadata import version

    out = subprocess.run([sys.executable, "-m", "qsgf", "--version"], capture_output=True, text=True, check=True).stdout
    assert out.strip() == f"qsgf {version('qsgf')}"
