"""Nothing stale: a product is used only with the inputs it was made from, by content. A
finished RL seed is never reported for an encoder or a dataset it was not trained on, and
pretraining refuses HSE maps of another dataset; a copied input is still the same input."""

import json
import os
import shutil
from dataclasses import asdict

import pytest

from qsgf.provenance import check_made_from, content_id
from qsgf.rl.config import RLConfig
from qsgf.rl.runner import inputs_of, train_rl
from synthetic_data import tiny_pretraining_runs, write_tabletop_dataset


def test_content_ids_follow_the_bytes_not_the_path(tmp_path):
    a = tmp_path / "a.bin"
    a.write_bytes(b"x" * 10)
    b = tmp_path / "elsewhere" / "b.bin"
    b.parent.mkdir()
    shutil.copy(a, b)
    assert content_id(a) == content_id(b)
    a.write_bytes(b"y" * 10)
    assert content_id(a) != content_id(b)
    with pytest.raises(ValueError, match=r"^run was made from other inputs \(encoder sha256:1") as err:
        check_made_from("run", {"encoder": "sha256:1" + "0" * 63}, {"encoder": "sha256:2" + "0" * 63}, "delete it")
    assert "\n" not in str(err.value)


def test_a_seed_trained_on_another_encoder_is_refused_before_anything_is_written(tmp_path):
    dataset, _ = write_tabletop_dataset(tmp_path / "tabletop.h5", episodes=2)
    models = tiny_pretraining_runs(tmp_path, dataset, methods=("qgfs", "cnn-ae"))
    out = tmp_path / "rl"
    trained = RLConfig(dataset=str(dataset), out=str(out))
    trained.env.size = 32  # the tabletop's images
    trained.encoder.checkpoint = str(models["cnn-ae"])
    seed = out / "seed_0"
    seed.mkdir(parents=True)
    (out / "config.json").write_text(json.dumps(asdict(trained)))
    (seed / "inputs.json").write_text(json.dumps(inputs_of(trained)))
    (seed / "final.json").write_text(json.dumps({"final": {"success_rate": 1.0}, "curve": [], "settings": {}}))
    before = sorted(p.name for p in out.rglob("*"))
    replaced = RLConfig(dataset=str(dataset), out=str(out))
    replaced.env.size = 32  # the tabletop's images
    replaced.encoder.checkpoint = str(models["qgfs"])  # another model.pt: the same command would report the old seed
    with pytest.raises(ValueError, match=r"seed_0 was made from other inputs \(encoder sha256:"):
        train_rl(replaced, progress=False)
    assert sorted(p.name for p in out.rglob("*")) == before
    # The same model copied elsewhere is the same encoder: its seed is its own.
    copy = tmp_path / "copied" / "model.pt"
    copy.parent.mkdir()
    shutil.copy(models["cnn-ae"], copy)
    moved = RLConfig(dataset=str(dataset), out=str(out))
    moved.encoder.checkpoint = str(copy)
    assert inputs_of(moved) == inputs_of(trained)


def test_pretraining_refuses_maps_of_a_dataset_collected_again_at_the_same_path(tmp_path):
    from qsgf.pretraining import DataSection, PretrainConfig
    from qsgf.pretraining.config import resolve

    dataset, maps = write_tabletop_dataset(tmp_path / "tabletop.h5", episodes=2)
    cfg = PretrainConfig(data=DataSection(dataset=str(dataset), holdout_episodes=0))
    assert resolve(cfg).semantics == maps
    kept = maps.read_bytes()
    write_tabletop_dataset(tmp_path / "other.h5", episodes=3)
    shutil.move(tmp_path / "other.h5", dataset)  # re-collected: the old maps are still beside it
    maps.write_bytes(kept)
    for semantics in ("auto", str(maps)):
        cfg = PretrainConfig(data=DataSection(dataset=str(dataset), semantics=semantics, holdout_episodes=0))
        with pytest.raises(ValueError, match=r"^data.semantics: .* was made from another dataset than .*tabletop.h5"):
            resolve(cfg)
    text = tmp_path / "notes.txt"
    text.write_text("not maps")
    with pytest.raises(ValueError, match="is not a file of HSE maps"):
        resolve(PretrainConfig(data=DataSection(dataset=str(dataset), semantics=str(text), holdout_episodes=0)))


def test_a_pretraining_resumes_with_its_inputs_moved_or_named_by_another_path(tmp_path, monkeypatch):
    """The resume compares the settings without the inputs' paths, and the inputs by content:
    the dataset and maps moved elsewhere, or the dataset named by a relative path, are the same
    inputs; a dataset of other content is refused."""
    from qsgf.pretraining import DataSection, PretrainConfig, TrainSection
    from qsgf.pretraining.train import pretrain

    dataset, maps = write_tabletop_dataset(tmp_path / "tabletop.h5", episodes=2)

    def config(data, steps: int) -> PretrainConfig:
        cfg = PretrainConfig(
            data=DataSection(dataset=str(data), holdout_episodes=0),
            train=TrainSection(out=str(tmp_path / "run"), batch_size=2, max_steps=steps, lr=1e-3, threads=1),
        )
        cfg.model.encoder.latent, cfg.model.encoder.channels = 8, 8
        cfg.model.decoder.frequencies, cfg.model.decoder.hidden, cfg.model.decoder.head_hidden = 2, 8, 8
        return cfg

    pretrain(config(dataset, 2), progress=False)
    moved = tmp_path / "moved"
    moved.mkdir()
    for f in (dataset, maps):
        shutil.move(f, moved / f.name)
    assert pretrain(config(moved / dataset.name, 3), progress=False)["resumed_from"] == 2
    monkeypatch.chdir(moved)
    assert pretrain(config(dataset.name, 4), progress=False)["resumed_from"] == 3
    other, _ = write_tabletop_dataset(tmp_path / "other.h5", episodes=3)
    with pytest.raises(ValueError, match=r"last.pt was made from other inputs \(dataset sha256:"):
        pretrain(config(other, 5), progress=False)


def test_a_train_rl_folder_takes_its_encoder_and_dataset_by_another_path(tmp_path):
    """A run folder's config is compared without the paths of the dataset and the encoder's
    checkpoint (each seed's inputs are compared by content, `check_seed_inputs`); another
    algorithm is still another run."""
    from qsgf.rl.runner import claim_run_folder

    out = tmp_path / "rl"
    trained = RLConfig(dataset=str(tmp_path / "data.h5"), out=str(out))
    trained.encoder.checkpoint = str(tmp_path / "pre" / "model.pt")
    claim_run_folder(out, trained)
    copied = RLConfig(dataset=str(tmp_path / "copy" / "data.h5"), out=str(out))
    copied.encoder.checkpoint = str(tmp_path / "copy" / "model.pt")
    claim_run_folder(out, copied)
    copied.algorithm = "iql"
    with pytest.raises(ValueError, match=r"rl was written with another train-rl config \(algorithm, hyperparameters differ\)"):
        claim_run_folder(out, copied)


def test_maps_record_their_clip_and_sam_weights_by_content(tmp_path):
    """Other weights put at a --clip-checkpoint or --sam-checkpoint path make other maps (their
    settings differ, so maps made with the old weights are not "up to date"); a copy elsewhere is
    the same weights."""
    from qsgf.semantics.autoencoder import TrainConfig
    from qsgf.semantics.checkpoints import ModelOptions
    from qsgf.semantics.maps import _settings

    dataset, _ = write_tabletop_dataset(tmp_path / "tabletop.h5", episodes=1)
    clip, sam = tmp_path / "clip.bin", tmp_path / "sam.pth"
    clip.write_bytes(b"clip weights a")
    sam.write_bytes(b"sam weights a")

    def settings(clip, sam) -> dict:
        options = ModelOptions(clip_checkpoint=str(clip), sam_checkpoint=str(sam))
        return _settings(dataset, "sam", "clip", "clip+mask+part", options, TrainConfig(), 100)

    before = settings(clip, sam)
    (tmp_path / "copy").mkdir()
    for f in (clip, sam):
        shutil.copy(f, tmp_path / "copy" / f.name)
    assert settings(tmp_path / "copy" / clip.name, tmp_path / "copy" / sam.name) == before
    for f, key in ((clip, "clip_checkpoint"), (sam, "sam_checkpoint")):
        other = tmp_path / "other"
        other.write_bytes(b"other weights")
        os.replace(other, f)
        now = settings(clip, sam)
        assert now[key] != before[key]
        before = now


robosuite = pytest.importorskip("robosuite")


def tiny_lowdim_run(tmp_path) -> tuple:
    """A random policy's 2 Lift episodes without cameras, and a BCQ config of 2 steps on them."""
    from qsgf.data.collect import CollectConfig, collect

    data = tmp_path / "lift.h5"
    collect(CollectConfig(env="robosuite:Lift", out=data, episodes=2, steps=3, views=0, policy="random", seed=1), progress=False)
    cfg = {
        "algorithm": "bcq",
        "dataset": str(data),
        "out": str(tmp_path / "rl"),
        "encoder": {"method": "lowdim"},
        "env": {"horizon": 3},
        "eval": {"episodes": 1, "every": 2},
        "bcq": {"steps": 2, "hidden": [8], "vae_hidden": [8]},
    }
    return data, cfg


def test_a_finished_seed_is_refused_when_its_dataset_was_collected_again(tmp_path):
    from qsgf.data.collect import CollectConfig, collect

    data, cfg = tiny_lowdim_run(tmp_path)
    from qsgf import config as config_io

    with pytest.warns(UserWarning, match="none of the 2 episodes of .*lift.h5 succeeds"):  # a random policy's data
        train_rl(config_io.from_dict(RLConfig, cfg), progress=False)
    results = (tmp_path / "rl" / "results.json").read_text()
    train_rl(config_io.from_dict(RLConfig, cfg), progress=False)  # the same inputs: the finished seed is reused
    collect(
        CollectConfig(env="robosuite:Lift", out=data, episodes=2, steps=3, views=0, policy="random", seed=2, overwrite=True),
        progress=False,
    )
    with pytest.raises(ValueError, match=r"seed_0 was made from other inputs \(dataset sha256:"):
        train_rl(config_io.from_dict(RLConfig, cfg), progress=False)
    assert (tmp_path / "rl" / "results.json").read_text() == results
    # `qsgf eval` of the finished seed checks the same: it never rolls out against other data.
    from qsgf.cli import main

    assert main(["eval", str(tmp_path / "rl" / "seed_0"), "--episodes", "1"]) == 2


def test_a_kept_model_is_reused_only_for_the_settings_and_data_it_was_made_with(tmp_path):
    """`qsgf experiment` keeps a finished pretraining: its model.pt is reused only when the grid
    would make it again (same settings and length, same dataset and maps by content)."""
    from qsgf.pretraining import DataSection, PretrainConfig, TrainSection
    from qsgf.pretraining.checkpoint import check_model_made_by

    dataset, _ = write_tabletop_dataset(tmp_path / "tabletop.h5", episodes=2)
    model = tiny_pretraining_runs(tmp_path, dataset, methods=("qgfs",))["qgfs"]

    def config(**train):
        cfg = PretrainConfig(
            method="qgfs",
            data=DataSection(dataset=str(dataset), holdout_episodes=0),
            train=TrainSection(**{"out": str(tmp_path / "qgfs"), "batch_size": 2, "max_steps": 2, "lr": 1e-3, "threads": 1, **train}),
        )
        cfg.model.encoder.latent, cfg.model.encoder.channels = 16, 16
        cfg.model.decoder.frequencies, cfg.model.decoder.hidden, cfg.model.decoder.head_hidden = 3, 16, 8
        return cfg

    check_model_made_by(model, config(), "delete it")
    with pytest.raises(ValueError, match=r"model.pt was written with another pretraining config \(max_steps differ\); delete it"):
        check_model_made_by(model, config(max_steps=3), "delete it")
    with pytest.raises(ValueError, match=r"differ"):
        check_model_made_by(model, config(lr=1e-2), "delete it")
    shutil.move(write_tabletop_dataset(tmp_path / "again.h5", episodes=3)[0], dataset)
    shutil.move(tmp_path / "again.semantics-text-clip_mask_part.h5", dataset.with_name("tabletop.semantics-text-clip_mask_part.h5"))
    with pytest.raises(ValueError, match=r"model.pt was made from other inputs \(dataset .*semantics"):
        check_model_made_by(model, config(), "delete it")


def test_a_finished_seed_is_reused_with_its_dataset_copied_elsewhere(tmp_path):
    from qsgf import config as config_io

    data, cfg = tiny_lowdim_run(tmp_path)
    with pytest.warns(UserWarning, match="none of the 2 episodes"):
        first = train_rl(config_io.from_dict(RLConfig, cfg), progress=False)
    final = tmp_path / "rl" / "seed_0" / "final.json"
    written = final.stat().st_mtime_ns
    copy = tmp_path / "copy" / "lift.h5"
    copy.parent.mkdir()
    shutil.copy(data, copy)
    with pytest.warns(UserWarning, match="none of the 2 episodes"):
        again = train_rl(config_io.from_dict(RLConfig, {**cfg, "dataset": str(copy)}), progress=False)
    assert again["success_rates"] == first["success_rates"] and final.stat().st_mtime_ns == written


def interrupt_after_one_demo(monkeypatch) -> list:
    """Makes the next robomimic import stop with the user's Ctrl-C during its second demo (after
    the first is saved); returns the list that records the demos rendered. `monkeypatch.undo()`
    lifts it."""
    from qsgf.data import robomimic_export

    rendered, render = [], robomimic_export._rerender

    def interrupted_after_one(*args):
        if rendered:
            raise KeyboardInterrupt
        rendered.append(1)
        return render(*args)

    monkeypatch.setattr(robomimic_export, "_rerender", interrupted_after_one)
    return rendered


def test_an_interrupted_rerender_or_import_is_not_resumed_from_another_source(tmp_path, monkeypatch):
    """OUT.partial records its source's content: a source collected again at the same path, or
    another file of the same name, is refused in one line naming both, before anything is
    written; the partial is kept."""
    import h5py

    from qsgf.data.collect import CollectConfig, collect
    from qsgf.data.dataset import DatasetError
    from qsgf.data.robomimic_export import export_robomimic, import_robomimic, rerender_dataset

    def lowdim(path, seed: int, steps: int = 3):
        collect(CollectConfig(env="robosuite:Lift", out=path, episodes=2, steps=steps, views=0, policy="random", seed=seed), progress=False)
        return path

    src = lowdim(tmp_path / "src.h5", seed=1)
    with h5py.File(src, "r+") as f:
        del f["episodes/ep_000001/states"]
    seen = tmp_path / "seen.h5"
    with pytest.raises(DatasetError, match="episode 1 stores no simulator states"):
        rerender_dataset(src, seen, views=2, width=16, height=16, progress=False)
    partial = tmp_path / "seen.h5.partial"
    kept = sorted(p.name for p in partial.iterdir())
    assert "ep_000000.npz" in kept
    os.replace(lowdim(tmp_path / "again.h5", seed=1, steps=5), src)
    with pytest.raises(ValueError, match=r"seen.h5.partial holds an interrupted run made from another file than .*src.h5") as err:
        rerender_dataset(src, seen, views=2, width=16, height=16, progress=False)
    assert "\n" not in str(err.value) and sorted(p.name for p in partial.iterdir()) == kept and not seen.exists()

    (tmp_path / "A").mkdir()
    (tmp_path / "B").mkdir()
    first = export_robomimic(lowdim(tmp_path / "a.h5", seed=2), tmp_path / "A" / "demo.hdf5")
    second = export_robomimic(lowdim(tmp_path / "b.h5", seed=9), tmp_path / "B" / "demo.hdf5")
    back = tmp_path / "back.h5"
    interrupt_after_one_demo(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        import_robomimic(first, back, views=2, width=16, height=16, progress=False)
    monkeypatch.undo()
    with pytest.raises(ValueError, match=r"back.h5.partial holds an interrupted run made from another file than .*B/demo.hdf5"):
        import_robomimic(second, back, views=2, width=16, height=16, progress=False)
    assert not back.exists()


def test_an_interrupted_import_resumes_from_its_source_moved_and_renamed(tmp_path, monkeypatch):
    """The partial's source is its content, not its path: the same robomimic file moved to another
    folder under another name resumes the interrupted import, and the result equals an
    uninterrupted import's, the file's attrs naming where it now lies."""
    import h5py
    import numpy as np

    from qsgf.data.collect import CollectConfig, collect
    from qsgf.data.robomimic_export import export_robomimic, import_robomimic

    low = tmp_path / "a.h5"
    collect(CollectConfig(env="robosuite:Lift", out=low, episodes=2, steps=3, views=0, policy="random", seed=2), progress=False)
    source = export_robomimic(low, tmp_path / "A" / "demo.hdf5")
    whole = import_robomimic(source, tmp_path / "whole.h5", views=2, width=16, height=16, progress=False)

    rendered = interrupt_after_one_demo(monkeypatch)
    back = tmp_path / "back.h5"
    with pytest.raises(KeyboardInterrupt):
        import_robomimic(source, back, views=2, width=16, height=16, progress=False)
    monkeypatch.undo()
    kept = (tmp_path / "back.h5.partial" / "ep_000000.npz").stat().st_mtime_ns
    moved = tmp_path / "C" / "renamed.hdf5"
    moved.parent.mkdir()
    os.replace(source, moved)
    import_robomimic(moved, back, views=2, width=16, height=16, progress=False)
    assert rendered == [1] and not (tmp_path / "back.h5.partial").exists() and kept > 0
    with h5py.File(whole, "r") as a, h5py.File(back, "r") as b:
        assert a.attrs["policy"] == "robomimic:demo.hdf5" and b.attrs["policy"] == "robomimic:renamed.hdf5"
        assert a.attrs["source_content"] == b.attrs["source_content"]
        for ep in a["episodes"]:
            for key in a["episodes"][ep]:
                assert np.array_equal(a["episodes"][ep][key][()], b["episodes"][ep][key][()]), (ep, key)
