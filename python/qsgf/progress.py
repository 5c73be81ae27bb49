"""Progress of the long loops (collection, semantics, pretraining, RL): a tqdm bar at a
terminal; elsewhere (a log file, a pipe, a notebook's captured stderr), and where several jobs
share one output as `qsgf experiment`'s parallel cells do, one plain line every `every`
seconds with the count, the elapsed time and the ETA (prefixed with the job's label), which
writes no cursor codes into a log.

A loop's `progress` argument is True (a bar), False (nothing) or a label (lines).
"""

from __future__ import annotations

import sys
import time

Progress = bool | str


class _Lines:
    def __init__(self, total: int, desc: str, initial: int, unit: str, every: float):
        self.total, self.desc, self.n, self.unit, self.every = total, desc, initial, unit, every
        self.start_n, self.t0, self.last, self.postfix = initial, time.perf_counter(), time.perf_counter(), {}

    def update(self, n: int = 1) -> None:
        self.n += n
        if time.perf_counter() - self.last >= self.every:
            self._line()

    def set_postfix(self, **values) -> None:
        """What the next line adds; a line now when `every` seconds passed since the last
        (so that a long unit, an evaluation episode of hundreds of steps, still shows progress)."""
        self.postfix = values
        if time.perf_counter() - self.last >= self.every:
            self._line()

    def close(self) -> None:
        self._line()

    def _line(self) -> None:
        now = time.perf_counter()
        self.last, elapsed, done = now, now - self.t0, self.n - self.start_n
        eta = f", ETA {_clock(elapsed / done * (self.total - self.n))}" if done > 0 and self.total > self.n else ""
        extra = "".join(f", {k} {v}" for k, v in self.postfix.items())
        share = f" ({100 * self.n / self.total:.0f}%)" if self.total else ""
        print(f"{self.desc}: {self.n}/{self.total} {self.unit}s{share}, {_clock(elapsed)} elapsed{eta}{extra}", file=sys.stderr, flush=True)


def _clock(seconds: float) -> str:
    m, s = divmod(int(seconds), 60)
    return f"{m}m{s:02d}s" if m else f"{s}s"


def bar(total: int, desc: str, progress: Progress, initial: int = 0, unit: str = "step", every: float = 30.0):
    """A progress display with tqdm's `update`, `set_postfix` and `close`."""
    if isinstance(progress, str) and progress:
        return _Lines(total, f"{progress}: {desc}", initial, unit, every)
    if progress and not sys.stderr.isatty():
        return _Lines(total, desc, initial, unit, every)
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit=unit, disable=not progress, dynamic_ncols=True)
