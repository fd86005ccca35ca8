"""YAML reading: PyYAML for every file OpenCV did not write, ``cv2.FileStorage`` for
OpenCV's own.

OpenCV's ``FileStorage`` starts every file with a ``%YAML`` directive (``%YAML:1.0``,
which PyYAML refuses, before OpenCV 4; ``%YAML 1.2`` since) and writes
``!!opencv-matrix`` maps; such files are read by OpenCV itself. Any other file (ROS
``camera_info``, hand-written transforms, driver calibrations) is read by PyYAML's
safe loader, where ``!!opencv-matrix`` is accepted as a plain map and a repeated key
is an error rather than a silent overwrite.
"""

from __future__ import annotations

import cv2
import numpy as np
import yaml

from ._common import require_file

_OPENCV_HEADER = b"%YAML"  # FileStorage's first line; ROS and hand-written files have none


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


class _Repeated(Exception):
    pass


class _Loader(yaml.SafeLoader):
    """Safe loading; ``!!opencv-matrix`` as a map; repeated keys refused."""

    def construct_mapping(self, node, deep=False):
        keys = [self.construct_object(k, deep=True) for k, _ in node.value]
        if len(set(map(str, keys))) != len(keys):
            raise _Repeated(f"line {node.start_mark.line + 1}")
        return super().construct_mapping(node, deep=deep)


_Loader.add_constructor("tag:yaml.org,2002:opencv-matrix",
                        lambda loader, node: loader.construct_mapping(node, deep=True))


def _numbers_as_float(value):
    """Numbers as ``float`` everywhere (as FileStorage gives them), bools kept."""
    if isinstance(value, dict):
        return {k: _numbers_as_float(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_numbers_as_float(v) for v in value]
    if isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def _read_opencv(path, what: str) -> dict:
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_FORMAT_YAML)
    except (cv2.error, SystemError):
        raise ValueError(f"{path}: cannot parse the {what} as OpenCV YAML") from None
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


def read_yaml(path, what: str) -> dict:
    """Top-level map of a YAML file as Python dicts, lists, floats and strings.

    Numbers become ``float``; an OpenCV ``!!opencv-matrix`` becomes a dict with
    ``rows``, ``cols``, ``dt`` and ``data``. Raises ``FileNotFoundError`` or a
    one-line ``ValueError`` naming ``what`` and the file.
    """
    path = require_file(path, what)
    blob = path.read_bytes()
    if blob.lstrip().startswith(_OPENCV_HEADER):
        return _read_opencv(path, what)
    try:
        doc = yaml.load(blob.decode("utf-8"), Loader=_Loader)  # noqa: S506 - a SafeLoader
    except _Repeated as err:
        raise ValueError(f"{path}: the {what} repeats a key ({err})") from None
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        mark = getattr(err, "problem_mark", None)
        where = f"line {mark.line + 1}: " if mark is not None else ""
        problem = getattr(err, "problem", None) or str(err).splitlines()[0]
        raise ValueError(f"{path}: cannot parse the {what} as YAML ({where}{problem})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: the {what} must be a YAML map of named entries")
    return _numbers_as_float(doc)


def _count(v) -> bool:
    """A YAML number that is a whole, non-negative count (YAML numbers load as float)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) \
        and v >= 0 and float(v).is_integer()


def as_matrix(value, shape: tuple[int, int], *, name: str, where,
              finite: bool = True) -> np.ndarray:
    """A float64 matrix from a YAML value: ``{rows, cols, data}``, nested or flat list.

    ``shape`` is the expected ``(rows, cols)``; ``name`` and ``where`` (the file)
    go into the error message. ``finite=False`` lets NaN and infinities through (for
    entries where they mean "unknown", never for a calibration's matrices).
    """
    rows, cols = shape
    if isinstance(value, dict):
        if "data" not in value:
            raise ValueError(f"{where}: {name} needs 'rows', 'cols' and 'data' entries")
        declared = (value.get("rows"), value.get("cols"))
        if any(v is not None and not _count(v) for v in declared):
            raise ValueError(f"{where}: {name}'s rows and cols must be whole numbers, got "
                             f"{declared[0]!r} and {declared[1]!r}")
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
    if finite and not np.all(np.isfinite(matrix)):
        raise ValueError(f"{where}: {name} contains non-finite numbers")
    return matrix
