"""Overlap a non-JAX producer (file reading, OpenCV stereo) with the JAX stage.

A small thread pool runs the producer ahead of the consumer, at most
``max_pending`` frames ahead (a bounded queue, so memory stays bounded). OpenCV and
XLA both release the GIL while they compute, so the two stages run at the same
time and a sequence takes about as long as its slower stage, not their sum.
"""

from __future__ import annotations

import collections
import concurrent.futures
from typing import Callable, Iterable, Iterator, Sequence

__all__ = ["FrameError", "pipeline", "prefetch"]


class FrameError(RuntimeError):
    """The producer failed on one frame. ``index`` is its position in the input
    sequence, ``item`` the input itself; the original exception is ``__cause__``."""

    def __init__(self, index: int, item, error: BaseException):
        super().__init__(f"frame {index} ({item!r}): {type(error).__name__}: {error}")
        self.index = index
        self.item = item


def prefetch(fn: Callable, items: Iterable, *, workers: int = 2,
             max_pending: int | None = None) -> Iterator:
    """Yield ``fn(item)`` for every item, in input order, computed ahead in threads.

    At most ``max_pending`` (default ``2 * workers``) results are computed or waiting
    at any time. If ``fn`` raises, the results before it are yielded, then one
    :class:`FrameError` naming the frame; frames not yet started are cancelled.
    Closing the generator early (``break``) also cancels the work not yet started.
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    max_pending = 2 * workers if max_pending is None else int(max_pending)
    if max_pending < 1:
        raise ValueError(f"max_pending must be >= 1, got {max_pending}")
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=workers,
                                                 thread_name_prefix="jaxfuse-producer")
    pending: collections.deque = collections.deque()
    source = iter(enumerate(items))
    try:
        while True:
            while len(pending) < max_pending:
                nxt = next(source, None)
                if nxt is None:
                    break
                index, item = nxt
                pending.append((index, item, pool.submit(fn, item)))
            if not pending:
                return
            index, item, future = pending.popleft()
            try:
                result = future.result()
            except Exception as err:
                raise FrameError(index, item, err) from err
            yield result
    finally:
        for _, _, future in pending:
            future.cancel()
        pool.shutdown(wait=True, cancel_futures=True)


def pipeline(produce: Callable, consume: Callable[[Sequence], object], items: Iterable, *,
             batch_size: int, workers: int = 2, max_pending: int | None = None) -> Iterator:
    """Run ``consume(batch)`` on batches of ``produce(item)`` results, as produced.

    ``produce`` is the per-frame host stage (threads, see :func:`prefetch`);
    ``consume`` receives a list of up to ``batch_size`` produced frames, in input
    order (the last batch may be shorter), and is usually the JAX stage. Yields
    each ``consume`` result in order. ``max_pending`` defaults to one batch plus
    ``workers`` frames, so the producers fill the next batch while one is consumed.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if max_pending is None:
        max_pending = batch_size + workers
    batch = []
    for frame in prefetch(produce, items, workers=workers, max_pending=max_pending):
        batch.append(frame)
        if len(batch) == batch_size:
            yield consume(batch)
            batch = []
    if batch:
        yield consume(batch)
