"""Traced programs kept on disk, so a second process skips JAX's tracing and lowering.

XLA's persistent compile cache skips compilation only: every process still traces each
jitted function in Python and lowers it to StableHLO to find its cache key, about 5 s
of a second ``jaxfuse calibrate`` run. :func:`stored_jit` keeps the lowered program
itself (``jax.export``), keyed by a description of the call that is stable across
processes, and calls the stored program on the next run. The CLIs turn it on beside the
compile cache (:func:`use_store`); a library import leaves it off.

A call is stored only when its key can be trusted: every non-array argument is a
number, string, enum, container, equinox module or dataclass of such, or a function or
class its module holds under its name (arrays enter by shape and dtype). The key also
holds every source file of the package and the versions of jax, jaxlib, equinox,
optimistix, lineax and numpy, so an edit or an upgrade never calls an old program. Any
other call (a lambda, a bound method, traced arguments inside another transformation)
runs as ``eqx.filter_jit`` would. Delete the folder to clear it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import functools
import hashlib
import os
import sys
import threading
from pathlib import Path
from typing import Callable

import equinox as eqx
import jax
import numpy as np

from ._atomic import atomic_path

__all__ = ["stored_jit", "use_store"]

_TRACED_LIBRARIES = ("jax", "jaxlib", "equinox", "optimistix", "lineax", "numpy")
_folder: Path | None = None
_lock = threading.Lock()
_programs: dict[str, tuple | None] = {}  # key -> what _load_or_export returned


def use_store(folder: str | os.PathLike | None) -> None:
    """Keep traced programs in ``folder`` (created if needed); None turns the store off."""
    global _folder
    _folder = None if folder is None else Path(folder)


@functools.cache
def _sources_digest() -> str:
    """Digest of every ``.py`` file of the package and of the versions of the
    libraries whose code it traces."""
    from importlib import metadata

    versions = [metadata.version(name) for name in _TRACED_LIBRARIES]
    h = hashlib.sha256(" ".join(versions).encode())
    root = Path(__file__).parent
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


class _Unstable(Exception):
    """A value whose description would not mean the same in another process."""


def _describe(value) -> str:
    """A description of ``value`` equal across processes exactly when a traced program
    of it is (arrays by shape and dtype); raises :class:`_Unstable` otherwise."""
    if isinstance(value, jax.core.Tracer):
        raise _Unstable("traced")
    if eqx.is_array(value):
        weak = getattr(value, "weak_type", False)
        return f"{np.dtype(value.dtype).str}{tuple(value.shape)}{'w' if weak else ''}"
    if value is None or isinstance(value, (bool, int, float, complex, str, bytes, enum.Enum)):
        return f"{type(value).__name__}:{value!r}"
    if isinstance(value, (tuple, list)):
        return f"{type(value).__name__}({','.join(_describe(v) for v in value)})"
    if isinstance(value, (set, frozenset)):
        return f"set({','.join(sorted(_describe(v) for v in value))})"
    if isinstance(value, dict):
        return "dict(" + ",".join(f"{_describe(k)}:{_describe(v)}"
                                  for k, v in sorted(value.items(), key=repr)) + ")"
    if isinstance(value, functools.partial):
        return (f"partial({_describe(value.func)},{_describe(value.args)},"
                f"{_describe(value.keywords)})")
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        fields = ",".join(f"{f.name}={_describe(getattr(value, f.name, None))}"
                          for f in dataclasses.fields(value))
        return f"{_qualified(type(value))}({fields})"
    if callable(value):
        return _qualified(value)
    raise _Unstable(type(value).__name__)


def _qualified(obj) -> str:
    """``module:qualname`` of a class or function that its module holds under that
    name (so another process, importing the same sources, makes the same object), else
    :class:`_Unstable` (a lambda, a function made at run time)."""
    module, name = getattr(obj, "__module__", None), getattr(obj, "__qualname__", None)
    if module is None or name is None or "<" in name:
        raise _Unstable("local")
    target = sys.modules.get(module)
    for part in name.split("."):
        target = getattr(target, part, None)
    if target is not obj and getattr(target, "__wrapped__", None) is not obj:
        raise _Unstable("not found by name")
    return f"{module}:{name}"


def stored_jit(fn: Callable) -> Callable:
    """``eqx.filter_jit(fn)`` whose traced program is kept in the store (see the
    module docstring) when one is in use. ``fn`` returns an array or a tuple of arrays."""
    jitted = eqx.filter_jit(fn)

    @functools.wraps(fn)
    def call(*args):
        folder = _folder
        key = _key(fn, args) if folder is not None else None
        if key is None:
            return jitted(*args)
        dynamic, static = eqx.partition(args, eqx.is_array)
        leaves, treedef = jax.tree.flatten(dynamic)
        devices = {d for x in leaves if isinstance(x, jax.Array) for d in x.devices()}
        if len(devices) > 1:
            return jitted(*args)
        # one placement for every leaf: a stored program called with committed and
        # uncommitted arrays mixed is lowered and compiled again for each mixture
        leaves = jax.device_put(leaves, devices.pop() if devices else jax.devices()[0])
        with _lock:
            if key not in _programs:
                _programs[key] = _load_or_export(folder, key, fn, leaves, lambda ls: eqx.combine(
                    jax.tree.unflatten(treedef, ls), static))
        if _programs[key] is None:
            return jitted(*args)
        program, single = _programs[key]
        out = program(*leaves)
        return out[0] if single else tuple(out)

    return call


def _key(fn: Callable, args) -> str | None:
    """The store's key of ``fn(*args)``, None when it cannot be trusted across processes."""
    try:
        text = (f"{_sources_digest()} {_qualified(fn)} {jax.default_backend()} "
                f"{jax.config.jax_enable_x64} {jax.config.jax_default_matmul_precision} "
                f"{_describe(args)}")
    except _Unstable:
        return None
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _load_or_export(folder: Path, key: str, fn: Callable, leaves, arguments):
    """The compiled call of the program stored under ``key`` (a tuple of arrays out) and
    whether ``fn`` returns one array, not a tuple; exported and stored first when absent
    or unreadable; None when it cannot be exported. A store that cannot be written is
    passed over. The file: ``array`` or ``tuple``, a newline, the serialised program."""
    from jax import export

    path = folder / f"{fn.__name__}-{key}.jaxexport"
    try:
        kind, _, data = path.read_bytes().partition(b"\n")
        exported = export.deserialize(bytearray(data))
        single = {b"array": True, b"tuple": False}[kind]
    except Exception:  # absent, truncated or from another jax: export it again
        exported = None
    if exported is None:
        specs = [jax.ShapeDtypeStruct(np.shape(x), x.dtype,
                                      weak_type=getattr(x, "weak_type", False))
                 for x in leaves]
        kinds = []

        def flat(*ls):
            out = fn(*arguments(ls))
            kinds.append(not isinstance(out, tuple))
            return (out,) if kinds[-1] else tuple(out)

        try:
            exported = export.export(jax.jit(flat))(*specs)
            single = kinds[-1]
            data = (b"array" if single else b"tuple") + b"\n" + exported.serialize()
        except Exception:  # a program jax cannot export runs as filter_jit would
            return None
        with contextlib.suppress(OSError):
            with atomic_path(path) as tmp:
                tmp.write_bytes(data)
    return jax.jit(exported.call), single
