"""Dataset files: round trip, atomic finalisation, resume, and clear errors."""

import json

import numpy as np
import pytest

from qsgf.data import DatasetError, DatasetWriter, MultiViewDataset

META = {
    "env_id": "test:Toy",
    "seed": 0,
    "cameras": ["a", "b"],
    "width": 4,
    "height": 3,
    "segmentation_table": {"0": ["background", "background"], "1": ["cube", "cube_main"]},
    "versions": {},
}


def episode(steps=3, seed=0):
    r = np.random.default_rng(seed)
    n = steps + 1
    return {
        "rgb": r.integers(0, 255, (n, 2, 3, 4, 3), dtype=np.uint8),
        "depth": r.random((n, 2, 3, 4), dtype=np.float32),
        "K": np.tile(np.eye(3), (n, 2, 1, 1)),
        "cam2world": np.tile(np.eye(4), (n, 2, 1, 1)),
        "segmentation": r.integers(0, 2, (n, 2, 3, 4), dtype=np.int32),
        "proprio": r.random((n, 5), dtype=np.float32),
        "actions": r.random((steps, 7), dtype=np.float32),
        "rewards": r.random(steps, dtype=np.float32),
        "terminated": np.zeros(steps, bool),
        "truncated": np.eye(1, steps, steps - 1, dtype=bool)[0],
        "success": np.zeros(steps, bool),
    }


def test_round_trip(tmp_path):
    out = tmp_path / "d.h5"
    w = DatasetWriter(out, META)
    eps = [episode(3, i) for i in range(3)]
    for i, e in enumerate(eps):
        w.write_episode(i, e)
    assert not out.exists(), "the final file appears only when complete"
    w.finalize(3)
    assert not (tmp_path / "d.h5.partial").exists()
    with MultiViewDataset(out) as ds:
        assert len(ds) == 3 and ds.steps() == 9
        assert ds.attrs["cameras"] == ["a", "b"] and ds.segmentation_table[1] == ("cube", "cube_main")
        for i, e in enumerate(eps):
            got = ds.episode(i)
            for k, v in e.items():
                np.testing.assert_array_equal(got[k], v)


def test_interrupted_collection_keeps_finished_episodes(tmp_path):
    out = tmp_path / "d.h5"
    w = DatasetWriter(out, META)
    w.write_episode(0, episode(2, 0))
    w.write_episode(1, episode(2, 1))
    del w  # the process dies here
    (tmp_path / "d.h5.partial" / "ep_000002.npz.123.tmp").write_bytes(b"half-written")
    again = DatasetWriter(out, META)
    assert again.completed() == [0, 1]
    with pytest.raises(DatasetError, match="expected 0..2"):
        again.finalize(3)
    with pytest.raises(DatasetError, match="interrupted collection"):
        MultiViewDataset(out)
    again.write_episode(2, episode(2, 2))
    again.finalize(3)
    with MultiViewDataset(out) as ds:
        np.testing.assert_array_equal(ds.episode(1)["rgb"], episode(2, 1)["rgb"])


def test_resume_with_other_settings_is_refused(tmp_path):
    DatasetWriter(tmp_path / "d.h5", META).write_episode(0, episode())
    with pytest.raises(ValueError, match="different settings \\(seed\\)"):
        DatasetWriter(tmp_path / "d.h5", {**META, "seed": 1})


def test_existing_output_needs_overwrite(tmp_path):
    out = tmp_path / "d.h5"
    w = DatasetWriter(out, META)
    w.write_episode(0, episode())
    w.finalize(1)
    with pytest.raises(FileExistsError, match="--overwrite"):
        DatasetWriter(out, META)
    DatasetWriter(out, META, overwrite=True)


def test_bad_episode_rejected(tmp_path):
    w = DatasetWriter(tmp_path / "d.h5", META)
    e = episode(3)
    e["actions"] = e["actions"][:2]
    with pytest.raises(ValueError, match="needs 3 observations|actions"):
        w.write_episode(0, e)
    e = episode(3)
    del e["depth"]
    with pytest.raises(ValueError, match="missing"):
        w.write_episode(0, e)


def test_corrupted_and_foreign_files(tmp_path):
    out = tmp_path / "d.h5"
    w = DatasetWriter(out, META)
    w.write_episode(0, episode())
    w.finalize(1)
    data = out.read_bytes()
    (tmp_path / "cut.h5").write_bytes(data[: len(data) // 3])
    with pytest.raises(DatasetError, match="truncated or corrupted"):
        MultiViewDataset(tmp_path / "cut.h5")
    import h5py

    with h5py.File(tmp_path / "other.h5", "w") as f:
        f.attrs["format"] = "something-else"
    with pytest.raises(DatasetError, match="not a qsgf-multiview-1 dataset"):
        MultiViewDataset(tmp_path / "other.h5")
    with pytest.raises(DatasetError, match="no dataset"):
        MultiViewDataset(tmp_path / "missing.h5")


def test_unwritable_output(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")  # a regular file where the output folder should be
    with pytest.raises(PermissionError, match="cannot write"):
        DatasetWriter(blocker / "d.h5", META)


def test_robomimic_export_layout(tmp_path):
    import h5py

    from qsgf.data.robomimic_export import export_robomimic

    meta = {**META, "env_id": "robosuite:Lift"}
    w = DatasetWriter(tmp_path / "lift.h5", meta)
    eps = [episode(3, i) for i in range(4)]
    for i, e in enumerate(eps):
        e["states"] = np.random.default_rng(i).random((4, 9))
        e["proprio"] = np.random.default_rng(10 + i).random((4, 9), dtype=np.float32)  # robosuite's: eef pos, eef quat, gripper qpos
        w.write_episode(i, e)
    w.finalize(4)
    out = export_robomimic(tmp_path / "lift.h5", tmp_path / "lift_robomimic.hdf5", valid_fraction=0.25)
    with h5py.File(out) as f:
        data = f["data"]
        assert data.attrs["total"] == 12 and json.loads(data.attrs["env_args"])["env_name"] == "Lift"
        demo = data["demo_2"]
        assert demo.attrs["num_samples"] == 3
        np.testing.assert_array_equal(demo["obs/a_image"][()], eps[2]["rgb"][:3, 0])
        np.testing.assert_array_equal(demo["next_obs/b_image"][()], eps[2]["rgb"][1:, 1])
        assert demo["obs/a_depth"].shape == (3, 3, 4, 1)
        np.testing.assert_array_equal(demo["actions"][()], eps[2]["actions"])
        # robomimic's low-dim keys, cut from the proprioception in robosuite's order
        np.testing.assert_array_equal(demo["obs/robot0_eef_pos"][()], eps[2]["proprio"][:3, 0:3])
        np.testing.assert_array_equal(demo["obs/robot0_eef_quat"][()], eps[2]["proprio"][:3, 3:7])
        np.testing.assert_array_equal(demo["next_obs/robot0_gripper_qpos"][()], eps[2]["proprio"][1:, 7:9])
        assert demo["dones"][()].tolist() == [0, 0, 1] and demo["states"].shape == (3, 9)
        assert [n.decode() for n in f["mask/valid"][()]] == ["demo_3"]
    other = DatasetWriter(tmp_path / "ms.h5", {**META, "env_id": "maniskill:StackCube"})
    other.write_episode(0, episode())
    other.finalize(1)
    with pytest.raises(DatasetError, match="robosuite datasets"):
        export_robomimic(tmp_path / "ms.h5", tmp_path / "x.hdf5")
    # Neither the source nor an existing export is replaced unless asked.
    source_bytes, out_bytes = (tmp_path / "lift.h5").read_bytes(), out.read_bytes()
    with pytest.raises(ValueError, match="is the source dataset itself"):
        export_robomimic(tmp_path / "lift.h5", tmp_path / "lift.h5", overwrite=True)
    with pytest.raises(FileExistsError, match="--overwrite"):
        export_robomimic(tmp_path / "lift.h5", out)
    assert (tmp_path / "lift.h5").read_bytes() == source_bytes and out.read_bytes() == out_bytes
    export_robomimic(tmp_path / "lift.h5", out, valid_fraction=0.25, overwrite=True)
