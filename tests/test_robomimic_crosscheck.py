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


def test_the_cross_check_gives_robomimic_the_learning_rate_asked_for_with_or_without_a_std_floor():
    """benches/bench_robomimic.py's `--lr` reaches every robomimic optimiser whether or not
    `--std-floor` is given (it once reached them only with it), and the low-dim keys are ours."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[1] / "benches" / "bench_robomimic.py"
    spec = importlib.util.spec_from_file_location("bench_robomimic", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    for std_floor in (None, 0.05):
        config = bench.robomimic_config("iql", "data.hdf5", 0, lr=1e-3, std_floor=std_floor)
        assert {n: config.algo.optim_params[n].learning_rate.initial for n in config.algo.optim_params} == {
            "critic": 1e-3,
            "vf": 1e-3,
            "actor": 1e-3,
        }
        assert list(config.observation.modalities.obs.low_dim) == bench.LOW_DIM_KEYS
        assert list(config.observation.modalities.obs.rgb) == []
    assert tuple(bench.robomimic_config("iql", "data.hdf5", 0, std_floor=0.05).algo.actor.net.gaussian.std_limits) == (0.05, 7.5)
    default = bench.robomimic_config("iql", "data.hdf5", 0)
    assert default.algo.optim_params.critic.learning_rate.initial == 1e-4  # robomimic's own when no --lr is given
