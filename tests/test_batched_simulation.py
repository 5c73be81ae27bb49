"""Envs simulated together (qsgf.rl.latent_env.LatentVectorEnv, DAPG's `dapg.simulation`): on
this CPU-only machine ManiSkill's batched path simulates one env, which must see exactly what
the one-env adapter sees; the evaluation over a vector env counts each env's own episodes."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from qsgf.rl.latent_env import LatentVectorEnv, latent_env, rollout_success


class ViewSummary:
    """A stand-in scene encoder of the two input cameras whose input keeps every array the
    cameras give: rgb and depth means per view, K and cam2world whole."""

    ring_views, input_views = 2, [0, 1]
    input_dim = 2 * (2 + 9 + 16)

    def prepare_steps(self, steps):
        parts = [
            torch.as_tensor(steps["rgb"]).float().mean((2, 3, 4)),
            torch.as_tensor(steps["depth"]).float().mean((2, 3)),
            torch.as_tensor(steps["K"]).flatten(1).float(),
            torch.as_tensor(steps["cam2world"]).flatten(1).float(),
        ]
        return torch.cat(parts, 1).numpy()


def test_batched_simulation_sees_what_the_adapter_sees():
    pytest.importorskip("mani_skill")
    horizon, steps = 4, 6
    one = latent_env("maniskill:StackCube", ViewSummary(), 32, 32, seed=3, horizon=horizon)
    together = LatentVectorEnv("maniskill:StackCube", ViewSummary(), 1, 32, 32, device="cpu", seed=3, horizon=horizon)
    try:
        assert together.single_observation_space.shape == one.observation_space.shape
        a, _ = one.reset(seed=5)
        b, _ = together.reset(seed=5)
        np.testing.assert_allclose(b[0], a, rtol=1e-6, atol=1e-6)
        rng = np.random.default_rng(0)
        for t in range(1, steps + 1):
            action = rng.uniform(-1, 1, one.action_space.shape).astype(np.float32)
            a, ra, term_a, trunc_a, info_a = one.step(action)
            b, rb, term_b, trunc_b, info_b = together.step(action[None])
            assert rb.shape == (1,) and rb[0] == pytest.approx(ra, abs=1e-6) and bool(term_b[0]) == term_a
            assert bool(trunc_b[0]) == trunc_a == (t == horizon) and bool(info_b["success"][0]) == info_a["success"]
            if t == horizon:
                # Same-step autoreset: the episode's last observation in info, the next one's first returned.
                np.testing.assert_allclose(info_b["final_obs"][0], a, rtol=1e-6, atol=1e-6)
                assert info_b["_final_obs"].tolist() == [True]
                assert not np.allclose(b[0], a)
                a, _ = one.reset(seed=None)  # the one-env adapter restarts from its own generator: the two part here
                break
            np.testing.assert_allclose(b[0], a, rtol=1e-6, atol=1e-6)
        assert int(together._steps[0]) == 0
    finally:
        one.close()
        together.close()


def test_batched_simulation_refuses_what_it_cannot_simulate():
    pytest.importorskip("mani_skill")
    with pytest.raises(ValueError, match="maniskill tasks only"):
        LatentVectorEnv("robosuite:Lift", ViewSummary(), 1, 32, 32)
    with pytest.raises(ValueError, match="num_envs = 2 needs ManiSkill's GPU simulation"):
        LatentVectorEnv("maniskill:StackCube", ViewSummary(), 2, 32, 32, device="cpu")


def test_dapg_simulation_setting_is_resolved_and_checked():
    from qsgf import config as config_io
    from qsgf.rl.config import RLConfig
    from qsgf.rl.runner import batched_simulation

    def cfg(**dapg):
        return config_io.from_dict(RLConfig, {"algorithm": "dapg", "env": {"id": "maniskill:StackCube"}, "dapg": dapg})

    cpu, cuda = torch.device("cpu"), torch.device("cuda", 0)  # only the type is read: no GPU is needed
    assert not batched_simulation(cfg(), cpu) and batched_simulation(cfg(), cuda)
    assert not batched_simulation(cfg(simulation="per-env"), cuda)
    assert batched_simulation(cfg(simulation="batched", num_envs=1), cpu)
    assert batched_simulation(cfg(simulation="batched", num_envs=256), cuda)
    with pytest.raises(ValueError, match=r"dapg.simulation: .*dapg.num_envs = 2"):
        batched_simulation(cfg(simulation="batched", num_envs=2), cpu)
    lift = config_io.from_dict(RLConfig, {"algorithm": "dapg", "env": {"id": "robosuite:Lift"}, "dapg": {"simulation": "batched"}})
    with pytest.raises(ValueError, match="dapg.simulation: .*not a ManiSkill task"):
        batched_simulation(lift, cuda)
    assert not batched_simulation(config_io.from_dict(RLConfig, {"algorithm": "bcq", "env": {"id": "maniskill:StackCube"}}), cuda)
    with pytest.raises(ValueError, match="dapg.simulation must be one of"):
        cfg(simulation="gpu")


def test_dapg_trains_and_resumes_on_batched_simulation(tmp_path):
    pytest.importorskip("mani_skill")
    from qsgf import config as config_io
    from qsgf.data.collect import CollectConfig, collect
    from qsgf.rl.config import RLConfig
    from qsgf.rl.runner import train_rl

    data = collect(CollectConfig(env="maniskill:StackCube", out=tmp_path / "d.h5", episodes=1, steps=4, views=0), progress=False)["path"]
    base = {
        "algorithm": "dapg",
        "device": "cpu",
        "out": str(tmp_path / "rl"),
        "dataset": str(data),
        "encoder": {"method": "lowdim"},
        "env": {"id": "maniskill:StackCube", "horizon": 5},
        "eval": {"episodes": 2},
        "dapg": {
            "simulation": "batched",
            "num_envs": 1,
            "rollout_steps": 6,
            "total_steps": 6,
            "minibatches": 1,
            "hidden": [8],
            "bc_epochs": 1,
            "eval_episodes": 1,
        },
    }
    r = train_rl(config_io.from_dict(RLConfig, base), progress=False)
    assert r["episodes"] == 2 and r["horizon"] == 5 and 0.0 <= r["mean"] <= 1.0
    curve = json.loads((tmp_path / "rl" / "seed_0" / "final.json").read_text())["curve"]
    assert [c["steps"] for c in curve] == [0, 6]
    # The same run continues on the one-env path: how its envs are simulated is not its identity.
    longer = {**base, "dapg": {**base["dapg"], "simulation": "per-env", "total_steps": 12}}
    train_rl(config_io.from_dict(RLConfig, longer), progress=False)
    curve = json.loads((tmp_path / "rl" / "seed_0" / "final.json").read_text())["curve"]
    assert [c["steps"] for c in curve] == [0, 6, 12]


class Fixed(gym.Env):
    """Env i of a vector env: env 0's episodes all fail at the horizon of 10 steps, env 1's all
    succeed at their second step."""

    observation_space = gym.spaces.Box(-1, 1, (1,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (1,), np.float32)

    def __init__(self, index):
        self.index, self.t = index, 0

    def reset(self, *, seed=None, options=None):
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        success = self.index == 1 and self.t == 2
        return np.zeros(1, np.float32), 1.0, success, self.t >= 10, {"success": success}


class Zero:
    def act(self, obs):
        return np.zeros((len(obs), 1), np.float32)


def test_vector_evaluation_counts_each_envs_share_of_episodes():
    """A loop that counted the first episodes to finish would count env 1's four quick successes
    before env 0's first failure ends (1.0); each env's own two episodes give 0.5."""
    envs = gym.vector.SyncVectorEnv([lambda i=i: Fixed(i) for i in range(2)], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    r = rollout_success(Zero(), envs, episodes=4, seed=0)
    assert r["success_rate"] == 0.5 and r["episodes"] == 4
    assert r["length"] == (10 + 10 + 2 + 2) / 4 and r["return"] == (10 + 10 + 2 + 2) / 4
    assert rollout_success(Zero(), envs, episodes=3, seed=0)["success_rate"] == pytest.approx(1 / 3)
