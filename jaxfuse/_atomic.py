"""Atomic file output: write to a temporary file beside the target, then rename.

A crash or Ctrl-C leaves either the old file or the new one, never half of one.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

__all__ = ["atomic_path", "write_json", "write_npz", "write_png", "write_text"]

_UMASK = os.umask(0o022)  # read once at import (os.umask is the only way to read it) ...
os.umask(_UMASK)  # ... and put back at once, before any thread writes files


@contextlib.contextmanager
def atomic_path(path, *, suffix: str | None = None):
    """Yield a temporary path in ``path``'s folder; rename it onto ``path`` on success."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise OSError(f"cannot write {path}: a file stands where its folder would be "
                      "(choose another path)") from None
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.",
                               suffix=suffix if suffix is not None else path.suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the usual mode
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_npz(path, *, compress: bool = False, **arrays) -> None:
    """Write ``arrays`` (by name) as an ``.npz``: stored as they are (the bytes of
    ``np.savez``), or deflated with ``compress=True`` (``np.savez_compressed``: on the
    KITTI x10 cloud 400 against 17 ms a frame, for 18 % fewer bytes)."""
    with atomic_path(path, suffix=".npz") as tmp:
        if compress:
            np.savez_compressed(tmp, **arrays)
        else:
            _savez_stored(tmp, arrays)


def _savez_stored(path, arrays: dict) -> None:
    """``np.savez(path, **arrays)``, each array's memory written as it is: ``np.savez``
    copies every array into a ``bytes`` first (with the GIL held: writer threads then
    stall the main one; ``benchmarks/range_speed.md``)."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED, allowZip64=True) as archive:
        for name, array in arrays.items():
            array = np.asanyarray(array)
            if array.dtype.hasobject:
                raise ValueError(f"{name}: object arrays cannot be stored in an .npz here")
            header = np.lib.format.header_data_from_array_1_0(array)
            # as numpy does: a Fortran-ordered array as it lies, any other in C order
            data = array.T if header["fortran_order"] else np.ascontiguousarray(array)
            with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array_header_1_0(member, header)
                member.write(data.reshape(-1).view(np.uint8).data)


def write_json(path, obj) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


def write_text(path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_png(path, image: np.ndarray) -> None:
    """Write an ``(H, W, 3)`` uint8 RGB (or ``(H, W)`` grey) image as PNG."""
    import cv2

    image = np.asarray(image)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise ValueError(f"{path}: could not encode image of shape {image.shape}")
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.tobytes())
