"""Small helpers shared by the readers: path checks and one-line errors."""

from __future__ import annotations

import warnings
import zlib
from pathlib import Path

import cv2
import numpy as np


def data_files(folder, pattern: str) -> list[Path]:
    """The files of ``folder`` matching ``pattern`` (e.g. ``"*.bin"``), sorted, hidden ones
    left out: pathlib's glob matches names starting with a dot, such as the AppleDouble
    ``._000000.bin`` macOS writes beside each file it copies to a foreign disk."""
    return sorted(p for p in Path(folder).glob(pattern)
                  if not p.name.startswith(".") and p.is_file())


def require_file(path, what: str) -> Path:
    """Return ``path`` as a ``Path``, or raise ``FileNotFoundError`` naming ``what``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    return path


def read_key_values(path: Path, *, text_keys=(), bare_keys=()) -> dict[str, np.ndarray]:
    """A calibration file of ``KEY: v1 v2 ...`` lines (KITTI's) as float64 arrays by key;
    keys in ``text_keys`` are skipped, keys in ``bare_keys`` may come without the colon
    (``KEY v1 v2 ...``, as KITTI's tracking benchmark writes ``R_rect``). One-line
    ``ValueError``s name the file and line of a line without a colon, a value that is
    not a number, a key given twice (the last would silently win) and a file that is
    not text."""
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file of 'KEY: numbers' lines") from None
    values, seen = {}, {}
    for lineno, line in enumerate(text.splitlines(), 1):
        key, sep, rest = line.partition(":")
        words = line.split(maxsplit=1)
        if not sep and words and words[0] in bare_keys:  # "KEY v1 v2 ...", no colon
            key, sep, rest = words[0], " ", words[1] if len(words) > 1 else ""
        key = key.strip()
        if not line.strip() or key in text_keys:
            continue
        if not sep:
            raise ValueError(f"{path}:{lineno}: expected 'KEY: numbers', got {line[:40]!r}")
        if key in seen:
            raise ValueError(f"{path}:{lineno}: {key} is given twice (first on line "
                             f"{seen[key]}); keep one")
        seen[key] = lineno
        try:
            values[key] = np.array(rest.split(), dtype=np.float64)
        except ValueError:
            raise ValueError(f"{path}:{lineno}: non-numeric value for {key}") from None
    return values


_PNG = b"\x89PNG\r\n\x1a\n"


def read_float32_rows(path, columns: int, what: str, layout: str, kind: str) -> np.ndarray:
    """``(N, columns)`` little-endian float32 rows of a headerless file, every value finite;
    the errors name it as ``what``, its row as ``layout`` and its format as ``kind``."""
    path = require_file(path, what)
    size = path.stat().st_size
    if size == 0:
        raise ValueError(f"{path}: empty {what}")
    if size % (4 * columns):
        raise ValueError(f"{path}: size {size} bytes is not a multiple of {4 * columns} "
                         f"({layout}); the file is truncated or not a {kind}")
    rows = np.fromfile(path, dtype="<f4").reshape(-1, columns)
    if not np.isfinite(rows).all():
        raise ValueError(f"{path}: contains NaN or infinite values")
    return rows


def cut_short(data: bytes) -> str | None:
    """Why the encoded PNG or JPEG ``data`` is incomplete (a file cut short), or None.

    Decoders do not say: libjpeg fills a truncated JPEG's missing rows with grey and only
    warns on stderr, and libpng's error goes to stderr besides the failure. A PNG must
    end with its ``IEND`` chunk, a JPEG's last scan must be followed by its end marker
    (``FF D9``; the scan data cannot hold one, its ``FF`` bytes are escaped), and each
    PNG chunk match its CRC (damaged bytes in the middle). Other formats: None (left to
    the decoder). An empty file is cut short too."""
    if len(data) == 0:
        return "it is empty, 0 bytes"
    if data.startswith(_PNG):
        pos = len(_PNG)
        while pos + 12 <= len(data):  # chunks: length, type, data, CRC
            length, kind = int.from_bytes(data[pos:pos + 4], "big"), data[pos + 4:pos + 8]
            end = pos + 8 + length
            if end + 4 > len(data):
                break
            if zlib.crc32(data[pos + 4:end]) != int.from_bytes(data[end:end + 4], "big"):
                return f"its {kind.decode('latin-1')} chunk at byte {pos} fails its CRC"
            pos = end + 4
            if kind == b"IEND":
                return None
        return "it ends before its IEND chunk"
    if data.startswith(b"\xff\xd8") and data.rfind(b"\xff\xd9") < data.rfind(b"\xff\xda"):
        return "its last scan has no end marker (FF D9)"
    return None


def imdecode(data, flags: int):
    """``cv2.imdecode`` of encoded bytes, or None where they do not decode (OpenCV 5 raises
    on some, an empty buffer among them, instead of returning None; callers refuse empty
    files first, with :func:`cut_short`)."""
    buf = np.frombuffer(data, np.uint8) if isinstance(data, (bytes, bytearray)) else data
    try:
        return cv2.imdecode(buf, flags)
    except cv2.error:
        return None


def decode_image(data: bytes, where) -> np.ndarray:
    """Encoded image bytes (PNG, JPEG, ...) -> ``(H, W, 3)`` uint8 RGB (or ``(H, W)``); a
    one-line ``ValueError`` naming ``where`` when they are cut short or cannot be decoded."""
    why = cut_short(data)
    if why is not None:
        raise ValueError(f"{where}: image cut short or corrupt ({why}); copy or extract it "
                         "again")
    image = imdecode(data, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"{where}: cannot decode image (corrupt or unsupported format)")
    if image.dtype != np.uint8:
        raise ValueError(f"{where}: expected an 8-bit image, got {image.dtype}")
    return as_rgb(image)


def as_rgb(image: np.ndarray) -> np.ndarray:
    """An image as OpenCV decodes it (BGR or BGRA) as RGB; a grey ``(H, W)`` one as it is."""
    if image.ndim == 3:
        code = cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB
        image = cv2.cvtColor(image, code)
    return image


def read_image(path) -> np.ndarray:
    """Read an image file as ``(H, W, 3)`` uint8 RGB (or ``(H, W)`` for grey files); a
    one-line ``ValueError`` when it is truncated or cannot be decoded."""
    path = require_file(path, "image")
    return decode_image(path.read_bytes(), path)


def check_finite(M: np.ndarray, where, key: str) -> np.ndarray:
    """``M`` unchanged, or a ``ValueError`` naming ``where`` (a file) and ``key`` when any
    value is NaN or infinite."""
    if not np.isfinite(M).all():
        raise ValueError(f"{where}: {key} holds NaN or infinite values; a calibration must "
                         "be finite numbers")
    return M


def check_rotation(R: np.ndarray, where, key: str, *, tol: float = 1e-3) -> np.ndarray:
    """``R`` (``(3, 3)``) unchanged, or a ``ValueError`` when it is not a rotation:
    ``R Rᵀ = I`` within ``tol`` and ``det R = +1``."""
    check_finite(R, where, key)
    if not np.allclose(R @ R.T, np.eye(3), atol=tol) or np.linalg.det(R) < 0:
        raise ValueError(f"{where}: {key} is not a rotation (R·Rᵀ must be I within {tol:g}, "
                         "det R = +1); check the file")
    return R


def check_rigid(T: np.ndarray, where, key: str, *, tol: float = 1e-3) -> np.ndarray:
    """``T`` (``(4, 4)``) unchanged, or a ``ValueError`` when it is not a rigid transform:
    the last row ``0 0 0 1`` and a rotation block (:func:`check_rotation`, ``tol``)."""
    check_finite(T, where, key)
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{where}: the last row of {key} must be 0 0 0 1, got {T[3].tolist()}")
    check_rotation(T[:3, :3], where, f"the rotation part of {key}", tol=tol)
    return T


def check_camera_matrix(M: np.ndarray, where, key: str, *, hint: str = "") -> np.ndarray:
    """``M`` (a ``(3, 3)`` camera or ``(3, 4)`` projection matrix) unchanged, or a
    ``ValueError`` naming ``where`` and ``key`` unless its rows are ``fx 0 cx``,
    ``0 fy cy``, ``0 0 1`` with ``fx, fy > 0``: a pinhole without skew, as OpenCV
    calibrates and as :class:`~jaxfuse.PinholeCamera` takes it. ``hint`` ends the
    message (a likely cause)."""
    check_finite(M, where, key)
    if not (M[0, 0] > 0 and M[1, 1] > 0 and M[1, 0] == 0 and np.array_equal(M[2, :3], [0, 0, 1])):
        raise ValueError(f"{where}: {key} is not a camera matrix (rows fx 0 cx, 0 fy cy, 0 0 1 "
                         f"with fx, fy > 0{hint})")
    if M[0, 1] != 0:
        raise ValueError(f"{where}: {key} has a skew term ({M[0, 1]:g}); jaxfuse's pinhole "
                         "camera takes none (calibrate with zero skew, as OpenCV does)")
    return M


def check_principal_point(K: np.ndarray, width: int, height: int, where, key: str) -> None:
    """A ``ValueError`` when the camera matrix ``K`` cannot belong to an image of
    ``width`` x ``height`` pixels: focal lengths not positive, or the principal point
    outside the image (a cropped or resized image under the full image's calibration).
    A warning when it lies outside the image's middle half: a lens's principal point is
    near the centre, so the image was likely resized or cropped after calibration (a
    crop from the corner is a valid use of the same ``K``, so it is not refused). The
    warning names no file, so a sequence of such frames prints it once."""
    check_finite(K, where, key)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if fx <= 0 or fy <= 0:
        raise ValueError(f"{where}: {key} has focal lengths {fx:g}, {fy:g}; both must be > 0")
    if not (0 <= cx <= width and 0 <= cy <= height):
        raise ValueError(f"{where}: {key} puts the principal point at ({cx:.0f}, {cy:.0f}), "
                         f"outside the {width}x{height} image: the calibration does not belong "
                         "to this image (cropped or resized?)")
    across, down = cx / width, cy / height
    if max(abs(across - 0.5), abs(down - 0.5)) > 0.25:
        warnings.warn(f"{key} puts the principal point at ({cx:.0f}, {cy:.0f}), {across:.0%} "
                      f"across and {down:.0%} down the {width}x{height} image, where a lens's "
                      "lies near the centre: if the image was resized or cropped after "
                      f"calibration, scale or shift {key} to match it, or the results are "
                      "wrong", stacklevel=3)
