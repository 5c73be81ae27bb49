"""Evaluation never starts where training started: collection and evaluation reset seeds come
from disjoint ranges, datasets record theirs, and every evaluation checks its seeds against
the training data's before it rolls anything out."""

import json

import numpy as np
import pytest

from qsgf.data import MultiViewDataset
from qsgf.data.dataset import DatasetWriter, check_disjoint
from qsgf.reset_seeds import COLLECTION_END, EVALUATION_START, check_collection_seed, evaluation_seeds
from synthetic_data import blank_episode


def test_evaluation_streams_are_disjoint_from_collection_and_from_each_other():
    seen = set()
    for stream in ("eval", "selected"):
        for rl_seed in (0, 1, 2, 4_999):
            seeds = evaluation_seeds(rl_seed, 1_000, stream)
            assert min(seeds) >= EVALUATION_START >= COLLECTION_END and max(seeds) < 2**32
            assert not seen & set(seeds)
            seen |= set(seeds)
    with pytest.raises(ValueError, match="seed: an RL seed is 0..4999"):
        evaluation_seeds(5_000, 10)
    with pytest.raises(ValueError, match="stream must be one of"):
        evaluation_seeds(0, 10, "test")
    with pytest.raises(ValueError, match="smaller --seed"):
        check_collection_seed(COLLECTION_END)


def _dataset(path, reset_seeds):
    writer = DatasetWriter(path, {"env_id": "robosuite:Lift", "seed": 0, "cameras": [], "width": 8, "height": 8})
    for i, seed in enumerate(reset_seeds):
        episode = blank_episode(3, 0, 8, 8)
        if seed is None:
            del episode["reset_seed"]
        else:
            episode["reset_seed"] = np.int64(seed)
        writer.write_episode(i, episode)
    return writer.finalize(len(reset_seeds))


def test_an_overlap_with_the_training_data_is_refused_in_one_line(tmp_path):
    clean = _dataset(tmp_path / "clean.h5", [3, 100_003, -1])
    check_disjoint(evaluation_seeds(0, 50), clean)
    leaky = _dataset(tmp_path / "leaky.h5", [5, evaluation_seeds(1, 50)[7]])
    with pytest.raises(ValueError, match=r"^evaluation: 1 of its 50 reset seeds .* training dataset") as err:
        check_disjoint(evaluation_seeds(1, 50), leaky)
    assert "\n" not in str(err.value)
    old = _dataset(tmp_path / "old.h5", [3, None])
    with MultiViewDataset(old) as ds:
        assert ds.reset_seeds() is None
    with pytest.raises(ValueError, match="does not record its episodes' reset seeds"):
        check_disjoint(evaluation_seeds(0, 5), old)


def test_train_rl_refuses_a_dataset_without_reset_seeds_before_writing(tmp_path):
    from qsgf.rl.config import RLConfig
    from qsgf.rl.runner import train_rl

    old = _dataset(tmp_path / "old.h5", [0, None])
    out = tmp_path / "rl"
    cfg = RLConfig(dataset=str(old), out=str(out))
    cfg.encoder.method = "lowdim"
    with pytest.raises(ValueError, match="does not record its episodes' reset seeds"):
        train_rl(cfg, progress=False)
    assert not out.exists()


robosuite = pytest.importorskip("robosuite")


def test_collected_reset_seeds_are_recorded_and_evaluation_starts_from_other_states(tmp_path):
    """The quickstart's case: RL data collected with seed 1 (episode k from 100 003 + k)
    evaluated by RL seed 0. The initial cube positions of the evaluation's episodes, read from
    the simulator, are none of the dataset's."""
    from qsgf.data.collect import CollectConfig, collect
    from qsgf.envs import make_env
    from qsgf.rl.latent_env import rollout_success

    out = tmp_path / "lift.h5"
    collect(CollectConfig(env="robosuite:Lift", out=out, episodes=12, steps=1, views=0, policy="random", seed=1), progress=False)
    with MultiViewDataset(out) as ds:
        assert ds.reset_seeds() == [100_003 + k for k in range(12)]
        starts = np.stack([ds.episode(i)["object"][0, :3] for i in range(len(ds))])

    class Recorder:
        """A one-step env that records the cube's initial position after each reset."""

        horizon = 1

        def __init__(self):
            self.env, self.cubes, self.seeds = make_env("robosuite:Lift", views=0), [], []

        def reset(self, seed=None):
            self.seeds.append(seed)
            self.cubes.append(self.env.reset(seed=seed).extras["object"][:3])
            return np.zeros(1, np.float32), {}

        def step(self, action):
            return np.zeros(1, np.float32), 0.0, False, True, {"success": False}

    class Zero:
        def act(self, obs):
            return np.zeros((len(obs), 7), np.float32)

    rec = Recorder()
    try:
        r = rollout_success(Zero(), rec, episodes=12, seed=0)
    finally:
        rec.env.close()
    assert r["reset_seeds"] == rec.seeds == evaluation_seeds(0, 12)
    check_disjoint(r["reset_seeds"], out)
    gaps = np.linalg.norm(np.stack(rec.cubes)[:, None] - starts[None], axis=-1)
    assert gaps.min() > 1e-6, json.dumps(gaps.min(1).tolist())
