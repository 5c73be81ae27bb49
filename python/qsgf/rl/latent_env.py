"""A simulator as a gymnasium env whose observation is [encoder input, proprio]: the adapter
renders the scene encoder's cameras (its ring positions only; qsgf.envs.gym_env) and the
encoder's `prepare_steps` turns them into its input (z itself for a frozen encoder; see
qsgf.rl.encoders), through the public wrapper `qsgf.LatentObservation`. The agents map it to
their state with `qsgf.rl.state.ObservationState`. `LatentVectorEnv` is the same observation
for many envs simulated together (ManiSkill3's GPU simulation), the encoder applied to all of
them at once. Also: the evaluation of a policy by its success rate in any gymnasium env or
vector env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from qsgf.progress import Progress
from qsgf.progress import bar as progress_bar
from qsgf.representation import LatentObservation
from qsgf.reset_seeds import evaluation_seeds


def latent_env(
    env_id: str,
    encoder,
    width: int,
    height: int,
    seed: int = 0,
    horizon: int | None = None,
    control_mode: str = "",
    mesh_detail: float = 1.0,
    render_mode: str | None = None,
) -> LatentObservation:
    """`env_id` rendered by the encoder's input cameras only, observed as [encoder input,
    proprio] by `qsgf.LatentObservation` (the wrapper users take), encoding on the run's
    threads. The encoder runs on its own device; observations come back as float32 arrays on
    the CPU, and the policies convert them onto theirs."""
    from qsgf.envs.gym_env import MultiViewEnv

    env = MultiViewEnv(
        env_id,
        views=encoder.ring_views,
        ring_subset=list(encoder.input_views) or None,
        width=width,
        height=height,
        horizon=horizon or 0,
        control_mode=control_mode,
        seed=seed,
        mesh_detail=mesh_detail,
        render_mode=render_mode,
    )
    return LatentObservation(env, encoder, one_thread=False)


class LatentVectorEnv(gym.vector.VectorEnv):
    """`num_envs` copies of a ManiSkill task simulated and rendered together on `device`
    (ManiSkill3's PhysX GPU backend and batched cameras on CUDA; the CPU simulates one), each
    observed as `latent_env` observes one: [encoder input, proprio], the encoder's
    `prepare_steps` run on every env's views in one batch on the encoder's device.

    Episodes end at termination or at the horizon and restart in the same step, as
    `qsgf.rl.dapg.vector_envs` does (gymnasium's same-step autoreset): an env whose episode
    ended returns its next episode's first observation, the last one in info["final_obs"]
    (rows where info["_final_obs"] holds). A seed given to `reset` seeds every env (ManiSkill
    derives one seed per env from it); the restarts draw from the envs' own generators."""

    def __init__(
        self,
        env_id: str,
        encoder,
        num_envs: int,
        width: int,
        height: int,
        device: str = "cpu",
        seed: int = 0,
        horizon: int | None = None,
        control_mode: str = "",
    ):
        import torch

        from qsgf.envs.registry import make_env, simulator

        if not simulator(env_id).batched:
            raise ValueError(f"env id {env_id!r}: simulating envs together is ManiSkill3's GPU backend; it takes maniskill tasks only")
        options = {"control_mode": control_mode} if control_mode else {}
        self.adapter = make_env(
            env_id,
            views=encoder.ring_views,
            ring_subset=list(encoder.input_views) or None,
            width=width,
            height=height,
            horizon=horizon,
            num_envs=num_envs,
            device=device,
            **options,
        )
        if getattr(encoder, "needs_segmentation", False):
            encoder.check_segmentation_table(self.adapter.segmentation_table, env_id)
        self.encoder, self.env_id = encoder, env_id
        self.num_envs = num_envs
        first = self.adapter.reset_batch(seed=seed)
        dim = encoder.input_dim + first["proprio"].shape[1]
        low, high = (np.asarray(b, np.float32) for b in self.adapter.action_bounds)
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (dim,), np.float32)
        self.single_action_space = gym.spaces.Box(low, high, dtype=np.float32)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self._steps = torch.zeros(num_envs, dtype=torch.long, device=self.adapter.device)

    @property
    def horizon(self) -> int:
        return int(self.adapter.horizon)

    def _observe(self, arrays: dict) -> np.ndarray:
        """(n, dim) float32 [encoder input, proprio] of `arrays` (n envs' tensors)."""
        steps = {k: v for k, v in arrays.items() if k not in ("proprio", "object")}
        if "object" in arrays:
            steps["object"] = arrays["object"].cpu().numpy()
        scene = self.encoder.prepare_steps(steps)
        return np.concatenate([scene, arrays["proprio"].cpu().numpy()], 1).astype(np.float32)

    def reset(self, *, seed: int | None = None, options=None):
        self._steps.zero_()
        return self._observe(self.adapter.reset_batch(seed=seed)), {}

    def step(self, actions):
        import torch

        arrays, reward, terminated, success = self.adapter.step_batch(np.asarray(actions, np.float32))
        self._steps += 1
        truncated = (self._steps >= self.horizon) & ~terminated
        done = terminated | truncated
        obs = self._observe(arrays)
        info = {"success": success.cpu().numpy()}
        if bool(done.any()):
            ended = done.cpu().numpy()
            info["final_obs"], info["_final_obs"] = obs.copy(), ended
            index = torch.nonzero(done).reshape(-1)
            restarted = self.adapter.reset_batch(env_idx=index)
            obs[ended] = self._observe({k: v[index] for k, v in restarted.items()})
            self._steps[index] = 0
        return obs, reward.cpu().numpy(), terminated.cpu().numpy(), truncated.cpu().numpy(), info

    def close(self, **kwargs):
        self.adapter.close()


def rollout_success(
    policy, env: gym.Env | gym.vector.VectorEnv, episodes: int, seed: int, progress: Progress = False, stream: str = "eval"
) -> dict:
    """Success rate, mean return and mean length of `policy.act` over `episodes` episodes,
    reset with RL seed `seed`'s evaluation seeds of `stream` (`qsgf.reset_seeds`, a range no
    collection draws from), listed as `reset_seeds`. An episode is a success when info["success"] holds
    at any step, and ends there, as robomimic's rollouts do (terminate_on_success), or at
    termination or the env's horizon. The policy's own draws (BCQ's action samples) come from
    torch's generator seeded by the episode's reset seed, so that an episode is the same
    whatever ran before it, in this process or another (`rollout_success_in_workers`); the
    caller's generator is left as it was. A vector env runs its envs' episodes side by side
    (`_vector_rollout_success`). `progress` (qsgf.progress): episodes done, with the success
    rate so far."""
    if episodes < 1:
        raise ValueError(f"eval.episodes must be >= 1, got {episodes}")
    seeds = evaluation_seeds(seed, episodes, stream)
    bar = progress_bar(episodes, "evaluation", progress, unit="episode")
    try:
        if isinstance(env, gym.vector.VectorEnv):
            return _vector_rollout_success(policy, env, episodes, seeds[0], bar)
        outcomes = rollout_episodes(policy, env, seeds, bar)
        return {**_summary(*zip(*outcomes), env), "reset_seeds": seeds}
    finally:
        bar.close()


def rollout_episodes(policy, env: gym.Env, reset_seeds: list[int], bar=None) -> list[tuple[bool, float, int]]:
    """(success, return, length) of one episode per reset seed, one after another (`rollout_success`)."""
    import torch

    outcomes = []
    with torch.random.fork_rng(devices=_cuda_devices(policy)):
        for reset_seed in reset_seeds:
            torch.manual_seed(reset_seed)
            obs, _ = env.reset(seed=reset_seed)
            done, ok, ret, t = False, False, 0.0, 0
            while not done:
                obs, r, term, trunc, info = env.step(policy.act(obs[None])[0])
                ok, ret, t = ok or bool(info.get("success", False)), ret + r, t + 1
                done = ok or term or trunc
                if bar is not None and t % 50 == 0 and outcomes:  # inside a long episode: the step it has reached
                    bar.set_postfix(success=f"{np.mean([o[0] for o in outcomes]):.2f}", step=t)
            outcomes.append((ok, float(ret), t))
            if bar is not None:
                _counted(bar, [o[0] for o in outcomes])
    return outcomes


def _cuda_devices(policy) -> list:
    """The CUDA devices whose generators the policy's draws use (forked with the CPU's)."""
    import torch

    if not torch.cuda.is_available():
        return []
    devices = {p.device for p in getattr(policy, "parameters", lambda: [])() if p.device.type == "cuda"}
    return sorted(devices, key=str)


def rollout_success_in_workers(
    load: tuple, episodes: int, seed: int, workers: int, progress: Progress = False, stream: str = "eval"
) -> dict:
    """`rollout_success` with the episodes split across `workers` spawned processes, each
    building its own policy and env by `load` = (function, args) -> (policy, env), picklable:
    the same episodes and, each episode's draws being its own, the same results as one
    process; lines say when each worker's share is done."""
    from qsgf.processes import process_pool, results

    if episodes < 1:
        raise ValueError(f"eval.episodes must be >= 1, got {episodes}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    seeds = evaluation_seeds(seed, episodes, stream)
    shares = [seeds[w::workers] for w in range(min(workers, episodes))]
    bar = progress_bar(len(shares), f"evaluation in {len(shares)} processes", progress, unit="share")
    try:
        with process_pool(len(shares)) as pool:
            done = results([pool.submit(_rollout_share, load, share) for share in shares])
            bar.update(len(shares))
    finally:
        bar.close()
    by_seed = {s: o for share, outcomes in zip(shares, done) for s, o in zip(share, outcomes[0])}
    outcomes = [by_seed[s] for s in seeds]
    return {**_summary(*zip(*outcomes), None), "horizon": done[0][1], "reset_seeds": seeds}


def _rollout_share(load: tuple, reset_seeds: list[int]) -> tuple[list[tuple[bool, float, int]], int | None]:
    function, args = load
    policy, env = function(*args)
    try:
        return rollout_episodes(policy, env, reset_seeds), getattr(env, "horizon", None)
    finally:
        env.close()


def _counted(bar, wins: list) -> None:
    bar.set_postfix(success=f"{np.mean(wins):.2f}")
    bar.update(1)


def _vector_rollout_success(policy, envs: gym.vector.VectorEnv, episodes: int, seed: int, bar) -> dict:
    """`rollout_success` on a same-step-autoresetting vector env: env j runs episodes j,
    j + num_envs, ... one after another, and the episodes past the last one are stepped but
    not counted, so that short (successful) episodes are not over-counted by finishing first.
    Every env is reset once, at the start, from `seed` (the simulator derives each env's seed
    from it, and its restarts draw from the envs' own generators: `reset_seeds` lists `seed`
    alone). An episode is counted when its env ends
    it (ManiSkill's tasks terminate at success); its return and length stop at its first
    success."""
    n = envs.num_envs
    quota = [len(range(j, episodes, n)) for j in range(n)]
    wins, returns, lengths = [], [], []
    ok, ret, t = np.zeros(n, bool), np.zeros(n), np.zeros(n, int)
    obs, _ = envs.reset(seed=seed)
    while any(quota):
        obs, r, term, trunc, info = envs.step(policy.act(obs))
        running = ~ok  # an episode's return and length stop at its first success
        ret, t = ret + r * running, t + running
        ok |= _successes(info, n)
        ended = np.asarray(term, bool) | np.asarray(trunc, bool)
        for j in np.flatnonzero(ended):
            if quota[j]:
                quota[j] -= 1
                wins.append(bool(ok[j]))
                returns.append(float(ret[j]))
                lengths.append(int(t[j]))
                _counted(bar, wins)
        ok[ended], ret[ended], t[ended] = False, 0.0, 0
    return {**_summary(wins, returns, lengths, envs), "reset_seeds": [seed]}


def _successes(info: dict, n: int) -> np.ndarray:
    """(n,) bool: info["success"] of a vector env's step, where it is given; for an env whose
    episode ended, gymnasium's vector envs keep that step's info in info["final_info"]."""
    found = np.zeros(n, bool)
    for part in (info, info.get("final_info") or {}):
        if "success" in part:
            found |= np.asarray(part["success"], bool) & np.asarray(part.get("_success", True), bool)
    return found


def _summary(wins: list, returns: list, lengths: list, env) -> dict[str, float]:
    return {
        "success_rate": float(np.mean(wins)),
        "return": float(np.mean(returns)),
        "length": float(np.mean(lengths)),
        "episodes": len(wins),
        "horizon": getattr(env, "horizon", None),
    }
