"""Small YAML reading through OpenCV's ``cv2.FileStorage`` (no PyYAML dependency).

``FileStorage`` parses the YAML that calibration tools write: OpenCV's own files
(``!!opencv-matrix``), ROS ``camera_info`` files, and plain maps of numbers, strings
and (nested) lists. Anchors, multi-document files and the like are not supported.
"""

from __future__ import annotations

import cv2
import numpy as np

from ._common import require_file


def _to_python(node: cv2.FileNode):
    if node.isMap():
        return {key: _to_python(node.getNode(key)) for key in node.keys()}
    if node.isSeq():
        return [_to_python(node.at(i)) for i in range(node.size())]
    if node.isString():
        return node.string()
    if node.isInt() or node.isReal():
        return node.real()
    return None


def read_yaml(path, what: str) -> dict:
    """Top-level map of a YAML file as Python dicts, lists, floats and strings.

    Numbers become ``float``; an OpenCV ``!!opencv-matrix`` becomes a dict with
    ``rows``, ``cols``, ``dt`` and ``data``. Raises ``FileNotFoundError`` or a
    one-line ``ValueError`` naming ``what`` and the file.
    """
    path = require_file(path, what)
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_FORMAT_YAML)
    except (cv2.error, SystemError):
        raise ValueError(f"{path}: cannot parse the {what} as YAML") from None
    try:
        root = storage.root()
        if not storage.isOpened() or not root.isMap():
            raise ValueError(f"{path}: the {what} must be a YAML map of named entries")
        keys = root.keys()
        if len(set(keys)) != len(keys):
            raise ValueError(f"{path}: the {what} repeats a key")
        return _to_python(root)
    finally:
        storage.release()


def as_matrix(value, shape: tuple[int, int], *, name: str, where) -> np.ndarray:
    """A float64 matrix from a YAML value: ``{rows, cols, data}``, nested or flat list.

    ``shape`` is the expected ``(rows, cols)``; ``name`` and ``where`` (the file)
    go into the error message.
    """
    rows, cols = shape
    if isinstance(value, dict):
        if "data" not in value:
            raise ValueError(f"{where}: {name} needs 'rows', 'cols' and 'data' entries")
        declared = (value.get("rows"), value.get("cols"))
        if None not in declared and tuple(int(v) for v in declared) != tuple(shape):
            raise ValueError(f"{where}: {name} is {int(declared[0])}x{int(declared[1])}, "
                             f"expected {rows}x{cols}")
        value = value["data"]
    if isinstance(value, list) and value and all(isinstance(v, list) for v in value):
        if len(value) != rows or any(len(row) != cols for row in value):
            raise ValueError(f"{where}: {name} must be {rows} rows of {cols} numbers")
        value = [x for row in value for x in row]
    if not isinstance(value, list) or not all(isinstance(v, float) for v in value):
        raise ValueError(f"{where}: {name} must be a list of {rows * cols} numbers")
    if len(value) != rows * cols:
        raise ValueError(f"{where}: {name} has {len(value)} numbers, expected "
                         f"{rows * cols} ({rows}x{cols})")
    matrix = np.asarray(value, dtype=np.float64).reshape(rows, cols)
    if not np.all(np.isfinite(matrix)):
        raise ValueError(f"{where}: {name} contains non-finite numbers")
    return matrix
