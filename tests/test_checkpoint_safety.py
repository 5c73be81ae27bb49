"""Checkpoints from elsewhere are read without running what they contain."""

from __future__ import annotations

import os

import pytest
import torch

from qsgf.atomic import atomic_save, load_checkpoint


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
    path = atomic_save(state, tmp_path / "ck.pt")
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
