"""robomimic 0.3's own IQL beside ours on a problem with a hand-computed answer (the bandit of
test_rl: Q(good) = 1, Q(bad) = 0, V their tau-expectile, the policy's mean the exp(A / beta)-
weighted mean of the two actions): both reach it with the same hyperparameters. The full
cross-check on robosuite data is benches/bench_robomimic.py."""

import numpy as np
import pytest
import torch

pytest.importorskip("robomimic")

from test_rl import bandit  # noqa: E402


def robomimic_iql_mean(data, steps: int, lr: float, tau: float, beta: float) -> np.ndarray:
    from robomimic.algo import algo_factory
    from robomimic.config import config_factory
    from robomimic.utils import obs_utils

    config = config_factory("iql")
    with config.values_unlocked():
        config.observation.modalities.obs.low_dim = ["object"]
        config.algo.vf_quantile = tau
        config.algo.adv.beta = beta
        config.algo.actor.layer_dims = config.algo.critic.layer_dims = (64, 64)
        for net in ("critic", "vf", "actor"):
            config.algo.optim_params[net].learning_rate.initial = lr
    obs_utils.initialize_obs_utils_with_config(config)
    torch.manual_seed(0)
    model = algo_factory("iql", config, obs_key_shapes={"object": (2,)}, ac_dim=2, device=torch.device("cpu"))
    rng = np.random.default_rng(0)
    for _ in range(steps):
        i = rng.integers(0, len(data), 100)
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a))
        model.train_on_batch(
            {
                "obs": {"object": t(data.obs[i])},
                "next_obs": {"object": t(data.next_obs[i])},
                "goal_obs": None,
                "actions": t(data.actions[i]),
                "rewards": t(data.rewards[i]),
                "dones": t(data.dones[i]),
            },
            epoch=1,
            validate=False,
        )
    model.set_eval()
    with torch.no_grad():
        return model.get_action({"object": torch.zeros(1, 2)})[0].numpy()


def test_robomimic_and_qsgf_iql_reach_the_same_advantage_weighted_mean(tmp_path):
    from qsgf.rl.algorithms import config_for, train_offline

    tau, beta, lr, steps = 0.9, 1.0, 3e-4, 1500
    w_good, w_bad = np.exp((1 - tau) / beta), np.exp(-tau / beta)
    expected = 0.5 * (w_good - w_bad) / (w_good + w_bad)  # 0.231
    data = bandit()
    theirs = robomimic_iql_mean(data, steps, lr, tau, beta)
    cfg = config_for("iql", {"steps": steps, "hidden": [64, 64], "expectile": tau, "beta": beta, "lr": lr})
    ours = train_offline("iql", cfg, data, tmp_path, progress=False)["agent"].act(np.zeros((1, 2), np.float32))[0]
    assert np.all(np.abs(theirs - expected) < 0.05), (theirs, expected)
    assert np.all(np.abs(ours - expected) < 0.05), (ours, expected)
