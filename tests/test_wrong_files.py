"""Files of the wrong kind get one line naming the file: a dataset whose episode lacks its
arrays, a kept episode of an interrupted run that is unreadable, a shared model's config.json
without a pretraining config, a --pretrain-data that is no dataset, a ledger or Markdown file
that is not UTF-8."""

import json
import re
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

import qsgf
from qsgf.cli import main
from qsgf.data.dataset import DatasetError, DatasetWriter, MultiViewDataset
from synthetic_data import tiny_pretraining_runs, write_tabletop_dataset

ROOT = Path(__file__).resolve().parents[1]


def test_an_episode_without_its_arrays_is_one_line_wherever_the_dataset_is_read(tmp_path, capsys):
    dataset, _ = write_tabletop_dataset(tmp_path / "d.h5", episodes=2)
    damaged = tmp_path / "damaged.h5"
    shutil.copy(dataset, damaged)
    with h5py.File(damaged, "a") as f:
        del f["episodes"]["ep_000001"]
        f["episodes"].create_group("ep_000001")
    with pytest.raises(DatasetError, match=r"damaged.h5: episode ep_000001 lacks \['rgb', 'depth'"):
        MultiViewDataset(damaged)
    for argv in (
        ["dataset", "info", str(damaged)],
        ["semantics", str(damaged), "--masks", "sim", "--embedder", "text", "--out", str(tmp_path / "m.h5")],
        ["dataset", "export-robomimic", str(damaged), str(tmp_path / "e.hdf5")],
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and "episode ep_000001 lacks" in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.h5", "d.semantics-text-clip_mask_part.h5", "damaged.h5"]


def test_a_kept_episode_that_cannot_be_read_is_named_with_what_to_do(tmp_path):
    writer = DatasetWriter(tmp_path / "out.h5", {"note": "x"})
    (writer.partial / "ep_000000.npz").write_bytes(b"")  # a disk that filled up, say
    with pytest.raises(DatasetError, match=r"ep_000000.npz, a kept episode of the interrupted run, is unreadable .*: delete it"):
        writer.finalize(1)
    assert not (tmp_path / "out.h5").exists()


def test_a_shared_folder_without_a_pretraining_config_is_one_line(tmp_path):
    dataset, _ = write_tabletop_dataset(tmp_path / "d.h5", episodes=3)
    model = tiny_pretraining_runs(tmp_path, dataset, methods=("qgfs",))["qgfs"]
    folder = qsgf.save_pretrained(model, tmp_path / "shared")
    meta = json.loads((folder / "config.json").read_text())
    for bad in (5, {"data": {}}):
        (folder / "config.json").write_text(json.dumps({**meta, "config": bad}))
        with pytest.raises(ValueError, match=r"^model: .*config.json holds no pretraining config"):
            qsgf.load_encoder(folder, "cpu")
    (folder / "config.json").write_text(json.dumps([1, 2]))
    with pytest.raises(ValueError, match=r"^model: .*config.json holds a JSON list, not an object"):
        qsgf.load_encoder(folder, "cpu")


def test_probe_refuses_a_pretrain_data_that_is_no_dataset(tmp_path, capsys):
    dataset, _ = write_tabletop_dataset(tmp_path / "d.h5", episodes=3)
    model = tiny_pretraining_runs(tmp_path, dataset, methods=("qgfs",))["qgfs"]
    notes = tmp_path / "notes.txt"
    notes.write_text("not a dataset\n")
    out = tmp_path / "probe.json"
    assert main(["probe", str(model), str(dataset), "--out", str(out), "--device", "cpu", "--pretrain-data", str(notes)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--pretrain-data: " in err and "notes.txt" in err and not out.exists()


def test_results_names_a_ledger_or_markdown_file_that_is_not_utf8(tmp_path, capsys):
    binary = tmp_path / "bin.md"
    binary.write_bytes(np.arange(256, dtype=np.uint8)[::-1].tobytes())
    ledger = tmp_path / "ledger.jsonl"
    ledger.write_text("")
    assert main(["results", str(binary), "--ledger", str(ledger)]) == 2
    assert "files: " in capsys.readouterr().err and binary.read_bytes()[0] == 255
    ledger.write_bytes(b"\xff\xfe")
    (tmp_path / "ok.md").write_text("# nothing to build\n")
    assert main(["results", str(tmp_path / "ok.md"), "--ledger", str(ledger)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "ledger: " in err and "is not UTF-8 text" in err


def _robomimic_file(path, env_args, demos):
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = env_args
        for name, keys in demos.items():
            g = data.create_group(name)
            for k in keys:
                g.create_dataset(k, data=np.zeros((3, 2)))
    return path


@pytest.mark.parametrize(
    "env_args, demos, message",
    [
        ("{not json", {"demo_0": ("states", "actions", "rewards")}, r"data.attrs\['env_args'\] is not JSON"),
        ("[1, 2]", {"demo_0": ("states", "actions", "rewards")}, r"data.attrs\['env_args'\] names no env"),
        ('{"type": 1}', {"demo_0": ("states", "actions", "rewards")}, r"data.attrs\['env_args'\] names no env"),
        ('{"env_name": "Lift"}', {"demo_0": ("states", "actions", "rewards"), "extra": ()}, r"data holds \['extra'\], not demos"),
        (
            '{"env_name": "Lift"}',
            {"demo_0": ("states", "actions", "rewards"), "demo_1": ("actions",)},
            r"data/demo_1 lacks \['states', 'rewards'\]",
        ),
    ],
)
def test_a_robomimic_file_that_is_not_robomimics_is_one_line_and_nothing_is_written(tmp_path, capsys, env_args, demos, message):
    source = _robomimic_file(tmp_path / "demo.hdf5", env_args, demos)
    out = tmp_path / "out.h5"
    assert main(["dataset", "import-robomimic", str(source), str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "demo.hdf5" in err, err
    assert re.search(message, err), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demo.hdf5"]


def test_pretraining_refuses_maps_without_their_episodes_before_writing(tmp_path, capsys):
    dataset, maps = write_tabletop_dataset(tmp_path / "d.h5", episodes=3)
    with h5py.File(maps, "a") as f:
        del f["episodes"]
    out = tmp_path / "run"
    argv = ["pretrain", str(ROOT / "configs" / "pretrain-quickstart.toml"), "--set", f"data.dataset={dataset}"]
    assert main([*argv, "--set", f"data.semantics={maps}", "--set", f"train.out={out}", "--set", "train.max_steps=1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "holds no episodes group of maps" in err and not out.exists()
