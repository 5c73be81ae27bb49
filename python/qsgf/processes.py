"""Worker processes of `collect --workers`, `train-rl`'s `workers` and `qsgf experiment`'s
`workers`: each a fresh interpreter (multiprocessing's "spawn"), so that no simulator, GL
context, CUDA state or torch thread pool is inherited from the parent.

A fresh interpreter imports the parent's main script again before it runs its job; a script
that calls these functions with workers > 1 must therefore keep its top level under
`if __name__ == "__main__":`, or each worker runs the script again and stops.
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable

MAIN_GUARD = (
    'a script that runs workers > 1 must keep its top level under `if __name__ == "__main__":` '
    "(each worker imports the script again: Python's multiprocessing, 'spawn')"
)


def spawn_context():
    """The multiprocessing context of every worker process."""
    return multiprocessing.get_context("spawn")


def process_pool(workers: int, initializer: Callable[..., None] | None = None, initargs: tuple = ()) -> ProcessPoolExecutor:
    """A pool of `workers` spawned processes, each running `initializer(*initargs)` first."""
    return ProcessPoolExecutor(workers, mp_context=spawn_context(), initializer=initializer, initargs=initargs)


def results(futures: list[Future]) -> list[Any]:
    """The futures' results, in order. A pool one of whose processes stopped (killed, or a
    script without a main guard) raises one line saying so; on any error the jobs not started
    yet are cancelled, and those running end first."""
    try:
        return [f.result() for f in futures]
    except BrokenProcessPool:
        raise RuntimeError(f"workers: a worker process stopped (killed: out of memory?; or before its first job: {MAIN_GUARD})") from None
    except BaseException:
        for f in futures:
            f.cancel()
        raise
