"""Nothing stale: a product is used only with the inputs it was made from, by content. A
finished RL seed is never reported for an encoder or a dataset it was not trained on, and
pretraining refuses HSE maps of another dataset; a copied input is still the same input."""

import json
import shutil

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
    trained.encoder.checkpoint = str(models["cnn-ae"])
    seed = out / "seed_0"
    seed.mkdir(parents=True)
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


robosuite = pytest.importorskip("robosuite")


def test_a_finished_seed_is_refused_when_its_dataset_was_collected_again(tmp_path):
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
