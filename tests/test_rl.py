"""RL algorithms on small problems whose answers are known: DAPG on the point-mass reach,
the demonstration term and its decay, BCQ picking the better of two dataset actions and IQL's
policy at its advantage-weighted mean,
IRIS reaching goals from noisy demonstrations; save, kill and resume."""

import numpy as np
import pytest
import torch

from qsgf.rl import dapg
from qsgf.rl.algorithms import config_for, train_offline
from qsgf.rl.iql import expectile_loss
from qsgf.rl.offline_data import Transitions
from qsgf.rl.toy import PointMassReach, expert_action, rollouts


def success_rate(agent, episodes=20, seed=777, make_env=PointMassReach):
    env = make_env()
    wins = []
    for e in range(episodes):
        obs, _ = env.reset(seed=seed + e)
        done, ok = False, False
        while not done:
            obs, _, term, trunc, info = env.step(agent.act(obs[None])[0])
            ok, done = ok or info["success"], term or trunc
        wins.append(ok)
    return float(np.mean(wins))


def demo_arrays(episodes=20, noise=0.1):
    demos = rollouts(episodes, seed=1, noise=noise)
    return np.concatenate([d["obs"][:-1] for d in demos]), np.concatenate([d["actions"] for d in demos])


def test_toy_expert_solves_the_toy():
    class Expert:
        act = staticmethod(expert_action)

    assert success_rate(Expert()) == 1.0


def test_demo_weight_decays_geometrically():
    cfg = dapg.DAPGConfig(demo_coef=0.1, demo_decay=0.9)
    assert [round(dapg.demo_weight(cfg, k), 6) for k in (0, 1, 2, 10)] == [0.1, 0.09, 0.081, round(0.1 * 0.9**10, 6)]


class ZeroRewardReach(PointMassReach):
    """The reach without any reward: only the demonstration term can teach anything."""

    def step(self, action):
        obs, _, term, trunc, info = super().step(action)
        return obs, 0.0, term, trunc, info


def test_demonstration_term_teaches_the_demonstrated_actions(tmp_path):
    obs, act = demo_arrays()
    base = dict(total_steps=6 * 256, num_envs=1, rollout_steps=256, hidden=(32, 32), eval_every=100, eval_episodes=1, bc_epochs=0)
    nll = lambda agent: float(-agent.dist(torch.from_numpy(obs)).log_prob(torch.from_numpy(act)).sum(-1).mean().detach())
    with_demos = dapg.train(
        dapg.DAPGConfig(demo_coef=1.0, demo_decay=1.0, **base), lambda s: ZeroRewardReach(), tmp_path / "a", (obs, act), progress=False
    )
    without = dapg.train(dapg.DAPGConfig(demo_coef=0.0, **base), lambda s: ZeroRewardReach(), tmp_path / "b", (obs, act), progress=False)
    assert nll(with_demos["agent"]) < nll(without["agent"]) - 1.0


def test_dapg_solves_the_point_mass_reach(tmp_path):
    """BC warm start + PPO with the demo term: measured 0.3 success after BC, 1.0 by 12k steps."""
    obs, act = demo_arrays()
    cfg = dapg.DAPGConfig(
        total_steps=14 * 1024, num_envs=2, rollout_steps=512, hidden=(64, 64), eval_every=7, eval_episodes=20, bc_epochs=30
    )
    r = dapg.train(cfg, lambda s: PointMassReach(), tmp_path / "run", (obs, act), progress=False)
    assert r["curve"][-1]["success_rate"] >= 0.9, r["curve"]
    assert r["curve"][-1]["env_steps"] == 14 * 1024
    assert (tmp_path / "run" / "curve.csv").exists() and (tmp_path / "run" / "checkpoint.pt").exists()


def test_dapg_resumes_after_a_kill(tmp_path):
    obs, act = demo_arrays(5)
    cfg = dapg.DAPGConfig(total_steps=4 * 128, num_envs=1, rollout_steps=128, hidden=(16, 16), eval_every=2, eval_episodes=2, bc_epochs=2)
    half = dapg.DAPGConfig(**{**cfg.__dict__, "total_steps": 2 * 128})
    dapg.train(half, lambda s: PointMassReach(), tmp_path / "run", (obs, act), progress=False)  # "killed" after 2 iterations
    resumed = dapg.train(cfg, lambda s: PointMassReach(), tmp_path / "run", (obs, act), progress=False)
    assert resumed["iterations"] == 4 and resumed["env_steps"] == 4 * 128
    assert [c["iteration"] for c in resumed["curve"]] == [0, 2, 4]
    other = dapg.DAPGConfig(**{**cfg.__dict__, "lr": 1e-2})
    with pytest.raises(ValueError, match="another DAPG config"):
        dapg.train(other, lambda s: PointMassReach(), tmp_path / "run", (obs, act), progress=False)


def bandit(n=2000, seed=0):
    """One state; the dataset's actions are (0.5, 0.5) with reward 1 or (-0.5, -0.5) with
    reward 0, half each: the answer is (0.5, 0.5), behaviour cloning's mean is 0."""
    rng = np.random.default_rng(seed)
    good = rng.random(n) < 0.5
    actions = np.where(good[:, None], 0.5, -0.5) + rng.normal(0, 0.05, (n, 2))
    obs = np.zeros((n, 2), np.float32)
    return Transitions(
        obs=obs,
        actions=actions.astype(np.float32),
        rewards=good.astype(np.float32),
        next_obs=obs,
        dones=np.ones(n, np.float32),
        episode=np.arange(n),
        step=np.zeros(n, np.int64),
    )


def test_bcq_picks_the_rewarded_action(tmp_path):
    """With the BCQ paper's VAE weighting (0.5 x the KL averaged over the 4 latent dimensions,
    prior samples clipped to 0.5) the VAE keeps both modes and the critic picks the rewarded
    one. (robomimic's weight 1 on the summed KL collapses the VAE onto the actions' mean on this
    bimodal set, which BCQ then cannot leave.)"""
    cfg = config_for("bcq", {"steps": 1500, "hidden": [64, 64], "vae_hidden": [64, 64], "kl_weight": 0.5 / 4, "latent_clip": 0.5})
    r = train_offline("bcq", cfg, bandit(), tmp_path, progress=False)
    action = r["agent"].act(np.zeros((1, 2), np.float32))[0]
    assert np.all(np.abs(action - 0.5) < 0.15), action


@pytest.mark.parametrize("beta", [1.0, 1 / 3])
def test_iql_policy_is_the_advantage_weighted_mean(beta, tmp_path):
    """On the bandit Q(good) = 1, Q(bad) = 0 and V is their tau-expectile under the 50/50
    mix, V = tau (tau (1 - V) = (1 - tau) V); the policy's mean is the exp(A / beta)-weighted
    mean of the actions: 0.231 for robomimic's tau 0.9, beta 1; 0.453 for beta 1/3."""
    tau = 0.9
    w_good, w_bad = np.exp((1 - tau) / beta), np.exp(-tau / beta)
    expected = 0.5 * (w_good - w_bad) / (w_good + w_bad)
    cfg = config_for("iql", {"steps": 1500, "hidden": [64, 64], "expectile": tau, "beta": beta, "lr": 3e-4})
    r = train_offline("iql", cfg, bandit(), tmp_path, progress=False)
    action = r["agent"].act(np.zeros((1, 2), np.float32))[0]
    assert np.all(np.abs(action - expected) < 0.04), (action, expected)


def test_expectile_loss_by_hand():
    diff = torch.tensor([1.0, -2.0])
    assert float(expectile_loss(diff, 0.7)) == pytest.approx((0.7 * 1 + 0.3 * 4) / 2)


def test_iris_reaches_goals_from_noisy_demonstrations(tmp_path):
    data = Transitions.from_episodes(rollouts(60, seed=3, noise=0.3))
    cfg = config_for("iris", {"steps": 2000, "hidden": [128, 128], "vae_hidden": [128, 128], "horizon": 5, "proposals": 20})
    r = train_offline("iris", cfg, data, tmp_path, progress=False)
    assert success_rate(r["agent"]) >= 0.8


def test_offline_training_resumes_where_it_stopped(tmp_path):
    cfg = config_for("iql", {"steps": 40, "hidden": [16, 16]})
    straight = train_offline("iql", cfg, bandit(200), tmp_path / "a", progress=False, checkpoint_every=20)
    half = config_for("iql", {"steps": 20, "hidden": [16, 16]})
    train_offline("iql", half, bandit(200), tmp_path / "b", progress=False, checkpoint_every=20)
    resumed = train_offline("iql", cfg, bandit(200), tmp_path / "b", progress=False, checkpoint_every=20)
    assert resumed["resumed_from"] == 20
    for k, v in straight["agent"].agent.state_dict().items():
        torch.testing.assert_close(resumed["agent"].agent.state_dict()[k], v, msg=k)


def test_offline_training_keeps_the_policy_of_its_best_evaluation(tmp_path):
    """best.pt holds the agent as it was at the best evaluation (the earliest of equals), not
    the last one's, and resuming keeps the record."""
    rates, snapshots = iter([0.2, 0.8, 0.8, 0.5]), {}

    def evaluate(policy):
        step = 10 * (len(snapshots) + 1)
        snapshots[step] = {k: v.clone() for k, v in policy.agent.state_dict().items()}
        return {"success_rate": next(rates)}

    cfg = config_for("iql", {"steps": 40, "hidden": [16, 16]})
    r = train_offline("iql", cfg, bandit(200), tmp_path, progress=False, evaluate=evaluate, eval_every=10, checkpoint_every=10)
    assert r["best"] == {"gradient_steps": 20, "success_rate": 0.8}
    best = torch.load(tmp_path / "best.pt", weights_only=True)
    assert best["step"] == 20
    for k, v in best["agent"].items():
        torch.testing.assert_close(v, snapshots[20][k], msg=k)
    assert any(not torch.equal(v, snapshots[40][k]) for k, v in best["agent"].items())
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=True)["best"] == r["best"]


def test_evaluations_do_not_change_what_the_agent_learns(tmp_path):
    """An evaluation that draws from torch's generator (as BCQ's and IQL's rollouts do) leaves
    the training's draws as they were: evaluated every 10 steps or never, BCQ ends with the
    same weights."""

    def evaluate(policy):
        torch.rand(1000)  # what a rollout's sampling does to the global generator
        return {"success_rate": 0.0}

    cfg = config_for("bcq", {"steps": 30, "hidden": [16, 16], "vae_hidden": [16, 16]})
    plain = train_offline("bcq", cfg, bandit(200), tmp_path / "a", progress=False)
    evaluated = train_offline("bcq", cfg, bandit(200), tmp_path / "b", progress=False, evaluate=evaluate, eval_every=10)
    for k, v in plain["agent"].agent.state_dict().items():
        torch.testing.assert_close(evaluated["agent"].agent.state_dict()[k], v, msg=k)


def test_the_best_checkpoint_is_evaluated_again_on_episodes_no_evaluation_used(tmp_path):
    from qsgf.rl.algorithms import SeedRun, algorithm

    seeds = []

    class Recording(PointMassReach):
        def reset(self, *, seed=None, options=None):
            seeds.append(seed)
            return super().reset(seed=seed, options=options)

    cfg = config_for("iql", {"steps": 30, "hidden": [16, 16], "seed": 3})
    run = SeedRun(cfg, rollouts(5, seed=1), tmp_path, None, lambda s: Recording(), 4, 10, 3, False, best_episodes=6)
    final, curve = algorithm("iql").train_seed("iql", run)
    training, again = seeds[:12], seeds[12:]
    assert len(curve) == 3 and len(again) == 6 and not set(training) & set(again)
    assert final["selected"]["episodes"] == 6
    assert final["selected"]["gradient_steps"] == final["best"]["gradient_steps"]
    assert final["best"]["success_rate"] == max(c["success_rate"] for c in curve)


class StepCounter:
    """An env whose episodes last 3, 4, 5, 3, ... steps (terminating, or truncating every
    third one); the observation is the step within the episode. Records each episode's length."""

    def __init__(self, lengths: list):
        import gymnasium as gym

        self.observation_space = gym.spaces.Box(0, 100, (1,), np.float32)
        self.action_space = gym.spaces.Box(-1, 1, (1,), np.float32)
        self.lengths, self.episode = lengths, -1
        self.metadata, self.render_mode, self.spec, self.np_random = {}, None, None, np.random.default_rng(0)

    def reset(self, *, seed=None, options=None):
        self.episode, self.t = self.episode + 1, 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        end = self.t >= 3 + self.episode % 3
        if end:
            self.lengths.append(self.t)
        truncated = end and self.episode % 3 == 2
        return np.full(1, self.t, np.float32), 0.0, end and not truncated, truncated, {}

    def close(self):
        pass


def test_rollout_records_one_transition_per_step_of_each_episode():
    """Gymnasium 1.x's default autoreset spends the step after an episode's end on the reset:
    a loop unaware of it records one spurious transition per episode."""
    from qsgf.rl.state import ObservationState

    lengths = [[], []]
    envs = dapg.vector_envs([lambda i=i: StepCounter(lengths[i]) for i in range(2)])
    agent = dapg.Agent(ObservationState(1), 1, (8,), 0.0)
    obs, _ = envs.reset(seed=0)
    r = dapg.rollout(envs, agent, 40, torch.as_tensor(obs), torch.zeros(2))
    for i in range(2):
        starts = [0] + [t for t in range(40) if r["dones"][t, i] == 1]
        recorded = [b - a for a, b in zip(starts, starts[1:])]
        assert recorded == lengths[i][: len(recorded)] and len(recorded) >= 8
        # Every episode's first transition starts from the reset observation (step 0).
        assert all(r["obs"][t, i, 0] == 0 for t in starts)


_KILLED_SEED = """
import sys, time
sys.path.insert(0, {tests!r})
from test_rl import bandit
from qsgf.rl.algorithms import config_for, train_offline

cfg = config_for("bcq", {{"steps": 400, "hidden": [16, 16]}})
evaluate = lambda agent: (time.sleep(0.05), {{"success_rate": 0.0}})[1]  # slow enough to be killed mid-run
train_offline("bcq", cfg, bandit(200), {out!r}, progress=False, evaluate=evaluate, eval_every=10, checkpoint_every=10**9, checkpoint_seconds=0.0)
"""


def test_a_seed_killed_after_a_wall_time_checkpoint_resumes_to_the_uninterrupted_result(tmp_path):
    """`kill -9` of an offline seed whose evaluations are far apart (checkpoint_every larger
    than the run) after its first time-based checkpoint: the resumed run ends where an
    uninterrupted one does, weight for weight."""
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    from qsgf.atomic import load_checkpoint

    out = tmp_path / "killed"
    script = _KILLED_SEED.format(tests=str(Path(__file__).parent), out=str(out))
    proc = subprocess.Popen([sys.executable, "-c", script])
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            if (out / "checkpoint.pt").exists() and load_checkpoint(out / "checkpoint.pt")["step"] >= 50:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the run ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
    step = load_checkpoint(out / "checkpoint.pt")["step"]
    assert 50 <= step < 400
    cfg = config_for("bcq", {"steps": 400, "hidden": [16, 16]})
    evaluate = lambda agent: {"success_rate": 0.0}
    resumed = train_offline("bcq", cfg, bandit(200), out, progress=False, evaluate=evaluate, eval_every=10, checkpoint_every=10**9)
    straight = train_offline("bcq", cfg, bandit(200), tmp_path / "straight", progress=False, evaluate=evaluate, eval_every=10)
    assert resumed["resumed_from"] == step
    for k, v in straight["agent"].agent.state_dict().items():
        torch.testing.assert_close(resumed["agent"].agent.state_dict()[k], v, rtol=0, atol=0, msg=k)
