"""`qsgf train-rl CONFIG` and `qsgf eval CHECKPOINT`: an RL algorithm on the latent state of a
pretrained scene encoder, over several seeds, with success rates as mean +- std (the paper's
tables) and learning curves (CSV per seed, one PNG with the mean and spread).

Offline algorithms (bcq, iql, iris) train on `dataset`, whose views are turned once into the
encoder's input (`prepare`: z for a frozen encoder, the views for a fine-tuned one, Gaussians
for GSRL) and cached in `out`; DAPG behaviour-clones `dataset`'s episodes and then interacts
with the simulator through `qsgf.rl.latent_env.latent_env`. `encoder.lr` > 0 fine-tunes the
pretrained encoder with the RL loss (the paper: 1e-7); GSRL's PointNet always learns. Every
seed starts from the pretrained encoder. Evaluation always rolls the policy out in the
simulator. Every seed's run resumes from its checkpoint; a finished seed is skipped.
`workers` > 1 trains that many seeds side by side, each in a process of its own with `threads`
torch threads; a seed's results do not depend on the process it ran in.

`device` (qsgf.devices: "auto" = CUDA when torch sees a GPU) holds the encoder, the agents'
networks and their batches; the simulators and the encoded dataset stay on the CPU. It is not
part of a run's identity: a seed may resume on another device.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from qsgf.atomic import ENCODED_DATASET, atomic_path, atomic_save, check_no_links, load_checkpoint, read_json
from qsgf.data.dataset import check_disjoint
from qsgf.devices import resolve_device
from qsgf.pretrained import model_content_id
from qsgf.progress import Progress
from qsgf.provenance import check_made_from, content_id
from qsgf.reset_seeds import evaluation_seeds
from qsgf.rl.algorithms import SeedRun, algorithm
from qsgf.rl.config import RLConfig, dataset_object_dim, make_env
from qsgf.rl.encoders import LOWDIM, SceneEncoder, check_reads_its_checkpoint, load_scene_encoder
from qsgf.runs import check_same_run


def inputs_of(cfg: RLConfig) -> dict[str, str]:
    """The content identities (qsgf.provenance) of what a run's seeds learn from: the dataset
    and the pretrained encoder (its method for the low-dim state, which has no file)."""
    lowdim = cfg.encoder.method == LOWDIM  # it reads no checkpoint, whatever the section names
    encoder = LOWDIM if lowdim else model_content_id(cfg.encoder.checkpoint, "encoder.checkpoint")
    return {"dataset": content_id(cfg.dataset), "encoder": encoder}


def encode_dataset(dataset: str | os.PathLike, encoder, cache: Path | None = None) -> list[dict[str, np.ndarray]]:
    """Episodes of [encoder input, proprio] observations (`encoder.prepare_steps` of the
    encoder's input cameras and the object state), actions, rewards and dones (success or
    termination) of a qsgf dataset; `cache` keeps them, keyed by the contents of the dataset
    and of the encoder's checkpoint."""
    from qsgf.data.dataset import MultiViewDataset

    try:
        made_from = model_content_id(encoder.checkpoint)  # a model.pt or a shared folder, by content
    except FileNotFoundError:
        made_from = encoder.checkpoint  # the low-dimensional state, or an encoder without a file
    key = {
        "dataset": content_id(dataset),
        "encoder": made_from,
        "kind": type(encoder).__name__,
        "input_dim": encoder.input_dim,
    }
    if cache is not None and cache.exists():
        stored = load_checkpoint(cache, "encoded-dataset cache", (ENCODED_DATASET,))
        if stored["key"] == key:
            return [{k: v.numpy() if isinstance(v, torch.Tensor) else v for k, v in ep.items()} for ep in stored["episodes"]]
    episodes = []
    with MultiViewDataset(dataset) as ds:
        cols = ds.ring_columns(encoder.input_views, encoder.ring_views)
        keys = ("rgb", "depth", "K", "cam2world")
        if getattr(encoder, "needs_segmentation", False):
            encoder.check_segmentation_table(ds.segmentation_table, f"dataset {dataset}")
            keys += ("segmentation",)
        for i in range(len(ds)):
            ep = ds.episode(i)
            steps = {k: ep[k][:, cols] for k in keys}
            if "object" in ep:
                steps["object"] = ep["object"]
            scene = encoder.prepare_steps(steps)
            episodes.append(
                {
                    "obs": np.concatenate([scene, ep["proprio"]], 1).astype(np.float32),
                    "actions": ep["actions"].astype(np.float32),
                    "rewards": ep["rewards"].astype(np.float32),
                    "dones": ep["terminated"] | ep["success"],
                    "success": bool(ep["success"].any()),
                }
            )
    if cache is not None:  # tensors, so that it loads without unpickling arrays
        atomic_save(
            {
                "key": key,
                "episodes": [{k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in ep.items()} for ep in episodes],
            },
            cache,
            ENCODED_DATASET,
        )
    return episodes


def batched_simulation(cfg: RLConfig, device: torch.device) -> bool:
    """Whether DAPG's envs are simulated together (`dapg.simulation`; "auto": a ManiSkill task
    on a CUDA device); a one-line error naming the key when "batched" cannot be."""
    from qsgf.envs.registry import simulator

    batchable = simulator(cfg.env.id).batched
    if cfg.algorithm != "dapg" or cfg.dapg.simulation == "per-env":
        return False
    if cfg.dapg.simulation == "auto":
        return batchable and device.type == "cuda"
    if not batchable:
        raise ValueError(f'dapg.simulation: "batched" is ManiSkill3\'s GPU simulation; env.id {cfg.env.id!r} is not a ManiSkill task')
    if device.type == "cpu" and cfg.dapg.num_envs != 1:
        raise ValueError(
            f'dapg.simulation: "batched" on the CPU simulates one env (ManiSkill\'s CPU physics), but dapg.num_envs = {cfg.dapg.num_envs}; '
            'run on a CUDA device, or use "per-env"'
        )
    return True


def _make_vector_env(cfg: RLConfig, encoder, device: torch.device, num_envs: int, seed: int):
    from qsgf.rl.latent_env import LatentVectorEnv

    return LatentVectorEnv(
        cfg.env.id,
        encoder,
        num_envs,
        cfg.env.size,
        cfg.env.size,
        device=str(device),
        seed=seed,
        horizon=cfg.env.horizon or None,
        control_mode=cfg.env.control_mode,
    )


def run_identity(cfg: dict) -> dict:
    """What every seed of a run folder shares: the algorithm and its hyperparameters (how long
    it trains aside), the encoder's settings and the env. Seeds, threads and the evaluation
    may change between calls into the same folder; a finished seed is reused only under the
    same `seed_settings`. The paths of the dataset and the encoder's checkpoint are left out:
    each seed's inputs are compared by content (`check_seed_inputs`), so a moved or copied
    input is the same input."""
    name = cfg.get("algorithm")
    # How long it trains aside, and how DAPG's envs are simulated (it runs on any device).
    section = {k: v for k, v in cfg.get(name, {}).items() if k not in ("steps", "total_steps", "simulation", "async_envs")}
    return {
        "algorithm": name,
        "encoder": {k: v for k, v in (cfg.get("encoder") or {}).items() if k != "checkpoint"},
        "env": cfg.get("env"),
        "hyperparameters": section,
    }


def seed_settings(cfg: RLConfig) -> dict:
    """What a finished seed's results depend on beyond `run_identity`: how long it trained and
    how it was evaluated; kept in its final.json."""
    section = asdict(getattr(cfg, cfg.algorithm))
    return {**{k: section[k] for k in ("steps", "total_steps") if k in section}, "eval": asdict(cfg.eval)}


def _check_resumable(stored: dict | None, wanted: dict, run: Path) -> None:
    """A finished seed is trained further when only its step budget grew; one evaluated
    otherwise, trained for longer than now asked, or finished before its settings were recorded is refused,
    since its results would be reported under settings they were not measured with."""
    grows = (
        stored is not None
        and stored["eval"] == wanted["eval"]
        and all(wanted[k] >= stored.get(k, wanted[k]) for k in wanted if k != "eval")
    )
    if not grows:
        differ = sorted(k for k in (stored or {}).keys() | wanted.keys() if (stored or {}).get(k) != wanted.get(k))
        raise ValueError(
            f"{run} finished with other settings ({', '.join(differ)}: {'nothing recorded' if stored is None else {k: stored.get(k) for k in differ}}, "
            f"this config: {{{', '.join(f'{k!r}: {wanted.get(k)!r}' for k in differ)}}}); only a longer training continues a finished seed: "
            "give another `out`, or delete that seed's folder to run it again"
        )


RUN_FILES = ("config.json", "results.json", "curve.png", "encoder-inputs.pt")


def check_run_folder(out: Path) -> None:
    """Refuses, in one line naming `out`, a file, a folder that is or holds a link (a run writes
    only inside its folder, never through a link), or a folder that holds what a run writes (its
    results, curve, encoded-data cache or seed folders) but no run of qsgf's (no config.json): the
    user's own files, which a run would replace."""
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"out: {out} is a file; give a folder for the run")
    check_no_links(out, "out")
    found = [name for name in RUN_FILES[1:] if (out / name).exists() or (out / name).is_symlink()]
    found += sorted(p.name for p in out.glob("seed_*")) if out.is_dir() else []
    if found and not (out / "config.json").exists():
        raise FileExistsError(f"out: {out} holds {found} but no qsgf run (no config.json); give a new or empty folder")


def claim_run_folder(out: Path, cfg: RLConfig) -> None:
    """Refuses a folder that holds a run of another config (`run_identity`); then records
    `cfg` as its config.json."""
    stored_file = out / "config.json"
    if stored_file.exists():
        stored = read_json(stored_file, "the run's config")
        if not isinstance(stored, dict) or "algorithm" not in stored:
            raise FileExistsError(f"out: {out} holds another command's run (its config.json is not a train-rl config); give another `out`")
        check_same_run(
            run_identity(stored),
            run_identity(json.loads(json.dumps(asdict(cfg)))),
            out,
            "train-rl config",
            "give another `out`, or delete the folder to start over",
        )
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(stored_file) as tmp:
        Path(tmp).write_text(json.dumps(asdict(cfg), indent=2))


# What a finished seed's record is handed to: (config, method, seed, final.json's record).
OnFinished = Callable[["RLConfig", str, int, dict], None]


def train_rl(cfg: RLConfig, progress: Progress = True, on_finished: OnFinished | None = None) -> dict:
    """Every seed of `cfg`; returns the summary also written to out/results.json. One run per
    `out` at a time. `on_finished` receives each seed's record as it finishes (a picklable
    callable where seeds train in workers), and every finished seed's found from earlier runs."""
    from qsgf.atomic import exclusive

    checked = _check(cfg)  # before anything is written
    with exclusive(Path(cfg.out), "out", folder=True):
        return _train_rl(cfg, progress, *checked, on_finished)


def evaluation_reset_seeds(cfg: RLConfig) -> list[int]:
    """Every reset seed the evaluations of `cfg`'s seeds will use (`qsgf.reset_seeds`)."""
    seeds = []
    for seed in cfg.seeds:
        seeds += evaluation_seeds(seed, cfg.eval.episodes)
        if cfg.eval.best_episodes:
            seeds += evaluation_seeds(seed, cfg.eval.best_episodes, "selected")
    return seeds


def check_image_size(cfg: RLConfig) -> None:
    """Refuses an env that would render the encoder's cameras at another size than the dataset's
    (the size the encoder learnt from): its latents in evaluation would not be those of training."""
    from qsgf.data.dataset import MultiViewDataset

    if cfg.encoder.method == LOWDIM:
        return  # renders nothing
    with MultiViewDataset(cfg.dataset) as ds:
        size = (ds.attrs.get("width"), ds.attrs.get("height"))
    if size != (cfg.env.size, cfg.env.size):
        raise ValueError(
            f"env.size: {cfg.dataset} holds {size[0]}x{size[1]} images, but the env would render {cfg.env.size}x{cfg.env.size}: "
            f"give env.size = {size[0]}"
        )


TRAIN_AGAIN = "give another `out`, or delete that seed's folder to train it again"


def check_seed_inputs(run: Path, inputs: dict[str, str], advice: str = TRAIN_AGAIN) -> None:
    """Refuses a seed folder whose training (finished or not) learnt from another dataset or
    encoder than `inputs` (their contents, `inputs_of`), or whose inputs were never recorded;
    `advice` ends the message (train-rl's: train it again; eval's: evaluate it on its own files)."""
    record = run / "inputs.json"
    if record.exists():
        check_made_from(run, read_json(record, "the seed's inputs"), inputs, advice)
    elif (run / "final.json").exists() or (run / "checkpoint.pt").exists():
        raise ValueError(f"{run} holds a training whose inputs were not recorded: delete that seed's folder to train it again")


def check_dataset_values(cfg: RLConfig) -> None:
    """Refuses, in one line naming the dataset, the episode, the step and the array, NaN or
    infinite values in what the agents learn from: actions, rewards, proprio and object state,
    and the cameras' depth and poses where the encoder reads views (each array read once)."""
    from qsgf.data.dataset import MultiViewDataset

    arrays = ("actions", "rewards", "proprio", "object") + (() if cfg.encoder.method == LOWDIM else ("depth", "K", "cam2world"))
    with MultiViewDataset(cfg.dataset) as ds:
        ds.check_finite(arrays)


def warn_without_successes(dataset: str | os.PathLike) -> None:
    """A warning when no episode of `dataset` succeeds: offline RL then has no success to learn
    from (the sparse rewards are all 0), and DAPG no demonstration of the task done."""
    from qsgf.data.dataset import MultiViewDataset

    with MultiViewDataset(dataset) as ds:
        successes = sum(bool(ds.group(i)["success"][()].any()) for i in range(len(ds)))
        if successes == 0:
            import warnings

            warnings.warn(
                f"dataset: none of the {len(ds)} episodes of {dataset} succeeds; the agents have no success to learn from", stacklevel=3
            )


def _check(cfg: RLConfig) -> tuple[torch.device, int, SceneEncoder]:
    """The values the config's types and ranges cannot say: algorithm, run folder, dataset, env id,
    device, encoder; returns the device and the dataset's object-state size."""
    from qsgf.envs.registry import check_control_mode, check_task

    algorithm(cfg.algorithm)
    if not str(cfg.out).strip():
        raise ValueError("out: give the run's folder, e.g. runs/rl (an empty path would write into the current folder)")
    check_run_folder(Path(cfg.out))
    if not cfg.dataset:
        raise ValueError("dataset: give the qsgf dataset to learn from (offline data, or DAPG's demonstrations)")
    if cfg.threads < 0:
        raise ValueError(f"threads must be >= 0 (0: torch's default), got {cfg.threads}")
    check_task(cfg.env.id, "env.id")
    check_control_mode(cfg.env.id, cfg.env.control_mode, "env.control_mode")
    check_reads_its_checkpoint(cfg.encoder)
    check_dataset_values(cfg)
    check_disjoint(evaluation_reset_seeds(cfg), cfg.dataset)
    check_image_size(cfg)
    settings, inputs = seed_settings(cfg), inputs_of(cfg)
    for seed in cfg.seeds:
        run = Path(cfg.out) / f"seed_{seed}"
        check_seed_inputs(run, inputs)
        done_file = run / "final.json"
        if done_file.exists() and (stored := read_json(done_file, "the finished seed's record").get("settings")) != settings:
            _check_resumable(stored, settings, done_file.parent)
    warn_without_successes(cfg.dataset)
    device = resolve_device(cfg.device)
    batched_simulation(cfg, device)
    object_dim = dataset_object_dim(cfg.dataset)
    encoder = load_scene_encoder(cfg.encoder, cfg.env.size, cfg.env.size, object_dim, device)  # the one load of this process
    if encoder.input_views:  # the dataset holds the encoder's cameras: before the run folder is claimed
        from qsgf.data.dataset import MultiViewDataset

        with MultiViewDataset(cfg.dataset) as ds:
            ds.ring_columns(encoder.input_views, encoder.ring_views)
    return device, object_dim, encoder


def _train_rl(
    cfg: RLConfig, progress: Progress, device: torch.device, object_dim: int, encoder: SceneEncoder, on_finished: OnFinished | None
) -> dict:
    spec = algorithm(cfg.algorithm)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    claim_run_folder(out, cfg)
    episodes = encode_dataset(cfg.dataset, encoder, out / "encoder-inputs.pt")
    finals, curves = {}, {}
    settings = seed_settings(cfg)
    pending = []
    for seed in cfg.seeds:
        done_file = out / f"seed_{seed}" / "final.json"
        stored = read_json(done_file, "the finished seed's record") if done_file.exists() else None
        if stored is not None and stored.get("settings") == settings:
            finals[seed], curves[seed] = stored["final"], stored["curve"]
            if on_finished is not None:  # a seed finished by an earlier, interrupted call
                on_finished(cfg, encoder.method, seed, stored)
        else:
            pending.append(seed)  # not run, or trained on to a longer budget (_check refused other changes)
    if cfg.workers > 1 and len(pending) > 1:
        for seed, (final, curve) in zip(pending, _train_in_workers(cfg, pending, device, object_dim, progress, on_finished)):
            finals[seed], curves[seed] = final, curve
    else:
        for seed in pending:
            finals[seed], curves[seed] = _train_seed(cfg, seed, episodes, device, object_dim, encoder, progress, on_finished)
    rates = [finals[s]["success_rate"] for s in cfg.seeds]
    summary = {
        "algorithm": cfg.algorithm,
        "env": cfg.env.id,
        "task": cfg.env.id,
        "method": encoder.method,
        "seeds": list(cfg.seeds),
        "success_rates": rates,
        "mean": float(np.mean(rates)),
        "std": float(np.std(rates)),
        "episodes": cfg.eval.episodes,
        "horizon": finals[cfg.seeds[0]].get("horizon"),
        "dataset_success": float(np.mean([e["success"] for e in episodes])),
        "curve_png": str(plot_curves(curves, out / "curve.png", f"{cfg.algorithm} on {cfg.env.id}", spec.steps)),
    }
    if all(finals[s].get("best") for s in cfg.seeds):
        best = [finals[s]["best"]["success_rate"] for s in cfg.seeds]
        summary.update(best_success_rates=best, best_mean=float(np.mean(best)), best_std=float(np.std(best)))
    if all("selected" in finals[s] for s in cfg.seeds):
        sel = [finals[s]["selected"]["success_rate"] for s in cfg.seeds]
        summary.update(
            selected_success_rates=sel,
            selected_mean=float(np.mean(sel)),
            selected_std=float(np.std(sel)),
            selected_steps=[finals[s]["selected"]["gradient_steps"] for s in cfg.seeds],
            selected_episodes=cfg.eval.best_episodes,
        )
    if all("warm_start" in finals[s] for s in cfg.seeds):
        warm = [finals[s]["warm_start"] for s in cfg.seeds]
        summary.update(warm_start_rates=warm, warm_start_mean=float(np.mean(warm)), warm_start_std=float(np.std(warm)))
    with atomic_path(out / "results.json") as tmp:
        Path(tmp).write_text(json.dumps(summary, indent=2))
    return summary


def _train_seed(
    cfg: RLConfig,
    seed: int,
    episodes: list[dict],
    device: torch.device,
    object_dim: int,
    encoder: SceneEncoder,
    progress: Progress,
    on_finished: OnFinished | None = None,
) -> tuple[dict, list[dict]]:
    """One seed from the pretrained encoder to its final evaluation (resuming its checkpoint);
    writes and returns its final results and learning curve, and hands the record written
    (final.json's) to `on_finished(cfg, method, seed, record)` if given (the results ledger's
    writer, qsgf.experiments.ledger.record_seed). `encoder` is the process's, loaded once:
    a frozen one serves every seed, one that learns is read again for each."""
    import time

    started = time.perf_counter()
    spec = algorithm(cfg.algorithm)
    run = Path(cfg.out) / f"seed_{seed}"
    inputs = inputs_of(cfg)
    check_seed_inputs(run, inputs)
    run.mkdir(parents=True, exist_ok=True)
    with atomic_path(run / "inputs.json") as tmp:
        Path(tmp).write_text(json.dumps(inputs))
    torch.manual_seed(seed)
    if encoder.lr > 0:  # an encoder that learns starts every seed from the pretrained weights; a frozen one is shared
        encoder = load_scene_encoder(cfg.encoder, cfg.env.size, cfg.env.size, object_dim, device)
    section = getattr(cfg, cfg.algorithm)
    seed_run = SeedRun(
        type(section)(**{**asdict(section), "seed": seed}),
        episodes,
        run,
        encoder,
        lambda s: make_env(cfg, encoder, s),
        cfg.eval.episodes,
        cfg.eval.every,
        seed,
        progress,
        device,
        cfg.eval.best_episodes,
        (lambda n, s: _make_vector_env(cfg, encoder, device, n, s)) if batched_simulation(cfg, device) else None,
        cfg.log_every,
    )
    final, curve = spec.train_seed(cfg.algorithm, seed_run)
    record = {"final": final, "curve": curve, "settings": seed_settings(cfg), "inputs": inputs, "wall_s": time.perf_counter() - started}
    with atomic_path(run / "final.json") as tmp:
        Path(tmp).write_text(json.dumps(record))
    if on_finished is not None:
        on_finished(cfg, encoder.method, seed, record)
    return final, curve


def _seed_process(
    cfg: RLConfig, seed: int, device: str, object_dim: int, progress: Progress, on_finished: OnFinished | None
) -> tuple[dict, list[dict]]:
    """`_train_seed` in a worker process: its threads, and the episodes from the run's cache."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    encoder = load_scene_encoder(cfg.encoder, cfg.env.size, cfg.env.size, object_dim, device)
    episodes = encode_dataset(cfg.dataset, encoder, Path(cfg.out) / "encoder-inputs.pt")
    return _train_seed(cfg, seed, episodes, torch.device(device), object_dim, encoder, progress, on_finished)


def _train_in_workers(
    cfg: RLConfig, seeds: list[int], device: torch.device, object_dim: int, progress: Progress, on_finished: OnFinished | None
) -> list[tuple]:
    """`seeds` trained in `cfg.workers` processes; each reports in lines labelled with its seed
    (bars of processes side by side would overwrite each other). A seed's error is raised
    when the seeds already running have ended (and kept their results); seeds not yet started
    are not started."""
    from qsgf.processes import process_pool, results

    def label(seed: int):
        return False if not progress else f"{progress if isinstance(progress, str) else cfg.algorithm} seed {seed}"

    with process_pool(min(cfg.workers, len(seeds))) as pool:
        return results([pool.submit(_seed_process, cfg, seed, str(device), object_dim, label(seed), on_finished) for seed in seeds])


def plot_curves(curves: dict[int, list[dict]], path: Path, title: str, xlabel: str) -> Path:
    """Success rate vs steps: mean over seeds, shaded min..max."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120)
    steps = sorted({c["steps"] for cs in curves.values() for c in cs})
    table = np.full((len(curves), len(steps)), np.nan)
    for i, cs in enumerate(curves.values()):
        for c in cs:
            table[i, steps.index(c["steps"])] = c["success_rate"]
    mean = np.nanmean(table, 0)
    ax.plot(steps, mean, marker="o", label=f"mean of {len(curves)} seed(s)")
    ax.fill_between(steps, np.nanmin(table, 0), np.nanmax(table, 0), alpha=0.25)
    ax.set(xlabel=xlabel, ylabel="success rate", title=title, ylim=(-0.05, 1.05))
    ax.legend(loc="lower right")
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:  # savefig picks the format by extension
        fig.savefig(tmp)
    plt.close(fig)
    return path
