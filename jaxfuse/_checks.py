"""The one-line shape errors of the API boundary, written once."""

from __future__ import annotations

__all__ = ["check_shape"]


def check_shape(array, shape: tuple, name: str) -> None:
    """A ``ValueError`` naming ``name`` unless ``array.shape`` is ``shape``: a tuple of
    sizes where ``None`` is any size (shown as ``N``) and a leading ``...`` any number of
    leading axes, e.g. ``(None, 3)`` for points, ``(4, 4)`` for a transform."""
    got = tuple(getattr(array, "shape", ()))
    tail = shape[1:] if shape[:1] == (...,) else shape
    lead = len(got) - len(tail)
    ok = lead >= 0 if shape[:1] == (...,) else lead == 0
    ok = ok and all(want is None or want == have for want, have in zip(tail, got[lead:]))
    if not ok:
        shown = ", ".join("..." if s is ... else "N" if s is None else str(s) for s in shape)
        shown = f"({shown},)" if len(shape) == 1 else f"({shown})"
        raise ValueError(f"{name} must have shape {shown}, got {got}")
