"""PCD (Point Cloud Library) files in all three encodings, and binary PLY output.

Reading is plain numpy: the header gives a structured dtype; ``ascii`` is parsed as
text, ``binary`` is the packed row-major records, ``binary_compressed`` is one LZF
block holding one plane per field, as PCL writes it (needs the ``lzf`` module, installed with
``pip install "jaxfuse[io]"``).
"""

from __future__ import annotations

import io
import struct
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._checks import check_shape
from .._atomic import atomic_path
from ._common import require_file

__all__ = ["PointCloud", "read_pcd", "read_ply", "write_pcd", "write_ply"]

_HEADER_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT",
                "VIEWPOINT", "POINTS", "DATA")
_ENCODINGS = ("ascii", "binary", "binary_compressed")
_MAX_HEADER_BYTES = 64 * 1024


@dataclass(frozen=True)
class PointCloud:
    """A point cloud read from a file, NaN points removed.

    Attributes:
        points: ``(N, 3)`` float32 x, y, z in the file's frame (metres).
        fields: every field of the file by name, ``(N,)`` or ``(N, count)``, in the
            file's dtype (x, y, z included; padding fields ``_`` dropped).
        ring: ``(N,)`` int32 laser index from a ``ring`` or ``channel`` field, else None.
        intensity: ``(N,)`` float32 from an ``intensity`` field, else None.
        index: ``(N,)`` int64 position of each kept point in the file's row-major
            ``(height, width)`` grid, so organized clouds can be rebuilt
            (default ``arange(N)``).
        shape: ``(height, width)`` as stored in the file (default ``(1, N)``).
        colors: ``(N, 3)`` uint8 RGB from a packed ``rgb`` or ``rgba`` field (4 bytes a
            point, blue first, as PCL's ``PointXYZRGB`` and Open3D store colour), else None.
    """

    points: np.ndarray
    fields: dict
    ring: np.ndarray | None = None
    intensity: np.ndarray | None = None
    index: np.ndarray | None = None
    shape: tuple[int, int] | None = None
    colors: np.ndarray | None = None

    def __post_init__(self):
        if self.index is None:
            object.__setattr__(self, "index", np.arange(len(self.points)))
        if self.shape is None:
            object.__setattr__(self, "shape", (1, len(self.points)))

    def __len__(self) -> int:
        return len(self.points)


def _field_dtype(path, name: str, size: int, kind: str) -> np.dtype:
    kinds = {"F": "f", "U": "u", "I": "i"}
    if kind not in kinds or size not in ((4, 8) if kind == "F" else (1, 2, 4, 8)):
        raise ValueError(f"{path}: field {name!r} has unsupported TYPE {kind} SIZE {size}")
    return np.dtype(f"<{kinds[kind]}{size}")


def _parse_header(path: Path, blob: bytes) -> tuple[dict, int]:
    """Return (header dict, byte offset of the data) from the start of a PCD file."""
    header: dict[str, list[str]] = {}
    offset = 0
    while True:
        end = blob.find(b"\n", offset)
        if end < 0 or end > _MAX_HEADER_BYTES:
            raise ValueError(f"{path}: not a PCD file (no DATA line in the header)")
        line = blob[offset:end].decode("ascii", errors="replace").strip()
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        if key not in _HEADER_KEYS:
            raise ValueError(f"{path}: not a PCD file (unexpected header line {line[:40]!r})")
        header[key] = values
        if key == "DATA":
            return header, offset


def _layout(path: Path, header: dict) -> tuple[np.dtype, int, tuple[int, int]]:
    for key in ("FIELDS", "SIZE", "TYPE", "DATA"):
        if key not in header:
            raise ValueError(f"{path}: PCD header has no {key} line")
    names, sizes, types = header["FIELDS"], header["SIZE"], header["TYPE"]
    counts = header.get("COUNT", ["1"] * len(names))
    if not (len(names) == len(sizes) == len(types) == len(counts)):
        raise ValueError(f"{path}: PCD header FIELDS/SIZE/TYPE/COUNT lengths differ")
    try:
        width = int(header.get("WIDTH", ["0"])[0])
        height = int(header.get("HEIGHT", ["1"])[0])
        n = int(header["POINTS"][0]) if "POINTS" in header else width * height
        sizes, counts = [int(s) for s in sizes], [int(c) for c in counts]
    except (ValueError, IndexError):
        raise ValueError(f"{path}: PCD header has a non-integer "
                         "WIDTH/HEIGHT/POINTS/SIZE/COUNT") from None
    if min(width, height, n) < 0 or min(counts, default=1) < 1:
        raise ValueError(f"{path}: PCD header has a negative WIDTH/HEIGHT/POINTS or a COUNT "
                         "below 1")
    if width * height != n:
        raise ValueError(f"{path}: PCD header WIDTH x HEIGHT = {width * height} but POINTS = {n}")
    dup = next((name for i, name in enumerate(names) if name != "_" and name in names[:i]),
               None)
    if dup is not None:
        raise ValueError(f"{path}: PCD header names field {dup!r} twice")
    wide = [name for name, count in zip(names, counts) if name in "xyz" and count != 1]
    if wide:
        raise ValueError(f"{path}: field {wide[0]!r} has COUNT above 1; x, y and z hold one "
                         "value a point")
    entries = []
    for i, (name, size, kind, count) in enumerate(zip(names, sizes, types, counts)):
        dt = _field_dtype(path, name, size, kind)
        # Padding fields may repeat; give them unique names, dropped after reading.
        key = f"_pad{i}" if name == "_" else name
        entries.append((key, dt, (count,)) if count > 1 else (key, dt))
    return np.dtype(entries), n, (height, width)


def _read_ascii(path, body: bytes, dtype: np.dtype, n: int) -> np.ndarray:
    if n == 0:
        return np.empty(0, dtype=dtype)
    try:
        records = np.loadtxt(io.BytesIO(body), dtype=dtype, ndmin=1, comments=None)
    except ValueError as err:
        raise ValueError(f"{path}: corrupt ascii PCD data ({err})") from None
    if len(records) != n:
        raise ValueError(f"{path}: ascii PCD has {len(records)} points, header says {n} "
                         "(truncated file?)")
    return records


def _read_binary(path, body: bytes, dtype: np.dtype, n: int) -> np.ndarray:
    need = n * dtype.itemsize
    if len(body) < need:
        raise ValueError(f"{path}: binary PCD data has {len(body)} bytes, expected {need} "
                         f"for {n} points (truncated file)")
    extra = (len(body) - need) // dtype.itemsize
    if extra:  # (less than a point beyond is padding, a newline)
        warnings.warn(f"{path}: binary PCD data holds {extra} points more than its header's "
                      f"{n}; read {n}, as POINTS says (fix the header to read them all)")
    return np.frombuffer(body, dtype=dtype, count=n).copy()


def _read_compressed(path, body: bytes, dtype: np.dtype, n: int) -> np.ndarray:
    try:
        import lzf
    except ImportError:
        raise ImportError(f"{path}: reading binary_compressed PCD needs the 'lzf' module: "
                          'pip install "jaxfuse[io]"') from None
    if len(body) < 8:
        raise ValueError(f"{path}: binary_compressed PCD is truncated (no size words)")
    packed, unpacked = struct.unpack("<II", body[:8])
    if unpacked != n * dtype.itemsize:
        raise ValueError(f"{path}: binary_compressed PCD holds {unpacked} bytes, expected "
                         f"{n * dtype.itemsize} for {n} points (corrupt header or data)")
    if len(body) < 8 + packed:
        raise ValueError(f"{path}: binary_compressed PCD data has {len(body) - 8} bytes, "
                         f"expected {packed} (truncated file)")
    try:
        raw = lzf.decompress(body[8:8 + packed], unpacked) if unpacked else b""
    except ValueError:
        raw = None
    if raw is None or len(raw) != unpacked:
        raise ValueError(f"{path}: binary_compressed PCD data does not decompress (corrupt file)")
    # Column-major: all values of field 0, then all of field 1, ...
    records = np.empty(n, dtype=dtype)
    start = 0
    for name in dtype.names:
        sub = dtype.fields[name][0]
        nbytes = n * sub.itemsize
        column = np.frombuffer(raw, dtype=sub.base, count=n * max(1, int(np.prod(sub.shape))),
                               offset=start)
        records[name] = column.reshape((n, *sub.shape))
        start += nbytes
    return records


def read_pcd(path) -> PointCloud:
    """Read a PCD file (``ascii``, ``binary`` or ``binary_compressed``).

    Points whose x, y or z is not finite (the holes of organized clouds) are dropped
    together with their other fields; ``index`` keeps where each survivor came from.
    ``ring`` comes from a field named ``ring`` or, failing that, ``channel``.
    """
    path = require_file(path, "PCD file")
    blob = path.read_bytes()
    header, offset = _parse_header(path, blob)
    dtype, n, shape = _layout(path, header)
    for axis in "xyz":
        if axis not in dtype.names:
            raise ValueError(f"{path}: PCD has no {axis!r} field "
                             f"(fields: {', '.join(dtype.names)})")
    encoding = header["DATA"][0].lower() if header["DATA"] else ""
    readers = {"ascii": _read_ascii, "binary": _read_binary,
               "binary_compressed": _read_compressed}
    if encoding not in readers:
        raise ValueError(f"{path}: unknown PCD encoding {encoding!r} (expected one of "
                         f"{', '.join(_ENCODINGS)})")
    records = readers[encoding](path, blob[offset:], dtype, n)

    xyz = np.stack([records[a] for a in "xyz"], axis=1).astype(np.float32)
    keep = np.isfinite(xyz).all(axis=1)
    index = np.flatnonzero(keep)
    fields = {name: np.ascontiguousarray(records[name][keep]) for name in dtype.names
              if not name.startswith("_pad")}
    ring_name = next((k for k in ("ring", "channel") if k in fields), None)
    ring = per_point(path, fields, ring_name)
    if ring is not None:
        if not np.isfinite(ring).all():
            raise ValueError(f"{path}: field {ring_name!r} holds NaN or infinite laser ids")
        ring = ring.astype(np.int32)
    intensity = per_point(path, fields, "intensity")
    if intensity is not None:
        intensity = intensity.astype(np.float32)
        if not np.isfinite(intensity).all():  # (of the points kept: finite x, y, z)
            raise ValueError(f"{path}: field 'intensity' holds NaN or infinite values at "
                             f"{int((~np.isfinite(intensity)).sum())} points with finite x, "
                             "y, z")
    return PointCloud(xyz[keep], fields, ring, intensity, index, shape,
                      _unpack_rgb(path, fields))


def _colors_u8(colors, points: np.ndarray) -> np.ndarray:
    """``(N, 3)`` colours as uint8 RGB (floats in [0, 1] scaled by 255), checked against
    the ``(N, 3)`` points."""
    colors = np.asarray(colors)
    if colors.shape != points.shape:
        raise ValueError(f"colors must have shape {points.shape}, got {colors.shape}")
    if colors.dtype.kind == "f":
        colors = np.round(np.clip(colors, 0.0, 1.0) * 255.0)
    return colors.astype(np.uint8)


def _pack_rgb(colors: np.ndarray) -> np.ndarray:
    """``(N, 3)`` uint8 RGB -> ``(N,)`` float32 whose four bytes are blue, green, red and
    0: the packed ``rgb`` field PCL, Open3D and RViz read colour from."""
    packed = np.zeros((len(colors), 4), np.uint8)
    packed[:, :3] = colors[:, ::-1]
    return packed.view("<f4")[:, 0]


def _unpack_rgb(path, fields: dict) -> np.ndarray | None:
    """The ``(N, 3)`` uint8 RGB of a packed ``rgb`` (or ``rgba``) field, None without one."""
    name = next((k for k in ("rgb", "rgba") if k in fields), None)
    values = per_point(path, fields, name)
    if values is None:
        return None
    if values.dtype.itemsize != 4:
        raise ValueError(f"{path}: field {name!r} has {values.dtype.itemsize} bytes a point; "
                         "a packed colour has 4")
    return np.ascontiguousarray(values).view(np.uint8).reshape(-1, 4)[:, 2::-1].copy()


def per_point(path, fields: dict, name: str | None) -> np.ndarray | None:
    """``fields[name]`` ``(N,)`` (None where absent), or a one-line ``ValueError`` naming
    ``path`` when the field holds several values a point (``COUNT`` above 1)."""
    if name is None or name not in fields:
        return None
    values = fields[name]
    if values.ndim != 1:
        raise ValueError(f"{path}: field {name!r} has COUNT {values.shape[1]}; one value a "
                         "point expected")
    return values


def _pcd_type(dt: np.dtype) -> tuple[str, int]:
    kind = {"f": "F", "u": "U", "i": "I", "b": "U"}.get(dt.kind)
    if kind is None:
        raise ValueError(f"cannot store dtype {dt} in a PCD file")
    return kind, dt.itemsize


def write_pcd(path, points, fields: dict | None = None, *, colors=None,
              compress: bool = False) -> None:
    """Write a binary PCD atomically (PCL, Open3D and ROS tools read it).

    Args:
        path: output file.
        points: ``(N, 3)`` x, y, z, stored as float32.
        fields: optional extra per-point arrays by name, ``(N,)`` or ``(N, count)``,
            stored in their own dtype (e.g. ``{"intensity": f32, "ring": u16}``; bool
            as uint8).
        colors: optional ``(N, 3)`` uint8 RGB (floats in [0, 1] are scaled by 255), one
            packed float ``rgb`` field after x, y, z: PCL's ``PointXYZRGB`` layout, whose
            colours Open3D and RViz show.
        compress: ``DATA binary_compressed`` (PCL's LZF of each field's column; needs
            the ``lzf`` module, ``pip install "jaxfuse[io]"``) instead of ``binary``.
            On float coordinates LZF saves about 1 %, so it is rarely worth it.
    """
    points = np.asarray(points)
    check_shape(points, (None, 3), "points")
    columns = {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2]}
    columns = {k: v.astype(np.float32, copy=False) for k, v in columns.items()}
    if colors is not None:
        columns["rgb"] = _pack_rgb(_colors_u8(colors, points))
    for name, values in (fields or {}).items():
        values = np.asarray(values)
        if name in columns or not name.isidentifier():
            raise ValueError(f"bad PCD field name {name!r} (duplicate or not an identifier)")
        if values.dtype == np.bool_:
            values = values.view(np.uint8)
        if values.shape[:1] != (len(points),) or values.ndim > 2:
            raise ValueError(f"field {name!r} has shape {values.shape}, expected "
                             f"({len(points)},) or ({len(points)}, count)")
        columns[name] = values
    types = [_pcd_type(v.dtype) for v in columns.values()]
    counts = [int(np.prod(v.shape[1:])) for v in columns.values()]
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(columns)}\n"
        f"SIZE {' '.join(str(s) for _, s in types)}\n"
        f"TYPE {' '.join(t for t, _ in types)}\n"
        f"COUNT {' '.join(str(c) for c in counts)}\n"
        f"WIDTH {len(points)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {len(points)}\nDATA {'binary_compressed' if compress else 'binary'}\n"
    ).encode("ascii")
    if compress:
        body = _compressed_body(columns)
    else:  # row-major records: x y z f1 f2 ...
        entries = [(k, v.dtype.newbyteorder("<"), v.shape[1:]) for k, v in columns.items()]
        body = np.empty(len(points), dtype=entries)
        for name, values in columns.items():
            body[name] = values
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(header)
        f.write(body.view(np.uint8) if isinstance(body, np.ndarray) else body)


def _compressed_body(columns: dict) -> bytes:
    """PCL's ``binary_compressed`` data: packed and unpacked sizes (uint32), then one LZF
    block holding each field's values in turn (column-major)."""
    try:
        import lzf
    except ImportError:
        raise ImportError('writing binary_compressed PCD needs the \'lzf\' module: '
                          'pip install "jaxfuse[io]"') from None
    raw = b"".join(np.ascontiguousarray(v, dtype=v.dtype.newbyteorder("<")).tobytes()
                   for v in columns.values())
    # LZF can grow incompressible data a little; give it room, as PCL does
    packed = lzf.compress(raw, len(raw) + len(raw) // 16 + 64) if raw else b""
    if packed is None:
        raise ValueError("LZF could not compress the PCD data")
    return struct.pack("<II", len(packed), len(raw)) + packed


def write_ply(path, points, colors=None, *, intensity=None) -> None:
    """Write a binary little-endian PLY atomically.

    Args:
        path: output file.
        points: ``(N, 3)`` x, y, z, stored as float32.
        colors: optional ``(N, 3)`` uint8 RGB (floats in [0, 1] are scaled by 255).
        intensity: optional ``(N,)``, stored as a float ``intensity`` property (a scalar
            field in CloudCompare; Open3D skips it).
    """
    points = np.asarray(points)
    check_shape(points, (None, 3), "points")
    entries = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    props = "property float x\nproperty float y\nproperty float z\n"
    if colors is not None:
        colors = _colors_u8(colors, points)
        entries += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        props += "property uchar red\nproperty uchar green\nproperty uchar blue\n"
    if intensity is not None:
        intensity = np.asarray(intensity)
        check_shape(intensity, (len(points),), "intensity")
        entries.append(("intensity", "<f4"))
        props += "property float intensity\n"
    records = np.empty(len(points), dtype=entries)
    for i, axis in enumerate("xyz"):
        records[axis] = points[:, i]
    if colors is not None:
        for i, channel in enumerate(("red", "green", "blue")):
            records[channel] = colors[:, i]
    if intensity is not None:
        records["intensity"] = intensity
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(points)}\n"
              f"{props}end_header\n")
    with atomic_path(path) as tmp:
        tmp.write_bytes(header.encode("ascii") + records.tobytes())


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "<i2",
              "int16": "<i2", "ushort": "<u2", "uint16": "<u2", "int": "<i4", "int32": "<i4",
              "uint": "<u4", "uint32": "<u4", "float": "<f4", "float32": "<f4",
              "double": "<f8", "float64": "<f8"}


def read_ply(path) -> dict:
    """The vertices of a binary little-endian PLY (as :func:`write_ply` writes, and Open3D
    and CloudCompare): ``{property: (N,) array}``, such as ``x``, ``y``, ``z``, ``red``.
    Refuses ASCII or big-endian files and files with other elements (faces) in one line."""
    path = require_file(path, "PLY file")
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    lines = data[:max(end, 0)].decode("ascii", "replace").splitlines()
    if end < 0 or not lines or lines[0] != "ply":
        raise ValueError(f"{path}: not a PLY file (no 'ply' ... 'end_header' header)")
    if "format binary_little_endian 1.0" not in lines:
        raise ValueError(f"{path}: only binary little-endian PLY is read; convert it (e.g. "
                         "Open3D's write_point_cloud)")
    elements = [line.split() for line in lines if line.startswith("element ")]
    if len(elements) != 1 or elements[0][1] != "vertex":
        raise ValueError(f"{path}: expected one 'element vertex', got "
                         f"{[e[1] for e in elements]}")
    props = [line.split() for line in lines if line.startswith("property ")]
    if not props or any(len(p) != 3 or p[1] not in _PLY_TYPES for p in props):
        raise ValueError(f"{path}: vertex properties must be scalars of PLY's types")
    dtype = np.dtype([(p[2], _PLY_TYPES[p[1]]) for p in props])
    count, body = int(elements[0][2]), data[end + len(b"end_header\n"):]
    if len(body) != count * dtype.itemsize:
        raise ValueError(f"{path}: {len(body)} bytes of vertices, expected {count} x "
                         f"{dtype.itemsize} (truncated?)")
    records = np.frombuffer(body, dtype=dtype)
    return {name: records[name].copy() for name in dtype.names}
