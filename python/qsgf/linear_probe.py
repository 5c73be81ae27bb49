"""Linear probing: how much of the scene a representation carries, read off by ridge regression.

For every step of a dataset the probe fits, on the training episodes, a ridge regression
from a feature vector to the task object's pose in the privileged state (its position, and
its orientation quaternion with the sign fixed so that w >= 0), and reports on the held-out
episodes the mean position error in millimetres and the mean angle between the predicted
(normalised) and the true orientation in degrees. Three feature vectors are fitted the same
way: z of the pretrained encoder, z of a randomly initialised encoder of the same
architecture (what the architecture alone gives), and the robot's proprioception (what the
gripper's own pose says about the object it holds). The ridge strength is chosen per feature
set by 5-fold cross-validation over training episodes.

Each feature set is also fitted and measured on the steps where the object still lies where the
episode placed it (`at_rest`: within 5 mm of its first position), reported as `at_rest_mm`: what
a policy must read off z before the grasp, where proprioception says nothing of the object (once
it is held, the gripper's position gives most of it away).

The command around it, with the z swap beside the probe, is qsgf.probe.
"""

from __future__ import annotations

import os

import numpy as np
import torch

from qsgf.model.views import Views

ALPHAS = tuple(10.0**k for k in range(-4, 5))


def ridge_fit(X: np.ndarray, Y: np.ndarray, alpha: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """min_W ||Xs W - (Y - mean Y)||^2 + alpha ||W||^2 on standardised X: (mean X, std X, W, mean Y)."""
    mx, sx = X.mean(0), X.std(0)
    sx = np.where(sx < 1e-12, 1.0, sx)
    Xs = (X - mx) / sx
    my = Y.mean(0)
    W = np.linalg.solve(Xs.T @ Xs + alpha * np.eye(X.shape[1]), Xs.T @ (Y - my))
    return mx, sx, W, my


def ridge_predict(model: tuple[np.ndarray, ...], X: np.ndarray) -> np.ndarray:
    mx, sx, W, my = model
    return (X - mx) / sx @ W + my


def choose_alpha(X: np.ndarray, Y: np.ndarray, groups: np.ndarray, folds: int = 5, alphas: tuple[float, ...] = ALPHAS) -> float:
    """The ridge strength with the least held-out squared error (Y standardised) over `folds`
    splits of the distinct `groups` (episodes), so that no episode is on both sides."""
    names = np.unique(groups)
    folds = min(folds, len(names))
    if folds < 2:
        return 1.0
    Ys = (Y - Y.mean(0)) / np.where(Y.std(0) < 1e-12, 1.0, Y.std(0))
    chunks = np.array_split(names, folds)
    errors = []
    for alpha in alphas:
        err = 0.0
        for held in chunks:
            test = np.isin(groups, held)
            model = ridge_fit(X[~test], Ys[~test], alpha)
            err += float(((ridge_predict(model, X[test]) - Ys[test]) ** 2).sum())
        errors.append(err)
    return float(alphas[int(np.argmin(errors))])


def pose_slices(layout: list[tuple[str, int]]) -> tuple[slice, slice | None]:
    """Where the task object's absolute position (the first `*_pos` piece that is not a
    relative `*_to_*` one) and orientation (likewise `*_quat`) sit in the object state."""
    position = orientation = None
    start = 0
    for name, length in layout:
        absolute = "_to_" not in name
        if absolute and position is None and name.endswith("_pos") and length == 3:
            position = slice(start, start + 3)
        if absolute and orientation is None and name.endswith("_quat") and length == 4:
            orientation = slice(start, start + 4)
        start += length
    if position is None:
        raise ValueError(f"dataset: its object_layout {layout} names no object position (a '*_pos' piece of 3)")
    return position, orientation


def canonical_quaternions(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (x, y, z, w) with w >= 0: q and -q are the same rotation, and a linear
    fit needs one of the two."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    return np.where(q[:, 3:4] < 0, -q, q)


def angle_between(q_pred: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """Rotation angle in degrees between each predicted (not necessarily unit) and true quaternion."""
    qp = q_pred / np.maximum(np.linalg.norm(q_pred, axis=1, keepdims=True), 1e-12)
    qt = q_true / np.linalg.norm(q_true, axis=1, keepdims=True)
    dot = np.clip(np.abs((qp * qt).sum(1)), 0.0, 1.0)
    return np.degrees(2.0 * np.arccos(dot))


def probe_features(
    features: np.ndarray, position: np.ndarray, orientation: np.ndarray | None, episode: np.ndarray, train: np.ndarray
) -> dict[str, float]:
    """Ridge from `features` (N, F) to the object position (N, 3) metres and orientation (N, 4),
    fitted on the rows `train` (bool), measured on the others."""
    targets = position if orientation is None else np.concatenate([position, canonical_quaternions(orientation)], 1)
    alpha = choose_alpha(features[train], targets[train], episode[train])
    pred = ridge_predict(ridge_fit(features[train], targets[train], alpha), features[~train])
    test = targets[~train]
    out = {"position_mm": float(1000.0 * np.linalg.norm(pred[:, :3] - test[:, :3], axis=1).mean()), "alpha": alpha}
    if orientation is not None:
        out["orientation_deg"] = float(angle_between(pred[:, 3:], test[:, 3:]).mean())
    return out


REST_TOLERANCE = 0.005  # metres: an object closer than this to its first position is at rest


def at_rest(position: np.ndarray, episode: np.ndarray, tolerance: float = REST_TOLERANCE) -> np.ndarray:
    """(N,) bool: the rows where the object lies within `tolerance` metres of its position at
    the first row of the same episode (rows of an episode are consecutive steps)."""
    first = np.zeros(len(episode), dtype=bool)
    first[0] = True
    first[1:] = episode[1:] != episode[:-1]
    start = np.maximum.accumulate(np.where(first, np.arange(len(episode)), 0))
    return np.linalg.norm(position - position[start], axis=1) < tolerance


def probe_scores(
    features: np.ndarray, position: np.ndarray, orientation: np.ndarray | None, episode: np.ndarray, train: np.ndarray
) -> dict[str, float]:
    """`probe_features` on every row, and `at_rest_mm`: the position error of the same probe
    fitted and measured only on the rows `at_rest` (left out when fewer than 2 training or 1
    held-out episode have such rows)."""
    out = probe_features(features, position, orientation, episode, train)
    rest = at_rest(position, episode)
    if len(np.unique(episode[rest & train])) >= 2 and (rest & ~train).any():
        out["at_rest_mm"] = probe_features(features[rest], position[rest], None, episode[rest], train[rest])["position_mm"]
    return out


def _encode(omega, views: Views, device: torch.device, chunk: int = 64) -> np.ndarray:
    with torch.no_grad(), torch.autocast(device.type, enabled=False):
        return torch.cat([omega(*piece.to(device)).float().cpu() for piece in views.chunks(chunk)]).numpy()


class ProbeData:
    """The episodes of a probe dataset, read once: the views of an encoder's input cameras, the
    object's position and orientation, the proprioception, and which rows are held out (the
    last `holdout` fraction of the episodes). `score(omega)` probes any encoder of those
    cameras on them: the pretraining calls it at every evaluation."""

    def __init__(
        self, dataset: str | os.PathLike, input_views: list[int], ring_views: int, holdout: float = 0.2, argument: str = "dataset"
    ):
        from qsgf.data.dataset import DatasetError, MultiViewDataset

        if not 0.0 < holdout < 1.0:
            raise ValueError(f"holdout must be a fraction in (0, 1), got {holdout}")
        self.dataset = str(dataset)
        try:
            ds = MultiViewDataset(dataset)
        except DatasetError as err:
            raise DatasetError(f"{argument}: {err}") from None
        with ds:
            self.attrs = ds.attrs
            layout = [tuple(piece) for piece in self.attrs.get("object_layout", [])]
            if not layout:
                raise ValueError(f"{argument}: {dataset} has no object_layout (collect it with this qsgf from a robosuite task)")
            episodes = len(ds)
            if episodes < 3:
                raise ValueError(f"{argument}: the probe needs >= 3 episodes (train folds and held-out ones), {dataset} has {episodes}")
            cols = ds.ring_columns(input_views, ring_views)
            # The cameras' arrays as stored (uint8 colours): made into float views per episode when scored.
            self.steps, proprio, objects, episode = [], [], [], []
            for i in range(episodes):
                ep = ds.episode(i)
                if "object" not in ep:
                    raise ValueError(f"{argument}: episode {i} of {dataset} stores no object state")
                self.steps.append({k: ep[k][:, cols] for k in Views._fields})
                proprio.append(ep["proprio"])
                objects.append(ep["object"])
                episode.append(np.full(len(ep["object"]), i))
        self.episode = np.concatenate(episode)
        self.proprio = np.concatenate(proprio).astype(np.float64)
        obj = np.concatenate(objects).astype(np.float64)
        pos_slice, quat_slice = pose_slices(layout)
        self.position, self.orientation = obj[:, pos_slice], (obj[:, quat_slice] if quat_slice is not None else None)
        self.episodes, self.held = episodes, max(1, int(round(holdout * episodes)))
        self.train = self.episode < episodes - self.held

    def score(self, omega, device: torch.device) -> dict[str, float]:
        """The probe of the features z = omega(views) of every step."""
        z = np.concatenate([_encode(omega, Views.of_steps(steps), device) for steps in self.steps]).astype(np.float64)
        return self.score_features(z)

    def score_features(self, features: np.ndarray) -> dict[str, float]:
        return probe_scores(features, self.position, self.orientation, self.episode, self.train)

    def info(self) -> dict:
        test = ~self.train
        return {
            "dataset": self.dataset,
            "env_id": self.attrs["env_id"],
            "train_episodes": self.episodes - self.held,
            "heldout_episodes": self.held,
            "heldout_steps": int(test.sum()),
            "object_position_std_mm": float(1000.0 * np.linalg.norm(self.position[test] - self.position[test].mean(0), axis=1).mean()),
        }
