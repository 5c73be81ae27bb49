"""Checkpoints from elsewhere are read without running what they contain."""

from __future__ import annotations

import os

import pytest
import torch

from qsgf.atomic import PRETRAINED_MODEL, atomic_save, load_checkpoint


class _RunsCode:
    """Unpickling this calls os.system: what a crafted checkpoint would do."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_crafted_checkpoint_is_refused_without_running(tmp_path):
    marker = tmp_path / "ran"
    bad = tmp_path / "model.pt"
    torch.save({"model": {}, "config": _RunsCode(str(marker))}, bad)
    with pytest.raises(ValueError, match="model: .*model.pt is not a checkpoint"):
        load_checkpoint(bad, "model")
    assert not marker.exists()


def test_every_loader_of_a_user_file_refuses_it(tmp_path):
    """The pretrained-model loader (qsgf render, train-rl, load_encoder) and an RL run's
    checkpoint (qsgf eval) go through the safe loader."""
    from qsgf.pretraining import load_model
    from qsgf.rl.encoders import EncoderSection, load_scene_encoder

    marker = tmp_path / "ran"
    bad = tmp_path / "model.pt"
    torch.save({"model": {}, "config": _RunsCode(str(marker))}, bad)
    with pytest.raises(ValueError, match="not a checkpoint"):
        load_model(bad)
    with pytest.raises(ValueError, match="encoder.checkpoint"):
        load_scene_encoder(EncoderSection(checkpoint=str(bad)))
    assert not marker.exists()


def test_plain_checkpoints_round_trip(tmp_path):
    import numpy as np

    rng = np.random.default_rng(3)
    state = {"model": {"w": torch.arange(4.0)}, "config": {"a": (1, 2), "b": None, "c": [1.5, "x"]}, "rng": rng.bit_generator.state}
    path = atomic_save(state, tmp_path / "ck.pt", PRETRAINED_MODEL)
    back = load_checkpoint(path)
    assert torch.equal(back["model"]["w"], state["model"]["w"]) and back["config"] == state["config"] and back["rng"] == state["rng"]


def test_missing_and_foreign_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="run: no file at"):
        load_checkpoint(tmp_path / "nope.pt", "run")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ValueError, match="junk.pt is not a checkpoint"):
        load_checkpoint(junk)
    listed = tmp_path / "list.pt"
    torch.save([1, 2], listed)
    with pytest.raises(ValueError, match="holds a list"):
        load_checkpoint(listed)


def test_every_file_kind_is_named_and_a_wrong_kind_is_refused_in_one_line(tmp_path):
    """A file qsgf writes says what it is; a loader given another kind names both (a train-rl
    checkpoint as a pretrained encoder, a pretrained model as a seed's checkpoint), also for
    files written before kinds were recorded (read from their keys)."""
    from qsgf.atomic import HSE_AUTOENCODER, RL_CHECKPOINT, kind_of

    rl = atomic_save({"agent": {}, "obs_dim": 3}, tmp_path / "checkpoint.pt", RL_CHECKPOINT)
    with pytest.raises(
        ValueError, match=r"^encoder.checkpoint: .*checkpoint.pt is a RL checkpoint, not a pretrained model or a pretraining"
    ):
        load_checkpoint(rl, "encoder.checkpoint", (PRETRAINED_MODEL, "pretraining checkpoint"))
    model = atomic_save({"model": {}, "config": {}}, tmp_path / "model.pt", PRETRAINED_MODEL)
    with pytest.raises(ValueError, match=r"model.pt is a pretrained model, not a RL checkpoint"):
        load_checkpoint(model, "RUN", (RL_CHECKPOINT,))
    assert load_checkpoint(model, "model", (PRETRAINED_MODEL,))["format_version"] == 1
    old = tmp_path / "old.pt"
    torch.save({"config": {"dim": 512}, "state_dict": {}}, old)  # an autoencoder of an earlier qsgf
    assert kind_of(load_checkpoint(old)) == HSE_AUTOENCODER
    with pytest.raises(ValueError, match="is a HSE autoencoder, not a pretrained model"):
        load_checkpoint(old, "encoder.checkpoint", (PRETRAINED_MODEL,))
    newer = atomic_save({"model": {}, "config": {}, "format_version": 1}, tmp_path / "newer.pt", PRETRAINED_MODEL)
    state = torch.load(newer, weights_only=True)
    torch.save({**state, "format_version": 99}, newer)
    with pytest.raises(ValueError, match="written by a newer qsgf"):
        load_checkpoint(newer, "model")
