"""Cross-check against robomimic 0.3's own algorithms: the same low-dimensional dataset (a qsgf
dataset exported to robomimic's layout), the same hyperparameters (robomimic's defaults, which
qsgf.rl.bcq / qsgf.rl.iql take) and budget, the same evaluation (our robosuite adapter without
cameras: 50 episodes at robomimic's horizon, each ending at its first success). robomimic's
env wrapper imports mujoco_py, which does not install beside robosuite 1.5, so its policies are
rolled out through our adapter with robomimic's observation keys.

    python benches/bench_robomimic.py DATASET [--algorithms bc bcq iql] [--steps 20000] [--seeds 0 1 2] [--lr 1e-3]

`--speed` only times one gradient step of each side on the same batch and network sizes
(benches/bench_rl.py does too, into RESULTS-rl.md).
Needs robomimic 0.3.0 (`pip install --no-deps robomimic==0.3.0`: its egl_probe dependency
builds only with cmake and is used by its env wrapper alone). Writes benches/RESULTS-robomimic.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import torch

LOW_DIM_KEYS = ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object"]


def robomimic_config(algo: str, data: str, seed: int, lr: float | None = None, normalize: bool = False, std_floor: float | None = None):
    """robomimic's default config of `algo` for low-dim data on `data` (every network's learning
    rate `lr` if given; observations standardised by the dataset's mean and std if `normalize`,
    robomimic's `hdf5_normalize_obs`, as qsgf's agents always do; the Gaussian actor's std
    clamped from below at `std_floor` if given, robomimic's default 0.007)."""
    from robomimic.config import config_factory

    config = config_factory(algo)
    with config.values_unlocked():
        config.train.data = data
        config.train.seed = seed
        config.train.batch_size = 100
        config.train.hdf5_normalize_obs = normalize
        config.observation.modalities.obs.low_dim = LOW_DIM_KEYS
        config.observation.modalities.obs.rgb = []
        if lr is not None:
            for net in config.algo.optim_params:
                config.algo.optim_params[net].learning_rate.initial = lr
    if std_floor is not None:
        with config.unlocked():
            config.algo.actor.net.gaussian.std_limits = (std_floor, 7.5)
    return config


def robomimic_model(algo: str, data: str, seed: int, lr: float | None = None, normalize: bool = False, std_floor: float | None = None):
    """robomimic's algorithm `algo` at robomimic_config(...) on `data`: (config, model, shapes)."""
    from robomimic.algo import algo_factory
    from robomimic.utils import file_utils, obs_utils, torch_utils

    config = robomimic_config(algo, data, seed, lr, normalize, std_floor)
    obs_utils.initialize_obs_utils_with_config(config)
    shape = file_utils.get_shape_metadata_from_dataset(dataset_path=data, all_obs_keys=config.all_obs_keys, verbose=False)
    torch.manual_seed(seed)
    np.random.seed(seed)
    model = algo_factory(
        algo_name=algo,
        config=config,
        obs_key_shapes=shape["all_shapes"],
        ac_dim=shape["ac_dim"],
        device=torch_utils.get_torch_device(try_to_use_cuda=False),
    )
    return config, model, shape


def robomimic_batches(config, shape):
    from robomimic.utils import train_utils
    from torch.utils.data import DataLoader

    trainset, _ = train_utils.load_data_for_training(config, obs_keys=shape["all_obs_keys"])
    stats = trainset.get_obs_normalization_stats() if config.train.hdf5_normalize_obs else None
    loader = DataLoader(trainset, batch_size=config.train.batch_size, shuffle=True, num_workers=0, drop_last=True)
    return stats, _forever(loader)


def _forever(loader):
    while True:
        yield from loader


def train_robomimic(
    algo: str, data: str, seed: int, steps: int, lr: float | None, normalize: bool, std_floor: float | None = None
) -> tuple[object, float]:
    """The trained RolloutPolicy and gradient steps per second."""
    from robomimic.algo import RolloutPolicy

    config, model, shape = robomimic_model(algo, data, seed, lr, normalize, std_floor)
    stats, batches = robomimic_batches(config, shape)
    first = next(batches)  # loads and caches the dataset: not a gradient step's cost
    t0 = time.perf_counter()
    for step in range(steps):
        raw = first if step == 0 else next(batches)
        # robomimic 0.3's dataset has normalised the observations already (hdf5_normalize_obs);
        # the rollout policy normalises what the env returns with the same statistics.
        batch = model.postprocess_batch_for_training(model.process_batch_for_training(raw), obs_normalization_stats=None)
        model.train_on_batch(batch, epoch=step // 100 + 1, validate=False)
        if (step + 1) % 100 == 0:
            model.on_epoch_end(step // 100 + 1)
    return RolloutPolicy(model, obs_normalization_stats=stats), steps / (time.perf_counter() - t0)


def rollout_robomimic(policy, task: str, episodes: int, seed: int) -> dict:
    """robomimic's rollout (terminate on success, its horizon) in our adapter without cameras,
    with the same reset seeds as qsgf.rl.latent_env.rollout_success."""
    from qsgf.envs import make_env
    from qsgf.envs.robosuite_adapter import proprio_keys
    from qsgf.reset_seeds import evaluation_seeds

    env = make_env(task, views=0)
    wins, lengths = [], []
    try:
        for reset_seed in evaluation_seeds(seed, episodes):
            obs = env.reset(seed=reset_seed)
            policy.start_episode()
            ok, t = False, 0
            while not ok and t < env.horizon:
                ob = {k: v.astype(np.float32) for k, v in proprio_keys(obs.proprio).items()}
                ob["object"] = obs.extras["object"].astype(np.float32)
                obs, _, term, trunc, info = env.step(np.clip(policy(ob=ob), -1, 1))
                ok, t = bool(info["success"]), t + 1
                if term or trunc:
                    break
            wins.append(ok)
            lengths.append(t)
    finally:
        env.close()
    return {"success_rate": float(np.mean(wins)), "length": float(np.mean(lengths)), "episodes": episodes}


def train_ours(algo: str, dataset: str, seed: int, steps: int, episodes: int, out: Path, lr: float | None) -> dict:
    from qsgf import config as config_io
    from qsgf.rl.config import RLConfig
    from qsgf.rl.runner import train_rl

    cfg = config_io.from_dict(
        RLConfig,
        {
            "algorithm": algo,
            "out": str(out),
            "dataset": dataset,
            "seeds": [seed],
            "encoder": {"method": "lowdim"},
            "env": {"id": task_of(dataset)},
            "eval": {"episodes": episodes, "every": steps},
            algo: {"steps": steps, **({"lr": lr} if lr is not None else {})},
        },
    )
    t0 = time.perf_counter()
    r = train_rl(cfg, progress=False)
    return {"success_rate": r["success_rates"][0], "seconds": time.perf_counter() - t0}


def task_of(dataset: str) -> str:
    from qsgf.data.dataset import MultiViewDataset

    with MultiViewDataset(dataset) as ds:
        return str(ds.attrs["env_id"])


def _robomimic_algo(name: str, shapes: dict[str, int]):
    """robomimic's `name` at its default config for Lift's low-dim keys; IRIS with an MLP actor
    of our controller's size (robomimic's default is a 1024-1024 BC-RNN over 10 steps; ours is
    an MLP), its value critic and both VAEs at their default 300-400."""
    from robomimic.algo import algo_factory
    from robomimic.config import config_factory
    from robomimic.utils import obs_utils

    config = config_factory(name)
    with config.values_unlocked():
        if name == "iris":
            groups = (config.observation.value_planner.planner, config.observation.value_planner.value, config.observation.actor)
            for group in groups:
                group.modalities.obs.low_dim = LOW_DIM_KEYS
            config.observation.value_planner.planner.modalities.subgoal.low_dim = LOW_DIM_KEYS
            config.observation.actor.modalities.goal.low_dim = LOW_DIM_KEYS  # the planner's subgoal
            config.algo.actor.rnn.enabled = False
            config.algo.actor.actor_layer_dims = (300, 400)
            config.train.seq_length = config.algo.value_planner.planner.subgoal_horizon
        else:
            config.observation.modalities.obs.low_dim = LOW_DIM_KEYS
    obs_utils.initialize_obs_utils_with_config(config)
    return algo_factory(name, config, obs_key_shapes={k: (n,) for k, n in shapes.items()}, ac_dim=7, device=torch.device("cpu"))


def robomimic_speed(repeats: int = 200) -> list[str]:
    """One gradient step of ours and robomimic's on the same random batch (Lift's 19-d state,
    7-d actions, batch 100, robomimic's default networks), interleaved, one thread. IRIS's
    batch is robomimic's sequence of 10 steps, whose last next observation is the subgoal;
    ours gets the same observations, subgoals and actions as its flat batch."""
    from qsgf.rl.bcq import BCQ, BCQConfig
    from qsgf.rl.iql import IQL, IQLConfig
    from qsgf.rl.iris import IRIS, IRISConfig

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    B, T, shapes = 100, 10, {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": 10}
    normal = lambda *shape: torch.from_numpy(rng.standard_normal(shape).astype(np.float32))
    obs = {k: normal(B, T, n) for k, n in shapes.items()}
    nxt = {k: normal(B, T, n) for k, n in shapes.items()}
    act = torch.from_numpy(rng.uniform(-1, 1, (B, T, 7)).astype(np.float32))
    flat = lambda d, t: torch.cat([v[:, t] for v in d.values()], 1)
    step_batch = {"obs": flat(obs, 0), "next_obs": flat(nxt, 0), "actions": act[:, 0], "rewards": torch.zeros(B), "dones": torch.zeros(B)}
    ours_batches = {
        "bcq": step_batch,
        "iql": step_batch,
        "iris": {
            "obs": flat(obs, 0),
            "actions": act[:, 0],
            "goal": flat(nxt, T - 1),
            "returns": torch.zeros(B),
            "goal_next": flat(nxt, T - 1),
            "dones": torch.zeros(B),
        },
    }
    ours_algos = {
        "bcq": BCQ(19, 7, BCQConfig()),
        "iql": IQL(19, 7, IQLConfig()),
        "iris": IRIS(19, 7, IRISConfig(hidden=(300, 400), vae_hidden=(300, 400))),
    }
    lines = ["| algorithm | ours (steps/s) | robomimic 0.3 (steps/s) | ours / robomimic |", "|---|---:|---:|---:|"]
    for name, ours in ours_algos.items():
        theirs = _robomimic_algo(name, shapes)
        if name == "iris":
            sequences = {
                "obs": obs,
                "next_obs": nxt,
                "goal_obs": None,
                "actions": act,
                "rewards": torch.zeros(B, T),
                "dones": torch.zeros(B, T),
            }
            rm_batch = theirs.process_batch_for_training(sequences)
        else:
            # as each algorithm's process_batch_for_training leaves them: BCQ's scalars (B, 1), IQL's (B,)
            scalar = (B, 1) if name == "bcq" else (B,)
            first = {k: v[:, 0] for k, v in obs.items()}, {k: v[:, 0] for k, v in nxt.items()}
            rm_batch = {
                "obs": first[0],
                "next_obs": first[1],
                "goal_obs": None,
                "actions": act[:, 0],
                "rewards": torch.zeros(scalar),
                "dones": torch.zeros(scalar),
            }
        times = {"ours": [], "robomimic": []}
        for i in range(repeats + 10):
            for side in ("ours", "robomimic"):
                t = time.perf_counter()
                ours.update(ours_batches[name]) if side == "ours" else theirs.train_on_batch(rm_batch, epoch=1, validate=False)
                if i >= 10:
                    times[side].append(time.perf_counter() - t)
        o, r = 1 / np.median(times["ours"]), 1 / np.median(times["robomimic"])
        lines.append(f"| {name.upper()} | {o:.0f} | {r:.0f} | {o / r:.2f}x |")
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", nargs="?", help="a qsgf robosuite dataset with the object state (collect --views 0)")
    ap.add_argument("--algorithms", nargs="+", default=["bcq", "iql"])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--lr", type=float, default=None, help="every network's learning rate, both sides (default: robomimic's)")
    ap.add_argument(
        "--std-floor",
        type=float,
        default=None,
        help="robomimic's Gaussian actor std clamped from below here (its default 0.007; qsgf's IQL adds a floor of 0.05)",
    )
    ap.add_argument(
        "--raw-obs",
        action="store_true",
        help="robomimic's default: observations not standardised (qsgf's agents "
        "standardise them; without this flag robomimic does too, hdf5_normalize_obs)",
    )
    ap.add_argument(
        "--robomimic-only",
        action="store_true",
        help="train and evaluate robomimic's side only (compare with a "
        "`qsgf train-rl` run on the same dataset and seeds: its evaluation episodes are the same)",
    )
    ap.add_argument("--speed", action="store_true", help="only time one gradient step of each side")
    ap.add_argument("--out", default=str(Path(__file__).with_name("RESULTS-robomimic.md")))
    args = ap.parse_args()
    try:
        import robomimic  # noqa: F401
    except ImportError:
        print("bench_robomimic: needs robomimic 0.3.0: pip install --no-deps robomimic==0.3.0", file=sys.stderr)
        return 2
    if args.speed:
        lines = robomimic_speed()
        print("\n".join(lines))
        return 0
    if not args.dataset:
        ap.error("give a DATASET (or --speed)")
    from qsgf.data.robomimic_export import export_robomimic

    task = task_of(args.dataset)
    torch.set_num_threads(1)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        exported = str(export_robomimic(args.dataset, Path(tmp) / "data.hdf5", valid_fraction=0.0))
        for algo in args.algorithms:
            ours, theirs = [], []
            for seed in args.seeds:
                if algo != "bc" and not args.robomimic_only:
                    r = train_ours(algo, args.dataset, seed, args.steps, args.episodes, Path(tmp) / f"ours-{algo}-{seed}", args.lr)
                    ours.append(r["success_rate"])
                policy, sps = train_robomimic(algo, exported, seed, args.steps, args.lr, not args.raw_obs, args.std_floor)
                theirs.append(rollout_robomimic(policy, task, args.episodes, seed)["success_rate"])
                print(
                    f"{task} {algo} seed {seed}: ours {ours[-1] if ours else '-'}, robomimic {theirs[-1]:.2f} ({sps:.0f} steps/s)",
                    flush=True,
                )
            rows.append((algo, ours, theirs))
    fmt = lambda xs: f"{np.mean(xs):.2f} ± {np.std(xs):.2f}" if xs else "-"
    lines = [
        f"## {task}: qsgf vs robomimic 0.3 on the same data",
        "",
        f"`python benches/bench_robomimic.py {args.dataset} --algorithms {' '.join(args.algorithms)} --steps {args.steps} "
        f"--seeds {' '.join(map(str, args.seeds))} --episodes {args.episodes}"
        + (f" --lr {args.lr}" if args.lr else "")
        + (" --raw-obs" if args.raw_obs else "")
        + (f" --std-floor {args.std_floor}" if args.std_floor is not None else "")
        + (" --robomimic-only" if args.robomimic_only else "")
        + "`",
        "",
        f"{args.steps} gradient steps at batch 100, robomimic's default hyperparameters on both sides"
        + (f" but lr {args.lr}" if args.lr else "")
        + (f", robomimic's actor std clamped at >= {args.std_floor}" if args.std_floor is not None else "")
        + (", robomimic's observations raw (qsgf standardises)" if args.raw_obs else ", observations standardised on both sides")
        + f", {len(args.seeds)} seeds x "
        f"{args.episodes} episodes (success mean ± std over seeds).",
        "",
        "| algorithm | qsgf | robomimic 0.3 | difference |",
        "|---|---|---|---|",
    ]
    for algo, ours, theirs in rows:
        diff = f"{np.mean(ours) - np.mean(theirs):+.2f}" if ours else "-"
        lines.append(f"| {algo.upper()} | {fmt(ours)} | {fmt(theirs)} | {diff} |")
    text = "\n".join(lines) + "\n"
    print(text)
    out = Path(args.out)
    out.write_text((out.read_text() + "\n" if out.exists() else "# qsgf vs robomimic\n\n") + text)
    print(json.dumps({a: {"ours": o, "robomimic": t} for a, o, t in rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
