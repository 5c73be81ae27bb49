"""Worker processes of `collect --workers`, `train-rl`'s `workers` and `qsgf experiment`'s
`workers`: each a fresh interpreter (multiprocessing's "spawn"), so that no simulator, GL
context, CUDA state or torch thread pool is inherited from the parent.

A fresh interpreter imports the parent's main script again before it runs its job; a script
that calls these functions with workers > 1 must therefore keep its top level under
`if __name__ == "__main__":`, or each worker runs the script again and stops.
"""

from __future__ import annotations

import multiprocessing

MAIN_GUARD = (
    'a script that runs workers > 1 must keep its top level under `if __name__ == "__main__":` '
    "(each worker imports the script again: Python's multiprocessing, 'spawn')"
)


def spawn_context():
    """The multiprocessing context of every worker process."""
    return multiprocessing.get_context("spawn")
