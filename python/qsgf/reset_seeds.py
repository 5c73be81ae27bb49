"""The simulator reset seeds of collection and of evaluation, from two ranges that cannot meet.

An episode's initial state is a function of its reset seed, so an evaluation whose seeds a
dataset never used starts from none of that dataset's initial states. Collection draws from
[0, COLLECTION_END) (`qsgf.data.collect` refuses settings that would reach past it);
evaluation from [EVALUATION_START, 2**32) (numpy's and ManiSkill's seeds are 32-bit), one
stream per purpose: the training-time evaluations and the final one ("eval", which `qsgf eval`
repeats), and the fresh episodes of the best-evaluated checkpoint ("selected"). Every dataset
records each episode's reset seed (`MultiViewDataset.reset_seeds`), and `qsgf.data.dataset.check_disjoint`
compares an evaluation's seeds with them before anything is rolled out.
"""

from __future__ import annotations

COLLECTION_END = 2**31
EVALUATION_START = 2**31
STREAMS = ("eval", "selected")
STREAM_WIDTH = 2**29  # seeds per stream: MAX_RL_SEED * SEED_STRIDE fits
SEED_STRIDE = 100_000  # the most evaluation episodes of one stream for one RL seed
MAX_RL_SEED = 4_999


def evaluation_seeds(rl_seed: int, episodes: int, stream: str = "eval") -> list[int]:
    """Reset seeds of `episodes` evaluation episodes of RL seed `rl_seed` in `stream`."""
    if stream not in STREAMS:
        raise ValueError(f"stream must be one of {STREAMS}, got {stream!r}")
    if not 0 <= rl_seed <= MAX_RL_SEED:
        raise ValueError(f"seed: an RL seed is 0..{MAX_RL_SEED} (evaluation reset seeds are drawn from it), got {rl_seed}")
    if not 1 <= episodes <= SEED_STRIDE:
        raise ValueError(f"eval.episodes must be 1..{SEED_STRIDE}, got {episodes}")
    first = EVALUATION_START + STREAMS.index(stream) * STREAM_WIDTH + rl_seed * SEED_STRIDE
    return list(range(first, first + episodes))


def check_collection_seed(largest: int) -> None:
    """Refuses collection settings whose largest reset seed reaches the evaluation range."""
    if largest >= COLLECTION_END:
        raise ValueError(
            f"seed: this collection would reset with seeds up to {largest}, past {COLLECTION_END - 1}, where evaluation's "
            "reset seeds begin; give a smaller --seed or fewer --episodes"
        )
