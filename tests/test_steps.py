"""qsgf.data.steps.StepDataset: every (episode, step) of a dataset file once, its arrays equal
to the episode's, read through a DataLoader's two worker processes as in one."""

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from qsgf.data.dataset import MultiViewDataset
from qsgf.data.steps import StepDataset
from synthetic_data import write_tabletop_dataset


def test_steps_are_the_episodes_arrays_in_order(tmp_path):
    path, _ = write_tabletop_dataset(tmp_path / "d.h5", episodes=3, steps=2, views=2, size=16)
    steps = StepDataset(path, keys=("rgb", "proprio"), next_observation=True)
    with MultiViewDataset(path) as ds:
        episodes = [ds.episode(i) for i in range(len(ds))]
    expected = [(e, t) for e, ep in enumerate(episodes) for t in range(len(ep["actions"]))]
    assert len(steps) == len(expected) == 6
    assert [steps.locate(i) for i in range(len(steps))] == expected and steps.locate(-1) == expected[-1]
    for i, (e, t) in enumerate(expected):
        item = steps[i]
        np.testing.assert_array_equal(item["rgb"], episodes[e]["rgb"][t])
        np.testing.assert_array_equal(item["next_rgb"], episodes[e]["rgb"][t + 1])
        np.testing.assert_array_equal(item["action"], episodes[e]["actions"][t])
        assert item["reward"] == episodes[e]["rewards"][t] and set(item) == {
            "rgb",
            "proprio",
            "next_rgb",
            "next_proprio",
            "action",
            "reward",
            "success",
        }
    with pytest.raises(IndexError, match="out of range for 6 steps"):
        steps[6]
    with pytest.raises(ValueError, match=r"keys: \['colour'\]"):
        StepDataset(path, keys=("colour",))


def test_the_dataset_file_is_indexed_by_episode_and_step(tmp_path):
    """MultiViewDataset[e, t] is StepDataset's item of (e, t) with every array the file holds."""
    path, _ = write_tabletop_dataset(tmp_path / "d.h5", episodes=2, steps=3, views=2, size=16)
    steps = StepDataset(path)
    with MultiViewDataset(path) as ds:
        for i in range(len(steps)):
            e, t = steps.locate(i)
            item, expected = ds[e, t], steps[i]
            assert item.keys() == expected.keys() and {"rgb", "depth", "K", "cam2world", "action", "reward"} <= set(item)
            assert all(np.array_equal(item[k], expected[k]) for k in item)
        np.testing.assert_array_equal(ds[1, -1]["action"], ds.episode(1)["actions"][-1])
        with pytest.raises(IndexError, match="step 3 is out of range for the 3 steps of episode 0"):
            ds[0, 3]  # the last observation has no action: it is no step
        with pytest.raises(IndexError, match="episode 2 is out of range for 2 episodes"):
            ds[2, 0]
        with pytest.raises(TypeError, match=r"indexed by \(episode, step\)"):
            ds[0]


def test_a_dataloader_with_two_workers_reads_what_one_process_reads(tmp_path):
    path, _ = write_tabletop_dataset(tmp_path / "d.h5", episodes=3, steps=2, views=2, size=16)
    steps = StepDataset(path)
    steps[0]  # the parent's handle is open before the workers fork
    alone = list(DataLoader(steps, batch_size=4))
    workers = list(DataLoader(steps, batch_size=4, num_workers=2))
    assert len(alone) == len(workers) == 2 and alone[0]["rgb"].shape == (4, 2, 16, 16, 3)
    for a, b in zip(alone, workers):
        assert a.keys() == b.keys()
        for k in a:
            torch.testing.assert_close(a[k], b[k])
