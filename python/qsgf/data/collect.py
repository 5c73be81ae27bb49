"""`qsgf collect`: roll a policy in a simulator adapter and write a multi-view dataset,
resumably (see qsgf.data.dataset).

Policies:
  random    - uniform actions for `steps` steps (or until the episode ends);
  scripted  - a scripted demonstrator reading privileged state (qsgf.data.scripted; robosuite
              Lift, Can, Square, Transport), stopping at the first success as robomimic's
              demonstrations do. Only successful episodes are kept, as in robomimic's datasets:
              an attempt that fails is discarded and the episode retried from a new seed, so
              the count asked for is the count delivered. `action_noise` perturbs the arms'
              translation and rotation commands, which every demonstrator corrects (so the
              data holds deviations and their corrections), not the gripper's: a noisy
              gripper command flips sign near the object, which robosuite's gripper follows.
              `recoveries` is the fraction of episodes whose first grasp the demonstrator aims
              2.5-3.5 cm beside the object (a random direction) and recovers from: it sees the
              fingers closed on nothing, opens them while rising, and grasps again (Lift).
              `successes_only = False` keeps every episode's first attempt as it ran, for
              `steps` steps or to its success, whether it succeeded or not: for pretraining
              views, where what the cameras see matters (the object's placement, the arm's
              poses), not whether the task was done, so short episodes can show many placements;
  demo      - ManiSkill's motion-planning solutions converted to `control_mode`
              (qsgf.data.demos), generated once into the partial folder and replayed by
              stepping from their first states; `steps` is unused. `demo_replays` > 0 follows
              each demonstration with that many DART-style replays: `action_noise` on the arm's
              translation while executing, each step labelled with the command that returns to
              the demonstration, only successful replays kept. The file then holds
              `episodes` x (1 + `demo_replays`) episodes, demonstration k's at k x (1 + replays).

`workers` > 1 rolls the scripted and random policies' episodes in that many processes, each with
a simulator of its own (made for its first episode), taking the next episode not yet taken. Every episode draws from its own
seed and resets its simulator, so the file holds the same episodes, in the same order, as a
collection in one process. Demonstration replays stay in one process: the slots they fill are
shared state.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from qsgf.atomic import atomic_path
from qsgf.data.dataset import DatasetWriter, stack_observations
from qsgf.data.demos import DEFAULT_CONTROL_MODE
from qsgf.envs import make_env
from qsgf.envs.registry import simulator
from qsgf.processes import process_pool, results, spawn_context
from qsgf.progress import bar as progress_bar
from qsgf.reset_seeds import check_collection_seed

POLICIES = ("random", "scripted", "demo")
MAX_EPISODES = 1_000_000  # robomimic's largest datasets hold a few thousand
MAX_SIZE = 2048  # camera images, pixels a side


@dataclass
class CollectConfig:
    env: str = "robosuite:Lift"
    out: Path = Path("data/lift.h5")
    episodes: int = 2
    steps: int = 50
    cameras: tuple[str, ...] | None = None
    views: int = 2  # ring cameras (ManiSkill always; robosuite when not 2 and no names are given)
    width: int = 128
    height: int = 128
    policy: str = "random"
    seed: int = 0
    overwrite: bool = False
    ring_subset: tuple[int, ...] | None = None  # render only these positions of the ring (position `views`: the gripper's camera)
    wrist: bool = False  # robosuite: the gripper's own camera after the ring's, ring position `views`
    # robosuite: the share of faces its robot's visual meshes keep in the images (qsgf.envs.mesh_detail;
    # 1: every face). The physics keeps every mesh; the dataset records it, and RL evaluates with it.
    mesh_detail: float = 1.0
    action_noise: float = 0.0  # std of Gaussian noise on scripted translation and rotation commands (varied-quality data)
    max_attempts: int = 20  # scripted and noisy replays: attempts per kept (successful) episode before giving up
    control_mode: str = DEFAULT_CONTROL_MODE  # demo: the ManiSkill controller the demonstrations are converted to
    demo_replays: int = 0  # demo: noisy replays after each demonstration
    recoveries: float = 0.0  # scripted: fraction of episodes whose first grasp misses and is recovered from
    successes_only: bool = True  # scripted: keep only successful attempts (False: every first attempt, module docstring)
    workers: int = 1  # processes rolling episodes side by side (scripted and random policies; module docstring)


class _DemoSlots:
    """Which demonstration fills each slot of the file, kept in the partial folder so that a
    resumed collection continues with the same ones: slot k takes demonstration k unless an
    earlier slot took it over, and a demonstration whose stepped replay fails is rejected and
    replaced by the next unused one (the planner makes spares)."""

    def __init__(self, path: Path, available: int):
        self.path, self.available = path, available
        saved = json.loads(path.read_text()) if path.exists() else {}
        self.assigned = {int(k): v for k, v in saved.get("assigned", {}).items()}
        self.rejected = set(saved.get("rejected", []))

    def demo(self, slot: int) -> int:
        if slot not in self.assigned:
            taken = set(self.assigned.values()) | self.rejected
            free = [d for d in range(self.available) if d not in taken]
            if not free:
                raise RuntimeError(
                    f"every one of the {self.available} demonstrations is used or fails when replayed: ask for fewer --episodes"
                )
            self.assigned[slot] = slot if slot in free else free[0]
            self._save()
        return self.assigned[slot]

    def reject(self, slot: int) -> None:
        self.rejected.add(self.assigned.pop(slot))
        self._save()

    def _save(self) -> None:
        with atomic_path(self.path, ".json") as tmp:
            Path(tmp).write_text(json.dumps({"assigned": self.assigned, "rejected": sorted(self.rejected)}))


class _Episode:
    """Buffers one episode's observations and steps, and the seed its env was reset with
    (stored as `reset_seed`: `qsgf.reset_seeds`)."""

    def __init__(self, env, obs, reset_seed: int):
        self.env = env
        self.reset_seed = reset_seed
        self.observations, self.states = [obs], []
        self.steps: dict[str, list] = {k: [] for k in ("actions", "rewards", "terminated", "truncated", "success")}
        self._record_state()

    def _record_state(self):
        if hasattr(self.env, "sim_state"):
            self.states.append(self.env.sim_state())

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.record(action, obs, reward, terminated, truncated, info["success"])
        return obs, terminated, truncated, info["success"]

    def record(self, action, obs, reward, terminated, truncated, success):
        self.observations.append(obs)
        self._record_state()
        for k, v in (("actions", action), ("rewards", reward), ("terminated", terminated), ("truncated", truncated), ("success", success)):
            self.steps[k].append(v)

    def arrays(self) -> dict[str, np.ndarray]:
        out = stack_observations(self.observations)
        out["actions"] = np.asarray(self.steps["actions"], dtype=np.float32)
        out["rewards"] = np.asarray(self.steps["rewards"], dtype=np.float32)
        for k in ("terminated", "truncated", "success"):
            out[k] = np.asarray(self.steps[k], dtype=bool)
        if self.states:
            out["states"] = np.stack(self.states)
        out["reset_seed"] = np.int64(self.reset_seed)
        return out


def _scripted_episode(env, scripted, cfg: CollectConfig, seed: int, bar) -> _Episode:
    """A successful episode of the scripted demonstrator: attempt k resets with seed
    `seed + k * 1_000_003` (reproducible on resume); failures are discarded."""
    from qsgf.data.scripted import noisy_dims

    noisy = noisy_dims(scripted, env.action_dim)
    for attempt in range(cfg.max_attempts):
        attempt_seed = seed + attempt * 1_000_003
        rng = np.random.default_rng(attempt_seed)
        episode = _Episode(env, env.reset(seed=attempt_seed), attempt_seed)
        if cfg.recoveries > 0 and rng.uniform() < cfg.recoveries:  # no draw without recoveries: the noise is as it was
            angle, distance = rng.uniform(0.0, 2 * np.pi), rng.uniform(*scripted.miss_distance)
            scripted.reset(miss=distance * np.array([np.cos(angle), np.sin(angle)]))
        else:
            scripted.reset()
        for _ in range(cfg.steps):
            action = scripted(env.privileged_state())
            if cfg.action_noise > 0:
                action = action.copy()
                action[noisy] = np.clip(action[noisy] + rng.normal(0.0, cfg.action_noise, len(noisy)), -1.0, 1.0)
            _, terminated, truncated, success = episode.step(action)
            bar.update()
            if success:
                return episode
            if terminated or truncated:
                break
        if not cfg.successes_only:
            return episode
    raise RuntimeError(
        f"the scripted {env.env_id} demonstrator failed {cfg.max_attempts} attempts in a row (seed {seed}, "
        f"{cfg.steps} steps, noise {cfg.action_noise}): allow more --steps or less --noise"
    )


def _demo_episode(env, demo, cfg: CollectConfig, seed: int, noisy: bool, bar) -> _Episode | None:
    """Demonstration `demo` replayed by stepping from its first state: its converted actions
    as they are (None if that no longer succeeds: setting a state does not restore the
    simulator's contact caches, and a stacking demonstration can end differently), or
    (`noisy`) executed with `action_noise` on the translation and labelled by
    `qsgf.data.demos.noisy_replay_label`; attempt k draws its noise from seed `seed + k *
    1_000_003`, failed attempts are discarded. Steps past the task's own horizon are kept
    (demonstrations outlast ManiSkill3's 50 steps): the episode ends where the demonstration does."""
    from qsgf.data.demos import noisy_replay_label

    scale = env.translation_scale if noisy else 0.0
    for attempt in range(cfg.max_attempts if noisy else 1):
        rng = np.random.default_rng(seed + attempt * 1_000_003)
        env.reset(seed=demo.seed)
        episode = _Episode(env, env.observe_state(demo.first_state)[0], demo.seed)
        succeeded = False
        for t, action in enumerate(demo.actions):
            executed = label = action
            if noisy:
                label = noisy_replay_label(demo, t, env.tcp_position(), scale)
                executed = label.copy()
                executed[:3] = np.clip(label[:3] + rng.normal(0.0, cfg.action_noise, 3), -1.0, 1.0)
            obs, reward, _, _, info = env.step(executed)
            episode.record(label, obs, reward, False, False, info["success"])
            succeeded = succeeded or info["success"]
            bar.update()
        if succeeded:
            return episode
        if not noisy:
            return None
    raise RuntimeError(
        f"{cfg.max_attempts} noisy replays of the demonstration with seed {demo.seed} failed (noise {cfg.action_noise}): use less --noise"
    )


def _env_options(cfg: CollectConfig) -> dict:
    """The adapter options of `cfg`'s cameras and controller."""
    options = {"cameras": list(cfg.cameras) if cfg.cameras else None, "width": cfg.width, "height": cfg.height}
    if not simulator(cfg.env).named_cameras:
        options["views"] = cfg.views
        if cfg.policy == "demo":
            options["control_mode"] = cfg.control_mode
    elif not cfg.cameras and cfg.views != 2:
        options["views"] = cfg.views  # robosuite: a ring instead of its named cameras (0: none)
    if cfg.ring_subset:
        options["ring_subset"] = list(cfg.ring_subset)
    if cfg.wrist:
        options["wrist"] = True
    if cfg.mesh_detail < 1.0:
        options["mesh_detail"] = cfg.mesh_detail
    return options


def _roll(env, scripted, demos, slots, cfg: CollectConfig, writer: DatasetWriter, episodes: list[int], bar) -> int:
    """Rolls and writes `episodes` (indices into the file) in `env`; returns how many succeeded."""
    per_demo = 1 + cfg.demo_replays
    successes = 0
    for ep in episodes:
        seed = cfg.seed * 100_003 + ep
        rng = np.random.default_rng(seed)
        if demos:
            slot, replay = divmod(ep, per_demo)
            episode = _demo_episode(env, demos[slots.demo(slot)], cfg, seed, replay > 0, bar)
            while episode is None:  # only a slot's first, clean replay returns None
                slots.reject(slot)
                episode = _demo_episode(env, demos[slots.demo(slot)], cfg, seed, False, bar)
        elif scripted is not None:
            episode = _scripted_episode(env, scripted, cfg, seed, bar)
        else:
            episode = _Episode(env, env.reset(seed=seed), seed)
            for _ in range(cfg.steps):
                _, terminated, truncated, _ = episode.step(env.sample_action(rng))
                bar.update()
                if terminated or truncated:
                    break
        arrays = episode.arrays()
        writer.write_episode(ep, arrays)
        successes += int(arrays["success"].any())
    return successes


class _SharedCount:
    """A progress bar's `update` that adds to a counter shared between processes."""

    def __init__(self, value):
        self.value = value

    def update(self, n: int = 1) -> None:
        with self.value.get_lock():
            self.value.value += n


_WORKER: dict = {}  # in a worker process: its simulator, demonstrator and shared step counter


def _start_worker(steps) -> None:
    _WORKER["bar"] = _SharedCount(steps)


def _worker_episode(cfg: CollectConfig, writer: DatasetWriter, ep: int) -> int:
    """Episode `ep` rolled and written in a worker process, with the simulator it made for its
    first episode; returns 1 if it succeeded."""
    if "env" not in _WORKER:
        _WORKER["env"] = make_env(cfg.env, **_env_options(cfg))
        if cfg.policy == "scripted":
            from qsgf.data.scripted import make_policy

            _WORKER["scripted"] = make_policy(_WORKER["env"])
    return _roll(_WORKER["env"], _WORKER.get("scripted"), [], None, cfg, writer, [ep], _WORKER["bar"])


def _collect_in_workers(cfg: CollectConfig, writer: DatasetWriter, todo: list[int], bar) -> int:
    """Rolls `todo` in `cfg.workers` processes (qsgf.processes), showing their steps on `bar`;
    returns how many episodes succeeded. An error is raised in one line once the episodes
    running have been written; those written are kept for a resumed run."""
    from concurrent.futures import FIRST_EXCEPTION, wait

    steps = spawn_context().Value("q", 0)
    with process_pool(min(cfg.workers, len(todo)), _start_worker, (steps,)) as pool:
        futures = [pool.submit(_worker_episode, cfg, writer, ep) for ep in todo]
        pending, shown = set(futures), 0
        while pending and not any(f.done() and f.exception() for f in futures):
            _, pending = wait(pending, timeout=0.5, return_when=FIRST_EXCEPTION)
            bar.update(steps.value - shown)
            shown = steps.value
        try:
            return sum(results(futures))
        except Exception as err:
            raise RuntimeError(
                f"collect: a worker failed: {type(err).__name__}: {err} (the episodes written so far are kept: the same command resumes)"
            ) from None


def collect(cfg: CollectConfig, progress: bool = True) -> dict:
    """Rolls `cfg.policy` in `cfg.env` and writes the dataset `cfg.out` (resuming an interrupted
    collection of the same settings); one collection per output at a time."""
    from qsgf.atomic import exclusive

    if Path(cfg.out).is_dir():
        raise IsADirectoryError(f"out: {cfg.out} is a directory; give the dataset's file name, e.g. {Path(cfg.out) / 'data.h5'}")
    if Path(cfg.out).is_symlink():
        raise FileExistsError(f"out: {cfg.out} is a link; qsgf writes no dataset over or through a link: give another out")
    with exclusive(cfg.out, "out"):
        return _collect(cfg, progress)


def _collect(cfg: CollectConfig, progress: bool) -> dict:
    if cfg.policy not in POLICIES:
        raise ValueError(f"policy must be one of {POLICIES}, got {cfg.policy!r}")
    for name in ("episodes", "steps", "max_attempts"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(cfg, name)}")
    if cfg.episodes > MAX_EPISODES:
        raise ValueError(f"episodes must be <= {MAX_EPISODES:,}, got {cfg.episodes:,}")
    if not 8 <= min(cfg.width, cfg.height) <= max(cfg.width, cfg.height) <= MAX_SIZE:
        raise ValueError(f"width and height must be between 8 and {MAX_SIZE} pixels, got {cfg.width}x{cfg.height}")
    if cfg.seed < 0:
        raise ValueError(f"seed must be >= 0, got {cfg.seed}")
    check_collection_seed(cfg.seed * 100_003 + cfg.episodes * (1 + cfg.demo_replays) + cfg.max_attempts * 1_000_003)
    if not np.isfinite(cfg.action_noise) or cfg.action_noise < 0:
        raise ValueError(f"action_noise must be a finite number >= 0, got {cfg.action_noise}")
    if cfg.cameras and len(set(cfg.cameras)) != len(cfg.cameras):
        raise ValueError(f"cameras: each camera once, got {list(cfg.cameras)}")
    if not 0.0 < cfg.mesh_detail <= 1.0:  # also rejects NaN
        raise ValueError(f"mesh_detail must be a share of the faces in (0, 1], got {cfg.mesh_detail}")
    if cfg.mesh_detail < 1.0 and not simulator(cfg.env).mesh_detail:
        raise ValueError(f"mesh_detail: simplified robot meshes are robosuite's, not {cfg.env}'s; give 1")
    if cfg.wrist and not simulator(cfg.env).wrist_camera:
        raise ValueError(f"wrist: the gripper's camera is robosuite's; {cfg.env}'s robot has none here")
    if cfg.wrist and (cfg.cameras or cfg.views in (0, 2)):
        raise ValueError(
            f"wrist: the gripper's camera follows a camera ring (--views N, N other than 0 and 2), got views {cfg.views}"
            + (f" and cameras {list(cfg.cameras)} (name robot0_eye_in_hand among them instead)" if cfg.cameras else "")
        )
    if not 0.0 <= cfg.recoveries <= 1.0:  # also rejects NaN
        raise ValueError(f"recoveries must be a fraction in [0, 1], got {cfg.recoveries}")
    if cfg.recoveries > 0 and cfg.policy != "scripted":
        raise ValueError(f"recoveries needs policy 'scripted', got {cfg.policy!r}")
    if not cfg.successes_only and cfg.policy != "scripted":
        raise ValueError(
            f"successes_only (--failures): keeping failed attempts is the scripted policy's choice; policy {cfg.policy!r} keeps every episode"
        )
    if cfg.demo_replays < 0:
        raise ValueError(f"demo_replays must be >= 0, got {cfg.demo_replays}")
    if cfg.demo_replays and (cfg.policy != "demo" or cfg.action_noise <= 0):
        raise ValueError("demo_replays needs policy 'demo' and action_noise > 0 (the replays' perturbation)")
    if cfg.action_noise > 0 and cfg.policy == "random":
        raise ValueError("action_noise perturbs a scripted demonstrator's or a demonstration replay's actions; policy 'random' has neither")
    if cfg.policy == "demo":
        from qsgf.data.demos import DEMO_CONTROL_MODES, TRANSLATION_MODES

        if cfg.control_mode not in DEMO_CONTROL_MODES:
            raise ValueError(f"control_mode: demonstrations convert to one of {DEMO_CONTROL_MODES}, got {cfg.control_mode!r}")
        if cfg.action_noise > 0 and cfg.control_mode not in TRANSLATION_MODES:
            raise ValueError(f"action_noise on demonstrations perturbs ee translation: control_mode must be one of {TRANSLATION_MODES}")
        if cfg.action_noise > 0 and not cfg.demo_replays:
            raise ValueError(
                "action_noise on demonstrations perturbs their replays: give demo_replays > 0 (each demonstration itself is stored as planned)"
            )
    if cfg.policy == "demo" and simulator(cfg.env).demonstrator != "demo":
        raise ValueError("--policy demo replays ManiSkill motion-planning solutions; for robosuite use --policy scripted")
    if cfg.workers < 1:
        raise ValueError(f"workers must be >= 1, got {cfg.workers}")
    if cfg.workers > 1 and cfg.policy == "demo":
        raise ValueError("workers: demonstration replays are collected in one process (the slots they fill are shared); give workers = 1")
    t_start = time.perf_counter()
    env = make_env(cfg.env, **_env_options(cfg))
    writer = None
    try:
        scripted = None
        if cfg.policy == "scripted":
            from qsgf.data.scripted import make_policy

            scripted = make_policy(env)
        if cfg.recoveries > 0 and not getattr(scripted, "supports_recovery", False):
            raise ValueError(
                f"recoveries: the scripted {env.env_id} demonstrator does not recover from a missed grasp (Lift's and Can's do)"
            )
        meta = {
            "env_id": env.env_id,
            "seed": cfg.seed,
            "policy": cfg.policy,
            "steps": cfg.steps,
            "cameras": env.camera_names,
            "width": cfg.width,
            "height": cfg.height,
            "segmentation_table": {str(k): list(v) for k, v in env.segmentation_table.items()},
            "workspace": list(env.workspace),
            "versions": env.versions(),
            "ring_views": cfg.views,
            "action_noise": cfg.action_noise,
            "mesh_detail": cfg.mesh_detail,
        }
        if cfg.recoveries > 0:
            meta["recoveries"] = cfg.recoveries
        if not cfg.successes_only:
            meta["successes_only"] = False
        if cfg.policy == "demo":
            meta.update(control_mode=cfg.control_mode, demo_replays=cfg.demo_replays)
        if getattr(env, "object_layout", None):
            meta["object_layout"] = [list(piece) for piece in env.object_layout]
        writer = DatasetWriter(cfg.out, meta, overwrite=cfg.overwrite)
        per_demo = 1 + cfg.demo_replays if cfg.policy == "demo" else 1
        n_episodes = cfg.episodes * per_demo
        done = set(writer.completed())
        todo = [ep for ep in range(n_episodes) if ep not in done]
        demos, slots = [], None
        if cfg.policy == "demo" and todo:
            from qsgf.data.demos import generate_maniskill_demos, load_maniskill_demos

            task = env.env_id.split(":", 1)[1]
            made = generate_maniskill_demos(task, cfg.episodes, writer.partial / "motionplanning", cfg.control_mode)
            demos = load_maniskill_demos(made)
            slots = _DemoSlots(writer.partial / "demo-slots.json", len(demos))
        steps_per_episode = np.mean([len(d.actions) for d in demos]) if demos else cfg.steps  # the bar's estimate
        bar = progress_bar(int(len(todo) * steps_per_episode), f"collect {env.env_id} ({cfg.policy})", progress)
        if cfg.workers > 1 and len(todo) > 1:
            env.close()  # each worker makes its own
            env = None
            successes = _collect_in_workers(cfg, writer, todo, bar)
        else:
            successes = _roll(env, scripted, demos, slots, cfg, writer, todo, bar)
        bar.close()
        path = writer.finalize(n_episodes)
    except BaseException:
        if writer is not None:
            writer.discard_if_empty()  # a run that failed before its first episode leaves nothing behind
        raise
    finally:
        if env is not None:
            env.close()
    return {
        "path": str(path),
        "episodes": n_episodes,
        "resumed": len(done),
        "new_episodes": len(todo),
        "successes_new": successes,
        "seconds": time.perf_counter() - t_start,
    }
