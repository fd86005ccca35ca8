"""A progress line on stderr for long runs: frames done, frames/s, ETA."""

from __future__ import annotations

import sys
import time


class Progress:
    """``start(done, total)`` once, then ``update(done, total)`` after each batch.

    Prints at most every ``interval`` seconds (and always the last frame). The rate
    counts only frames computed in this process, so frames skipped by ``--resume``
    do not inflate it and the ETA stays honest after a restart.
    """

    def __init__(self, *, label: str = "frames", stream=None, interval: float = 1.0):
        self.label = label
        self.stream = sys.stderr if stream is None else stream
        self.interval = interval
        self._start = time.perf_counter()
        self._first_done = 0
        self._last_print = -float("inf")

    def start(self, done: int, total: int) -> None:
        self._start, self._first_done = time.perf_counter(), done
        resumed = f" ({done} already done, resuming)" if done else ""
        print(f"{self.label}: {total - done} of {total} to compute{resumed}",
              file=self.stream, flush=True)

    def update(self, done: int, total: int) -> None:
        now = time.perf_counter()
        if now - self._last_print < self.interval and done < total:
            return
        self._last_print = now
        rate = (done - self._first_done) / max(now - self._start, 1e-9)
        eta = _clock((total - done) / rate) if rate > 0 else "--"
        print(f"{self.label} {done}/{total} ({100 * done / max(total, 1):.0f}%)  "
              f"{rate:.2f} frames/s  ETA {eta}", file=self.stream, flush=True)


def _clock(seconds: float) -> str:
    seconds = int(round(seconds))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"
