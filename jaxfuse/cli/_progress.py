"""Progress of long runs on stderr, drawn by tqdm: frames done, frames/s, ETA."""

from __future__ import annotations

import os
import sys


def _width(stream) -> dict:
    """tqdm's size options: follow the terminal, or 100 x 24 where the terminal
    reports no size (a pseudo-terminal without one gives 0 x 0, where tqdm draws
    nothing)."""
    try:
        if os.get_terminal_size(stream.fileno()).columns < 20:
            return {"ncols": 100, "nrows": 24}
    except (AttributeError, OSError, ValueError):
        pass
    return {"dynamic_ncols": True}


class Progress:
    """``start(done, total)`` once, then ``update(done, total)`` after each batch.

    ``start`` prints one line (frames to compute, how many a ``--resume`` skips),
    always. The bar itself (tqdm: done/total, frames/s, ETA) is drawn only when
    ``stream`` is a terminal, so logs and pipes get no bar. Its rate counts only
    frames computed in this process (tqdm's ``initial``), so frames skipped by
    ``--resume`` do not inflate it and the ETA stays honest after a restart.
    """

    def __init__(self, *, label: str = "frames", stream=None, interval: float = 1.0):
        self.label = label
        self.stream = sys.stderr if stream is None else stream
        self.interval = interval
        self._bar = None

    def start(self, done: int, total: int) -> None:
        from tqdm import tqdm

        resumed = f" ({done} already done, resuming)" if done else ""
        print(f"{self.label}: {total - done} of {total} to compute{resumed}",
              file=self.stream, flush=True)
        self.close()
        tty = getattr(self.stream, "isatty", None)
        self._bar = tqdm(total=total, initial=done, desc=self.label, unit="frame",
                         file=self.stream, mininterval=self.interval,
                         disable=not (tty is not None and tty()), **_width(self.stream))

    def update(self, done: int, total: int) -> None:
        if self._bar is None:
            self.start(done, total)
        self._bar.update(done - self._bar.n)
        if done >= total:
            self.close()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
