"""The privileged low-dimensional state and the data and evaluation around it: robosuite
without cameras gives robomimic's low-dim observation, scripted collection keeps only
successful episodes and perturbs only what the demonstrator corrects, the encoder's input cameras face the task
object, and an evaluation episode ends at its first success."""

import json

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("robosuite")

from conftest import assert_input_cameras_see  # noqa: E402
from qsgf.data import MultiViewDataset  # noqa: E402
from qsgf.data.collect import CollectConfig, collect  # noqa: E402
from qsgf.envs import make_env  # noqa: E402
from qsgf.reset_seeds import evaluation_seeds  # noqa: E402
from qsgf.rl.latent_env import rollout_success  # noqa: E402


def test_lowdim_observation_is_robomimics_and_renders_nothing():
    env = make_env("robosuite:Lift", views=0)
    try:
        obs = env.reset(seed=0)
        state = env.privileged_state()
        assert obs.rgb.shape[0] == 0 and obs.depth.shape[0] == 0 and env.camera_names == []
        expected = np.concatenate([state["robot0_eef_pos"], state["robot0_eef_quat"], state["robot0_gripper_qpos"]])
        np.testing.assert_allclose(obs.proprio, expected, rtol=0, atol=1e-6)
        assert obs.proprio.shape == (9,) and obs.extras["object"].shape == (10,)
        np.testing.assert_allclose(obs.extras["object"][:3], state["cube_pos"], atol=1e-6)
        assert env.horizon == 400  # robomimic's rollout horizon
        obs, *_ = env.step(np.zeros(7))
        assert obs.rgb.shape[0] == 0
    finally:
        env.close()


def test_horizon_defaults_to_robomimics_per_task():
    env = make_env("robosuite:Transport", views=0)
    try:
        assert env.horizon == 700
    finally:
        env.close()
    env = make_env("robosuite:Lift", views=0, horizon=50)
    try:
        assert env.horizon == 50
    finally:
        env.close()


def test_scripted_collection_keeps_successes_and_perturbs_what_the_demonstrator_corrects(tmp_path):
    out = tmp_path / "lift.h5"
    collect(
        CollectConfig(env="robosuite:Lift", out=out, episodes=3, steps=200, views=0, policy="scripted", action_noise=0.3, seed=4),
        progress=False,
    )
    with MultiViewDataset(out) as ds:
        assert len(ds) == 3
        for i in range(3):
            ep = ds.episode(i)
            # Every kept episode ends at its first success; none fails.
            assert ep["success"][-1] and not ep["success"][:-1].any()
            a = ep["actions"]
            # Lift's demonstrator holds its heading, so the noise moved its rotation commands as
            # well as its translation off their noise-free values; its gripper command stayed
            # exactly -1 or +1.
            assert set(np.unique(a[:, 6])) <= {-1.0, 1.0}
            assert np.mean(np.abs(a[:, :3]) < 0.999) > 0.3 and np.mean(np.abs(a[:, 3:6]) > 0.05) > 0.3
    # Can's demonstrator leaves the rotation alone: the noise does too.
    out = tmp_path / "can.h5"
    collect(
        CollectConfig(env="robosuite:Can", out=out, episodes=1, steps=300, views=0, policy="scripted", action_noise=0.1, seed=4),
        progress=False,
    )
    with MultiViewDataset(out) as ds:
        a = ds.episode(0)["actions"]
        assert np.all(a[:, 3:6] == 0) and set(np.unique(a[:, 6])) <= {-1.0, 1.0} and np.mean(np.abs(a[:, :3]) < 0.999) > 0.3


def test_scripted_collection_says_when_the_demonstrator_keeps_failing(tmp_path):
    with pytest.raises(RuntimeError, match="failed 2 attempts"):
        collect(
            CollectConfig(env="robosuite:Lift", out=tmp_path / "x.h5", episodes=1, steps=3, views=0, policy="scripted", max_attempts=2),
            progress=False,
        )


# Each task's object at its first frame, and the least number of its pixels seen in each of
# the encoder's two input views (ring positions 0 and 1 of the 12-view ring at 64x64): measured
# 14-41 pixels (Transport's hammer lies under the start bin's lid, so the lid is its object).
TASK_OBJECTS = {"Lift": "cube", "Can": "Can", "Square": "SquareNut", "Transport": "transport_start_bin_lid"}


@pytest.mark.parametrize("task", sorted(TASK_OBJECTS))
def test_input_cameras_see_the_task_object(task):
    assert_input_cameras_see(f"robosuite:{task}", TASK_OBJECTS[task])


class SucceedsAtStep3(gym.Env):
    """Never terminates by itself; success holds from step 3 on; horizon 10."""

    observation_space = gym.spaces.Box(-1, 1, (1,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (1,), np.float32)
    horizon = 10

    def reset(self, *, seed=None, options=None):
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        return np.zeros(1, np.float32), 1.0, False, self.t >= self.horizon, {"success": self.t >= 3}


class Zero:
    def act(self, obs):
        return np.zeros((len(obs), 1), np.float32)


def test_evaluation_ends_each_episode_at_its_first_success():
    r = rollout_success(Zero(), SucceedsAtStep3(), episodes=4, seed=0)
    assert r["success_rate"] == 1.0 and r["length"] == 3 and r["return"] == 3.0 and r["episodes"] == 4 and r["horizon"] == 10
    with pytest.raises(ValueError, match="eval.episodes"):
        rollout_success(Zero(), SucceedsAtStep3(), episodes=0, seed=0)


def test_evaluation_reports_its_episodes_and_success_so_far(capsys):
    rollout_success(Zero(), SucceedsAtStep3(), episodes=4, seed=0, progress="cell")
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines[-1].startswith("cell: evaluation: 4/4 episodes (100%)") and lines[-1].endswith("success 1.00")


def test_lowdim_runs_through_train_rl_and_eval(tmp_path, monkeypatch):
    import qsgf.rl.runner as runner
    from qsgf import config as config_io
    from qsgf.cli import main
    from qsgf.rl.config import RLConfig
    from qsgf.rl.runner import train_rl

    data = tmp_path / "lift.h5"
    collect(CollectConfig(env="robosuite:Lift", out=data, episodes=2, steps=200, views=0, policy="scripted"), progress=False)
    cfg = config_io.from_dict(
        RLConfig,
        {
            "algorithm": "iql",
            "out": str(tmp_path / "rl"),
            "dataset": str(data),
            "seeds": [0, 1],
            "encoder": {"method": "lowdim"},
            "env": {"horizon": 5},
            "eval": {"episodes": 2, "every": 4},
            "iql": {"steps": 4, "hidden": [16, 16]},
        },
    )
    loads, load = [], runner.load_scene_encoder
    monkeypatch.setattr(runner, "load_scene_encoder", lambda *a, **k: loads.append(a) or load(*a, **k))
    r = train_rl(cfg, progress=False)
    assert len(loads) == 1  # once per process: the frozen encoder serves the check and every seed
    assert r["method"] == "lowdim" and r["episodes"] == 2 and r["horizon"] == 5 and len(r["success_rates"]) == 2
    assert json.loads((tmp_path / "rl" / "results.json").read_text())["task"] == "robosuite:Lift"
    assert main(["eval", str(tmp_path / "rl" / "seed_0"), "--episodes", "1"]) == 0
    import qsgf

    policy = qsgf.load_policy(tmp_path / "rl" / "seed_0", device="cpu")  # the public API: the agent and its env
    env = policy.make_env(seed=7)
    try:
        obs, _ = env.reset(seed=7)
        assert policy.act(obs[None]).shape == (1, 7)
    finally:
        env.close()
    # The same folder takes more seeds and longer training, but neither another algorithm nor
    # another evaluation: the finished seeds would be reported under settings they were not
    # measured with.
    stored = json.loads((tmp_path / "rl" / "config.json").read_text())
    more = config_io.from_dict(RLConfig, {**stored, "seeds": [0, 1, 2]})
    assert train_rl(more, progress=False)["success_rates"][:2] == r["success_rates"]
    before = (tmp_path / "rl" / "config.json").read_text()
    for change, message in (
        ({"algorithm": "bcq"}, "another train-rl config .*algorithm"),
        ({"eval": {**stored["eval"], "episodes": 1}}, "finished with other settings \\(eval"),
    ):
        with pytest.raises(ValueError, match=message):
            train_rl(config_io.from_dict(RLConfig, {**stored, **change}), progress=False)
        assert (tmp_path / "rl" / "config.json").read_text() == before
    longer = train_rl(config_io.from_dict(RLConfig, {**stored, "iql": {**stored["iql"], "steps": 8}}), progress=False)
    for seed in (0, 1):
        final = json.loads((tmp_path / "rl" / f"seed_{seed}" / "final.json").read_text())
        assert final["settings"]["steps"] == 8 and [p["steps"] for p in final["curve"]] == [4, 8]
    assert len(longer["success_rates"]) == 2
    with pytest.raises(ValueError, match="finished with other settings \\(steps"):
        train_rl(config_io.from_dict(RLConfig, {**stored, "iql": {**stored["iql"], "steps": 4}}), progress=False)


def test_seeds_trained_side_by_side_equal_those_trained_one_after_another(tmp_path):
    """`workers = 2` trains the two seeds in processes of their own; each seed's networks,
    learning curve and final evaluation equal those of the seed trained in this process."""
    import torch

    from qsgf import config as config_io
    from qsgf.atomic import load_checkpoint
    from qsgf.rl.config import RLConfig
    from qsgf.rl.runner import train_rl

    data = tmp_path / "lift.h5"
    collect(CollectConfig(env="robosuite:Lift", out=data, episodes=2, steps=200, views=0, policy="scripted"), progress=False)
    base = {
        "algorithm": "bcq",
        "dataset": str(data),
        "seeds": [0, 1],
        "encoder": {"method": "lowdim"},
        "env": {"horizon": 5},
        "eval": {"episodes": 2, "every": 6},
        "bcq": {"steps": 6, "hidden": [16, 16], "vae_hidden": [16, 16]},
    }
    one = train_rl(config_io.from_dict(RLConfig, {**base, "out": str(tmp_path / "one")}), progress=False)
    two = train_rl(config_io.from_dict(RLConfig, {**base, "out": str(tmp_path / "two"), "workers": 2}), progress=False)
    assert one["success_rates"] == two["success_rates"]

    def tensors(tree, prefix=""):
        if isinstance(tree, torch.Tensor):
            yield prefix, tree
        elif isinstance(tree, dict):
            for k, v in tree.items():
                yield from tensors(v, f"{prefix}/{k}")

    def measured(run):
        """final.json without its wall times, which no two runs share."""
        record = json.loads((run / "final.json").read_text())
        del record["wall_s"]
        return record

    for seed in (0, 1):
        a, b = measured(tmp_path / "one" / f"seed_{seed}"), measured(tmp_path / "two" / f"seed_{seed}")
        assert a == b and a["final"]["reset_seeds"] == evaluation_seeds(seed, 2)
        weights_a = dict(tensors(load_checkpoint(tmp_path / "one" / f"seed_{seed}" / "checkpoint.pt", "run")))
        weights_b = dict(tensors(load_checkpoint(tmp_path / "two" / f"seed_{seed}" / "checkpoint.pt", "run")))
        assert len(weights_a) > 10 and weights_a.keys() == weights_b.keys()
        for k in weights_a:
            assert torch.equal(weights_a[k], weights_b[k]), f"seed {seed}: {k}"
    # The seeds differ from each other: the comparison is not of two copies of one network.
    s0 = dict(tensors(load_checkpoint(tmp_path / "one" / "seed_0" / "checkpoint.pt", "run")))
    s1 = dict(tensors(load_checkpoint(tmp_path / "one" / "seed_1" / "checkpoint.pt", "run")))
    assert any(not torch.equal(s0[k], s1[k]) for k in s0 if s0[k].dtype.is_floating_point)


def test_a_lowdim_collection_renders_again_with_cameras(tmp_path):
    """The same episodes seen by the encoders' input cameras: images from the stored states,
    actions and low-dim state unchanged."""
    from qsgf.data.robomimic_export import rerender_dataset

    lowdim = tmp_path / "lowdim.h5"
    collect(CollectConfig(env="robosuite:Lift", out=lowdim, episodes=1, steps=200, views=0, policy="scripted"), progress=False)
    seen = rerender_dataset(lowdim, tmp_path / "seen.h5", views=12, ring_subset=[0, 1], width=32, height=32, progress=False)
    with MultiViewDataset(lowdim) as a, MultiViewDataset(seen) as b:
        ea, eb = a.episode(0), b.episode(0)
        assert b.attrs["cameras"] == ["ring0", "ring1"] and eb["rgb"].shape[1:] == (2, 32, 32, 3)
        for k in ("actions", "rewards", "success", "states"):
            np.testing.assert_array_equal(ea[k], eb[k])
        np.testing.assert_allclose(eb["object"], ea["object"], atol=1e-6)
        np.testing.assert_allclose(eb["proprio"], ea["proprio"], atol=1e-6)
        ids = [i for i, (obj, _) in b.segmentation_table.items() if obj == "cube"]
        assert np.isin(eb["segmentation"][0], ids).any()
    with pytest.raises(ValueError, match="is the source"):
        rerender_dataset(lowdim, lowdim, views=12)


class NoisyExpert:
    """The toy's expert with torch-drawn action noise, as BCQ's sampled actions draw."""

    def act(self, obs):
        import torch

        from qsgf.rl.toy import expert_action

        return expert_action(obs) * 0.3 + torch.randn(len(obs), 2).numpy()


def noisy_expert_and_reach():
    from qsgf.rl.toy import PointMassReach

    return NoisyExpert(), PointMassReach(horizon=12)


def test_an_evaluation_episode_is_the_same_in_any_order_and_in_worker_processes(tmp_path, capsys):
    """A policy's draws come from a generator seeded by the episode's reset seed, so that
    episodes run in another order, or split across worker processes, are the same episodes
    with the same results; the caller's generator is left as it was."""
    import torch

    from qsgf.rl.latent_env import rollout_episodes, rollout_success, rollout_success_in_workers

    policy, env = noisy_expert_and_reach()
    seeds = evaluation_seeds(5, 5)
    forward = rollout_episodes(policy, env, seeds)
    assert rollout_episodes(policy, env, seeds[::-1])[::-1] == forward
    assert len({ret for _, ret, _ in forward}) == 5  # five different episodes, each its own
    before = torch.random.get_rng_state()
    one = rollout_success(policy, env, 5, 5)
    assert torch.equal(torch.random.get_rng_state(), before)
    assert one["return"] == float(np.mean([o[1] for o in forward])) and one["reset_seeds"] == seeds
    assert rollout_success_in_workers((noisy_expert_and_reach, ()), 5, 5, workers=2) == one
    # `qsgf eval --workers 2` of a BCQ seed: the same summary as one process.
    from qsgf import config as config_io
    from qsgf.cli import main
    from qsgf.rl.config import RLConfig
    from qsgf.rl.policy import evaluate_checkpoint
    from qsgf.rl.runner import train_rl

    data = tmp_path / "lift.h5"
    collect(CollectConfig(env="robosuite:Lift", out=data, episodes=2, steps=200, views=0, policy="scripted"), progress=False)
    cfg = {
        "algorithm": "bcq",
        "out": str(tmp_path / "rl"),
        "dataset": str(data),
        "encoder": {"method": "lowdim"},
        "env": {"horizon": 6},
        "eval": {"episodes": 1, "every": 4},
        "bcq": {"steps": 4, "hidden": [16], "vae_hidden": [16]},
    }
    train_rl(config_io.from_dict(RLConfig, cfg), progress=False)
    seed_dir = tmp_path / "rl" / "seed_0"
    assert evaluate_checkpoint(seed_dir, 3, 5, "cpu", workers=2) == evaluate_checkpoint(seed_dir, 3, 5, "cpu")
    assert main(["eval", str(seed_dir), "--episodes", "2", "--workers", "2", "--video", str(tmp_path / "v.gif")]) == 2
    assert main(["eval", str(seed_dir), "--episodes", "1", "--video", str(tmp_path / "v.gif"), "--video-episodes", "5"]) == 2
    assert "--video-episodes: 5 episodes in the GIF, but --episodes rolls out 1" in capsys.readouterr().err
    assert not (tmp_path / "v.gif").exists()
