"""Stack ragged frames (scans, clouds) by padding them to one capacity, with masks."""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

__all__ = ["Padded", "choose_capacity", "pad_points"]


class Padded(NamedTuple):
    """Frames stacked along a new leading axis.

    values: ``(T, C, *feature)`` the frames, padding rows set to ``fill``.
    mask: ``(T, C)`` bool, True on real rows.
    dropped: ``(T,)`` int, rows cut from each frame by ``overflow="truncate"`` (else 0).
    """

    values: np.ndarray
    mask: np.ndarray
    dropped: np.ndarray


def choose_capacity(counts: Sequence[int], *, multiple: int = 256) -> int:
    """The largest count rounded up to a multiple of ``multiple``.

    Choose the capacity once per sequence: every distinct capacity is a new shape,
    so a new compilation of each jitted kernel. Rounding up lets sequences of
    similar size share one.
    """
    if multiple < 1:
        raise ValueError(f"multiple must be >= 1, got {multiple}")
    counts = [int(c) for c in counts]
    if not counts:
        raise ValueError("no frames: cannot choose a capacity for an empty sequence")
    largest = max(max(counts), 1)
    return -(-largest // multiple) * multiple


def pad_points(frames: Sequence[np.ndarray], *, capacity: int | None = None,
               overflow: str = "raise", fill: float = 0.0, multiple: int = 256,
               dtype=None) -> Padded:
    """Pad ``T`` frames of shapes ``(N_t, *feature)`` to ``(T, C, *feature)`` plus masks.

    ``capacity=None`` takes :func:`choose_capacity` of the frame sizes (rounded up
    to ``multiple``). A frame longer than a given capacity raises ``ValueError``
    unless ``overflow="truncate"``, which keeps its first ``capacity`` rows (scan
    order) and reports the number cut in ``Padded.dropped``. The feature shape must
    agree across frames; their dtypes are promoted to a common one (float32 with float64
    frames: float64) unless ``dtype`` casts them (e.g. ``np.float32``).
    """
    if overflow not in ("raise", "truncate"):
        raise ValueError(f"overflow must be 'raise' or 'truncate', got {overflow!r}")
    arrays = [np.asarray(f) for f in frames]
    if not arrays:
        raise ValueError("no frames to pad: pass a non-empty sequence of (N, ...) arrays")
    feature = arrays[0].shape[1:]
    for t, a in enumerate(arrays):
        if a.ndim < 1 or a.shape[1:] != feature:
            raise ValueError(f"frame {t} has shape {a.shape}; every frame must be "
                             f"(N, {', '.join(map(str, feature))}) like frame 0")
    counts = np.array([a.shape[0] for a in arrays])
    if capacity is None:
        capacity = choose_capacity(counts, multiple=multiple)
    elif int(capacity) < 1:
        raise ValueError(f"capacity must be >= 1, got {capacity}")
    capacity = int(capacity)
    too_long = np.flatnonzero(counts > capacity)
    if too_long.size and overflow == "raise":
        t = int(too_long[0])
        raise ValueError(f"frame {t} has {counts[t]} points, more than capacity {capacity} "
                         f"({too_long.size} frame(s) too long, largest {counts.max()}); "
                         "raise the capacity or pass overflow='truncate'")
    out_dtype = np.result_type(*arrays) if dtype is None else np.dtype(dtype)
    values = np.full((len(arrays), capacity, *feature), fill, dtype=out_dtype)
    mask = np.zeros((len(arrays), capacity), dtype=bool)
    for t, a in enumerate(arrays):
        n = min(a.shape[0], capacity)
        values[t, :n] = a[:n]
        mask[t, :n] = True
    dropped = np.maximum(counts - capacity, 0).astype(np.int64)
    return Padded(values, mask, dropped)
